r"""Geometric refinement: robust, regularised Levenberg-Marquardt on the distance to the sphere.

Works in normalised coordinates (see :mod:`spherecal.fit.core`) and in 2 or 3 dimensions (the
planar reduced model fits a circle / ellipse in the plane of the cloud).

Model
    Calibrated value :math:`y_i = M(x_i - b)` with :math:`M` symmetric; the residual is the
    distance of the calibrated point to the unit sphere,

    .. math:: r_i(\theta) = \lVert M (x_i - b) \rVert - 1, \qquad (1)

    the magnitude error the quality figures report and the benchmarks score. It is measured on
    the unit sphere, so it shrinks as the ellipsoid grows; the fit therefore minimises the
    first-order distance to the surface in the raw frame (Sampson 1982; Taubin 1991),

    .. math:: \delta_i = \frac{r_i}{\lVert\nabla_x r_i\rVert} = \frac{\lVert y_i\rVert - 1}{g_i},
              \qquad g_i = \lVert M u_i \rVert, \qquad (4)

    exact for a sphere and scale-free, so neither large nor degenerate ellipsoids are preferred
    on partial clouds (the algebraic residual :math:`v^\top D(x)` and :math:`r_i` both are).
    :math:`M` is restricted by the model:

    ============  ==========================================  ==========================
    ``sphere``    :math:`M = m I`                              :math:`d + 1` parameters
    ``axis``      :math:`M = \mathrm{diag}(m_1..m_d)`          :math:`2d`
    ``full``      :math:`M = M^\top` (all :math:`d(d+1)/2`)    :math:`d + d(d+1)/2`
    ============  ==========================================  ==========================

    With :math:`e_i = x_i - b`, :math:`u_i = y_i/\lVert y_i\rVert` and :math:`E_p = \partial M/\partial m_p`:

    .. math:: \partial r_i/\partial b = -M u_i, \qquad \partial r_i/\partial m_p = u_i^\top E_p e_i. \qquad (2)

    and, with :math:`v_i = Mu_i/g_i`, :math:`t_i = (I - u_iu_i^\top)Mv_i`,

    .. math:: \partial g_i/\partial b = -M t_i/\lVert y_i\rVert, \quad
              \partial g_i/\partial m_p = v_i^\top E_p u_i + t_i^\top E_p e_i/\lVert y_i\rVert, \quad
              \partial\delta_i = \partial r_i/g_i - \delta_i\,\partial g_i/g_i. \qquad (5)

Isotropy prior (regularisation towards an isotropic sensor)
    :math:`q(M) = M/\bar m - I` with :math:`\bar m = \operatorname{tr}M/d`; the prior residuals are
    the entries of :math:`q` (off-diagonal ones weighted :math:`\sqrt 2`, so their squares sum to
    :math:`\lVert q\rVert_F^2`) divided by :math:`\tau` (default 0.1: about 10 % anisotropy). It is
    a Gaussian prior, so the estimate is a MAP estimate; on a full sphere the data outweigh it by
    orders of magnitude, on a partial cloud it holds what the data cannot see.

Robust loss (Huber 1981; Tukey biweight, Beaton & Tukey 1974)
    The objective is :math:`\sum_i \rho(r_i/\sigma) + \tfrac12\lVert q/\tau\rVert^2` minimised by
    iteratively reweighted Levenberg-Marquardt on the distances :math:`\delta_i`: with
    weights :math:`w_i = \rho'(t_i)/t_i`, :math:`t_i = \delta_i/\sigma` and :math:`J = \partial\delta/\partial\theta`,

    .. math:: (J^\top W J/\sigma^2 + J_q^\top J_q + \lambda\,\mathrm{diag})\,\delta =
              -(J^\top W \delta/\sigma^2 + J_q^\top q/\tau). \qquad (3)

    A convex Huber stage (:math:`c = 1.345`) with :math:`\sigma = 1.4826\,\mathrm{MAD}(r)` brings the
    start into the basin, then a redescending Tukey stage (:math:`c = 4.685`) gives gross outliers
    zero weight; a last least-squares stage on the readings with :math:`|\delta_i| \le 4.685\,\sigma`
    recovers the efficiency of least squares (REWLS, Gervini & Yohai 2002). The rejected readings
    are flagged in the quality report, not dropped silently.

Covariance
    :math:`\Sigma_\theta = (J^\top W J/(\sigma^2\tau) + J_q^\top J_q)^{-1}` at the solution, with
    :math:`W` the inlier indicator (Gauss-Newton approximation of the posterior) and :math:`\tau`
    the integrated autocorrelation time of the time-ordered residuals,

    .. math:: \tau = 1 + 2\sum_{k=1}^{K}\rho_k, \qquad (6)

    summed up to the first lag whose autocorrelation :math:`\rho_k` falls below 0.05 (Sokal's
    windowing; capped so that at least 10 effective readings remain). Real hand-held recordings
    have residuals correlated over tens to hundreds of readings (the field varies as the device
    moves through the room, slow drifts), so :math:`n/\tau`, not :math:`n`, readings carry
    independent information; without (6) the predicted errors would be optimistic by
    :math:`\sqrt\tau`. For white noise :math:`\tau \approx 1`.

Implementation
    The functions below are the reference. Where ``setup.py`` could build it, ``_kernels.c``
    computes (4), (5), the objective (3) with its priors and the whole Levenberg-Marquardt loop of
    :func:`_lm` in C, on blocks of 64 readings (:data:`KERNELS` says which runs): the same formulas,
    with products by reciprocals where numpy divides and partial sums in another order, so the two
    agree to rounding (``tests/fit/test_kernels.py``), and one robust fit of 1500 readings costs
    about half as much.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..geometry import colnorm

try:  # the compiled inner loop (setup.py builds it where a C compiler is found): same results, faster
    from . import _kernels
except ImportError:  # pragma: no cover (the numpy path below is the reference and the fallback)
    _kernels = None
if os.environ.get("SPHERECAL_NO_KERNELS", "").strip().lower() not in ("", "0", "false", "no"):
    _kernels = None  # the numpy path on request (tests, benchmarks)
#: which implementation of the inner loop runs: "compiled" (``_kernels.c``) or "numpy"
KERNELS = "numpy" if _kernels is None else "compiled"
_MODEL_CODE = {"sphere": 0, "axis": 1, "full": 2}
_LOSS_CODE = {"linear": 0, "huber": 1, "tukey": 2}

HUBER_C = 1.345
TUKEY_C = 4.685
MAD_TO_SIGMA = 1.4826
MODELS = ("sphere", "axis", "full")


@lru_cache(maxsize=None)
def basis(model: str, d: int) -> np.ndarray:
    """E_p = dM/dm_p for the model: (k, d, d)."""
    if model == "sphere":
        return np.eye(d)[None]
    mats = []
    for j in range(d):
        e = np.zeros((d, d))
        e[j, j] = 1.0
        mats.append(e)
    if model == "full":
        for j in range(d):
            for k in range(j + 1, d):
                e = np.zeros((d, d))
                e[j, k] = e[k, j] = 1.0
                mats.append(e)
    elif model != "axis":
        raise ValueError(model)
    out = np.asarray(mats)
    out.setflags(write=False)
    return out


def n_params(model: str, d: int) -> int:
    """Parameters of a model in d dimensions: d offsets and the matrix's free entries."""
    return d + len(basis(model, d))


@lru_cache(maxsize=None)
def _flat_basis(model: str, d: int) -> np.ndarray:
    """basis(model, d) as a (k, d*d) matrix, for M = m @ it."""
    E = basis(model, d)
    out = E.reshape(len(E), d * d).copy()
    out.setflags(write=False)
    return out


def matrix_of(model: str, d: int, m: np.ndarray) -> np.ndarray:
    """The matrix M of a model's parameters m (symmetric, d x d); parameter vectors stacked as rows
    (k, n_m) give k matrices (k, d, d)."""
    m = np.asarray(m, dtype=float)
    return (m @ _flat_basis(model, d)).reshape(*m.shape[:-1], d, d)


def params_of(model: str, d: int, M: np.ndarray) -> np.ndarray:
    """Project a symmetric matrix onto the model's parameters (least squares in Frobenius norm)."""
    M = 0.5 * (M + M.T)
    if model == "sphere":
        return np.array([np.trace(M) / d])
    diag = np.diag(M).copy()
    if model == "axis":
        return diag
    off = [M[j, k] for j in range(d) for k in range(j + 1, d)]
    return np.concatenate([diag, off])


def norm_residuals(theta: np.ndarray, x: np.ndarray, model: str) -> np.ndarray:
    """|M(x - b)| - 1: the magnitude error of the calibrated readings, in units of the field."""
    d = x.shape[1]
    M = matrix_of(model, d, theta[d:])
    Y = M @ (_columns(x) - theta[:d, None])
    return colnorm(Y) - 1.0


def norm_jacobian(theta: np.ndarray, x: np.ndarray, model: str):
    """Norm residuals and their Jacobian, eq. (2): (r (n,), J (n, p))."""
    d = x.shape[1]
    M = matrix_of(model, d, theta[d:])
    E = _columns(x) - theta[:d, None]
    Y = M @ E  # M symmetric
    nrm = colnorm(Y)
    U = Y / np.maximum(nrm, 1e-12)
    J = np.empty((n_params(model, d), len(x)))
    J[:d] = -(M @ U)
    _bilinear(U, E, model, d, out=J[d:])
    return nrm - 1.0, J.T


# The kernels below work on the readings as columns (d, n): numpy's elementwise operations and
# reductions over d rows of n contiguous values run at memory speed, where the (n, d) layout's
# reductions over rows of three values cost several times more (most of a fit's time).

def _columns(x: np.ndarray) -> np.ndarray:
    """The readings (n, d) as a contiguous (d, n) array."""
    return np.ascontiguousarray(np.asarray(x, dtype=float).T)


@lru_cache(maxsize=None)
def _pairs(d: int):
    """Row indices (j, k), j < k, of the full model's off-diagonal parameters, in basis order."""
    jj = np.array([j for j in range(d) for k in range(j + 1, d)], dtype=np.intp)
    kk = np.array([k for j in range(d) for k in range(j + 1, d)], dtype=np.intp)
    return jj, kk


def _bilinear(a: np.ndarray, b: np.ndarray, model: str, d: int, out: np.ndarray | None = None) -> np.ndarray:
    """(k, n) array of a_i^T E_p b_i for the model's symmetric basis (E_p of :func:`basis`), with
    a and b given as columns (d, n): a_j b_j for a diagonal entry, a_j b_k + a_k b_j for an
    off-diagonal one, sum_j a_j b_j for the sphere."""
    if out is None:
        out = np.empty((n_params(model, d) - d, a.shape[1]))
    if model == "sphere":
        np.multiply(a[0], b[0], out=out[0])
        for j in range(1, d):
            out[0] += a[j] * b[j]
        return out
    np.multiply(a, b, out=out[:d])
    if model == "full":
        jj, kk = _pairs(d)
        cross = out[d:]
        np.multiply(a[jj], b[kk], out=cross)
        cross += a[kk] * b[jj]
    return out


def _surface(theta: np.ndarray, X: np.ndarray, model: str) -> tuple:
    """The quantities of eq. (4) for readings given as columns X (d, n): (r, M, E, n, U, Mu, g);
    the Jacobian (5) at the same theta reuses them (an accepted LM step's objective has them)."""
    d = len(X)
    M = matrix_of(model, d, theta[d:])
    E = X - theta[:d, None]
    Y = M @ E
    n = np.maximum(colnorm(Y), 1e-12)
    U = np.divide(Y, n, out=Y)
    Mu = M @ U
    g = np.maximum(colnorm(Mu), 1e-12)
    r = (n - 1.0) / g
    return r, M, E, n, U, Mu, g


def distances_of_columns(theta: np.ndarray, X: np.ndarray, model: str) -> np.ndarray:
    """:func:`distances` of readings given as columns X (d, n)."""
    X = _kernel_columns(X)
    if _compiled(X):
        out = np.empty(X.shape[1])
        _kernels.distances(np.ascontiguousarray(theta, dtype=float), X, len(X), _MODEL_CODE[model], out)
        return out
    return _surface(theta, X, model)[0]


def _compiled(X: np.ndarray) -> bool:
    """True when the compiled kernels take readings X: columns made by :func:`_kernel_columns` or
    :func:`_columns` (C-contiguous float64; the kernels check it again) in 2 or 3 dimensions."""
    return _kernels is not None and len(X) in (2, 3)


def _kernel_columns(X: np.ndarray) -> np.ndarray:
    """X as the kernels take it: C-contiguous, aligned float64 (a copy only when it is not already)."""
    return np.require(X, dtype=float, requirements=["C", "A"]) if _kernels is not None else X


def _jacobian_of(surface: tuple, model: str) -> np.ndarray:
    """The Jacobian (5), (p, n), from the quantities :func:`_surface` returns."""
    r, M, E, n, U, Mu, g = surface
    d, m = E.shape
    V = Mu / g
    W = M @ V
    wu = W[0] * U[0]
    for j in range(1, d):
        wu += W[j] * U[j]
    T = W - wu * U
    J = np.empty((n_params(model, d), m))
    rg = r / g
    J[:d] = (-Mu) / g + rg * ((M @ T) / n)
    T /= n
    k = len(J) - d
    dn = _bilinear(U, E, model, d, out=J[d:])
    dg = _bilinear(V, U, model, d, out=np.empty((k, m)))
    dg += _bilinear(T, E, model, d, out=np.empty((k, m)))
    dn /= g
    dg *= rg
    dn -= dg
    return J


def _distance_jacobian_cols(theta: np.ndarray, X: np.ndarray, model: str):
    """Distances (4) and their Jacobian (5) of readings given as columns X (d, n): (r (n,), J (p, n))."""
    X = _kernel_columns(X)
    if _compiled(X):
        r = np.empty(X.shape[1])
        J = np.empty((n_params(model, len(X)), X.shape[1]))
        _kernels.jacobian(np.ascontiguousarray(theta, dtype=float), X, len(X), _MODEL_CODE[model], r, J)
        return r, J
    surface = _surface(theta, X, model)
    return surface[0], _jacobian_of(surface, model)


def distances(theta: np.ndarray, x: np.ndarray, model: str) -> np.ndarray:
    """Signed distances to the fitted surface in the raw (normalised) frame, eq. (4)."""
    return distances_of_columns(theta, _columns(x), model)


def distance_jacobian(theta: np.ndarray, x: np.ndarray, model: str):
    """Distances (4) and their Jacobian (5): (r (n,), J (n, p))."""
    r, J = _distance_jacobian_cols(theta, _columns(x), model)
    return r, J.T


@dataclass(frozen=True)
class Prior:
    """The regularisation: isotropy width ``tau`` (None: off) and, when the raw unit is the field's
    unit, a gain prior: ``log_gain0`` = ln(F/s) (so that the physical gain is det(M_n)^(1/d) F/s)
    and its width ``gain_sigma`` (None: off)."""

    tau: float | None = 0.1
    log_gain0: float | None = None
    gain_sigma: float | None = None

    def __post_init__(self):
        # a NaN or infinite tau turns the isotropy prior off (as None does); a gain prior is either
        # off (None) or finite: a NaN objective from it would stop every refinement at its start
        for name in ("log_gain0", "gain_sigma"):
            v = getattr(self, name)
            if v is not None and not np.isfinite(v):
                raise ValueError(f"Prior.{name}: expected a finite number or None, found {v!r}")


def _as_prior(prior) -> Prior:
    if isinstance(prior, Prior):
        return prior
    return Prior(tau=prior)


@lru_cache(maxsize=None)
def _prior_layout(model: str, d: int):
    """For the isotropy prior of eq. (7): the (j, l) entries it constrains, their weights (1 on the
    diagonal, sqrt 2 off it), the basis entries E_p[j, l] (k x entries) and tr(E_p)/d."""
    E = basis(model, d)
    pairs = [(j, k2) for j in range(d) for k2 in range(j, d) if not (model == "axis" and j != k2)]
    jj = np.array([a for a, _ in pairs])
    kk = np.array([b for _, b in pairs])
    w = np.where(jj == kk, 1.0, np.sqrt(2.0))
    delta = (jj == kk).astype(float)
    Ejl = E[:, jj, kk]
    dmbar = np.array([np.trace(Ep) / d for Ep in E])
    return jj, kk, w, delta, Ejl, dmbar


def prior_residuals(theta: np.ndarray, d: int, model: str, prior):
    """Prior rows (isotropy q/tau, eq. 7; gain, eq. 8) and their Jacobian."""
    prior = _as_prior(prior)
    E = basis(model, d)
    p = d + len(E)
    M = matrix_of(model, d, theta[d:])
    rows, jac = [], []
    tau = prior.tau
    if model != "sphere" and tau is not None and tau > 0 and np.isfinite(tau):
        jj, kk, w, delta, Ejl, dmbar = _prior_layout(model, d)
        mbar = np.trace(M) / d
        Mjl = M[jj, kk]
        rows.append(w * (Mjl / mbar - delta) / tau)
        g = np.zeros((len(jj), p))
        g[:, d:] = (w[:, None] * (Ejl.T / mbar - Mjl[:, None] * dmbar[None, :] / mbar**2)) / tau
        jac.append(g)
    if prior.gain_sigma and prior.log_gain0 is not None:
        sign, logdet = np.linalg.slogdet(M)
        if sign > 0:
            Minv = np.linalg.inv(M)
            g = np.zeros((1, p))
            g[0, d:] = np.einsum("ij,pji->p", Minv, E) / d / prior.gain_sigma
            rows.append(np.array([(prior.log_gain0 + logdet / d) / prior.gain_sigma]))
            jac.append(g)
    if not rows:
        return np.zeros(0), np.zeros((0, p))
    return np.concatenate(rows), np.vstack(jac)


def rho(t: np.ndarray, loss: str) -> np.ndarray:
    """The loss of eq. (3) at standardised residuals t: 'linear' (t^2/2), 'huber' or 'tukey'."""
    a = np.abs(t)
    if loss == "linear":
        return 0.5 * t * t
    if loss == "huber":
        c = HUBER_C
        return np.where(a <= c, 0.5 * t * t, c * a - 0.5 * c * c)
    c = TUKEY_C
    s = np.minimum(a / c, 1.0)
    return (c * c / 6.0) * (1.0 - (1.0 - s * s) ** 3)


def weights(t: np.ndarray, loss: str) -> np.ndarray:
    """IRLS weights rho'(t)/t of eq. (3) at standardised residuals t."""
    a = np.abs(t)
    if loss == "linear":
        return np.ones_like(t)
    if loss == "huber":
        return np.where(a <= HUBER_C, 1.0, HUBER_C / np.maximum(a, 1e-300))
    s = a / TUKEY_C
    return np.where(s < 1.0, (1.0 - s * s) ** 2, 0.0)


def robust_sigma(r: np.ndarray, floor: float = 1e-9) -> float:
    """1.4826 * median(|r|): the noise level of residuals centred on zero."""
    if len(r) == 0:
        return floor
    return max(MAD_TO_SIGMA * median(np.abs(r)), floor)


def median(a: np.ndarray) -> float:
    """``numpy.median`` of a 1-D array (the same value: the middle element, or the mean of the two
    middle ones), from one partition, without numpy.median's general machinery (several times the
    cost on a few thousand values); NaN if any value is NaN."""
    n = len(a)
    if n == 0:
        return float("nan")
    k = n // 2
    if n % 2:
        part = np.partition(a, k)
        mid = float(part[k])
    else:
        part = np.partition(a, (k - 1, k))
        mid = float((part[k - 1] + part[k]) / 2.0)
    return float("nan") if np.isnan(part[k:]).any() else mid  # a partition puts NaNs after the k-th


def correlation_time(r: np.ndarray, cutoff: float = 0.05) -> float:
    """Integrated autocorrelation time (6) of a time-ordered residual series."""
    n = len(r)
    if n < 20:
        return 1.0
    x = r - r.mean()
    kmax = max(1, n // 10)
    # the first lags directly (white residuals fall below the cutoff at once), else all by FFT
    x0 = float(x @ x)
    if x0 <= 0:
        return 1.0
    first = [float(x[:-k] @ x[k:]) / x0 for k in range(1, min(kmax, 8) + 1)]
    below = [k for k, a in enumerate(first, start=1) if a < cutoff]
    if below:
        return float(min(max(1.0 + 2.0 * sum(first[:below[0] - 1]), 1.0), n / 10.0))
    f = np.fft.rfft(x, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[:n]
    if ac[0] <= 0:
        return 1.0
    ac = ac / ac[0]
    below = np.flatnonzero(ac[1:kmax + 1] < cutoff)
    k = int(below[0]) + 1 if len(below) else kmax + 1
    t = 1.0 + 2.0 * float(np.sum(ac[1:k]))
    return float(min(max(t, 1.0), n / 10.0))


# the Huber and Tukey stages only bring the start into the final stage's basin; the final least
# squares stage converges to 1e-12; a warm start (cross-validation) to 1e-8
STAGE_TOL = dict(tol=1e-6, ftol=1e-10)
WARM_TOL = dict(tol=1e-8, ftol=1e-12)
# iterations of one stage: the well-posed fits of the benchmarks and tests need at most 34; a stage
# that needs more is sliding along a ridge (a degenerate or ill-posed cloud). Stopping the sequence of
# stages there was tried and is wrong: the answer is then wherever the slide was cut (the internal
# compass of log171 went from a 541 mG field to 410 or 1509 mG with 60 or 100 iterations); the later
# stages re-weight the readings and bring such fits back
MAX_ITER = 100


@dataclass(frozen=True)
class Refined:
    """Outcome of one refinement (normalised coordinates)."""

    model: str
    theta: np.ndarray
    residuals: np.ndarray  # on the points it was fitted to
    inlier: np.ndarray  # bool mask, same points
    sigma: float
    objective: float
    iterations: int
    cov: np.ndarray  # posterior covariance (data + prior)
    info_data: np.ndarray  # J^T W J / sigma^2 (data only)
    info_prior: np.ndarray  # J_q^T J_q
    corr_time: float = 1.0  # integrated autocorrelation time of the residuals, eq. (6)
    converged: bool = True  # False: a stage used all its iterations (the optimum runs away along a ridge)


def _prior_value(theta, d, model, prior) -> float:
    """Half the squared norm of the prior rows of :func:`prior_residuals` (without their Jacobian)."""
    prior = _as_prior(prior)
    tau = prior.tau
    iso = model != "sphere" and tau is not None and tau > 0 and np.isfinite(tau)
    gain = bool(prior.gain_sigma) and prior.log_gain0 is not None
    if not (iso or gain):
        return 0.0
    M = matrix_of(model, d, theta[d:])
    v = 0.0
    if iso:
        jj, kk, w, delta, _, _ = _prior_layout(model, d)
        q = w * (M[jj, kk] / (np.trace(M) / d) - delta) / tau
        v += float(q @ q)
    if gain:
        sign, logdet = np.linalg.slogdet(M)
        if sign > 0:
            v += ((prior.log_gain0 + logdet / d) / prior.gain_sigma) ** 2
    return 0.5 * v


def _prior_arguments(prior) -> tuple:
    """The prior as the kernels take it: (tau, log_gain0, gain_sigma), NaN / 0 for "off"."""
    prior = _as_prior(prior)
    tau = np.nan if prior.tau is None else float(prior.tau)
    g0 = np.nan if prior.log_gain0 is None else float(prior.log_gain0)
    return tau, g0, float(prior.gain_sigma) if prior.gain_sigma else 0.0


def objective(theta, X, model, loss, sigma, prior) -> float:
    """The objective of eq. (3), readings as columns X (d, n)."""
    X = _kernel_columns(X)
    if _compiled(X):
        return _kernels.objective(np.ascontiguousarray(theta, dtype=float), X, len(X), _MODEL_CODE[model],
                                  _LOSS_CODE[loss], float(sigma), *_prior_arguments(prior))
    return _objective(theta, X, model, loss, sigma, prior)[0]


def _objective(theta, X, model, loss, sigma, prior):
    """Objective of eq. (3) and the :func:`_surface` quantities, readings as columns X (d, n)."""
    surface = _surface(theta, X, model)
    t = surface[0] / sigma
    data = 0.5 * float(t @ t) if loss == "linear" else float(np.sum(rho(t, loss)))
    return data + _prior_value(theta, len(X), model, prior), surface


def _lm(x, model, theta, loss, sigma, prior, max_iter=100, tol=1e-12, ftol=1e-15, *, columns=False):
    """IRLS Levenberg-Marquardt at fixed sigma, eq. (3); stops when the step is below ``tol``
    relative to theta or the objective falls by less than ``ftol`` relative. ``x``: readings (n, d),
    or with ``columns`` the contiguous columns (d, n).

    Returns ``(theta, objective, iterations, converged)``; ``converged`` is False when all
    ``max_iter`` iterations were used (a well-posed fit needs fewer than 40; one that needs more is
    sliding along a ridge of the objective towards a degenerate quadric)."""
    X = _kernel_columns(x) if columns else _columns(x)
    d = len(X)
    if _compiled(X):
        theta = np.array(theta, dtype=float)  # updated in place by the kernel
        f, it, converged = _kernels.lm(theta, X, d, _MODEL_CODE[model], _LOSS_CODE[loss], float(sigma),
                                       *_prior_arguments(prior), int(max_iter), float(tol), float(ftol))
        return theta, f, it, converged and bool(np.isfinite(f))
    lam = 1e-3
    f, surface = _objective(theta, X, model, loss, sigma, prior)
    it = 0
    converged = False
    s2 = sigma**2
    for it in range(1, max_iter + 1):  # noqa: B007 (the count is returned)
        r = surface[0]
        J = _jacobian_of(surface, model)
        q, Jq = prior_residuals(theta, d, model, prior)
        Jw = J if loss == "linear" else J * weights(r / sigma, loss)
        A = Jw @ J.T / s2 + Jq.T @ Jq
        g = Jw @ r / s2 + Jq.T @ q
        damp = np.maximum(np.diag(A), 1e-12)
        diag = slice(None, None, len(A) + 1)
        improved = False
        for _ in range(30):
            H = A.copy()
            H.flat[diag] += lam * damp
            try:
                step = -np.linalg.solve(H, g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            cand = theta + step
            f_new, surf_new = _objective(cand, X, model, loss, sigma, prior)
            if np.isfinite(f_new) and f_new <= f:
                improved = True
                break
            lam *= 10
        if not improved:
            converged = True  # no step lowers the objective: a minimum to working precision
            break
        small = np.linalg.norm(step) <= tol * (1.0 + np.linalg.norm(theta))
        theta, f_old, f, surface = cand, f, f_new, surf_new
        lam = max(lam / 10, 1e-12)
        if small or (f_old - f) <= ftol * max(f_old, 1e-300):
            converged = True
            break
    return theta, f, it, converged and bool(np.isfinite(f))


def least_squares(x: np.ndarray, model: str, theta0: np.ndarray, sigma: float, prior) -> Refined:
    """Least squares of the distances (with the prior) at a fixed scale, from a nearby start: the
    parameters only (the covariance is not computed), for comparing models on the same readings."""
    theta, f, it, ok = _lm(x, model, np.asarray(theta0, dtype=float).copy(), "linear", sigma, prior, **WARM_TOL)
    p = len(theta)
    nan = np.full((p, p), np.nan)
    return Refined(model, theta, np.zeros(0), np.ones(len(x), dtype=bool), sigma, f, it, nan, nan, nan, converged=ok)


def refine(x: np.ndarray, model: str, theta0: np.ndarray, *, robust: bool = True,
           prior=0.1, max_iter: int = MAX_ITER, sigma: float | None = None) -> Refined:
    """Refine theta0 = (b, m) on the normalised points x; robust Huber -> Tukey, or plain LS.

    With ``sigma`` given (a warm start near a solution, as in cross-validation) the Huber stage and
    the scale re-estimation are skipped.
    """
    d = x.shape[1]
    theta = np.asarray(theta0, dtype=float).copy()
    X = _columns(x)  # every stage below on the columns (d, n)
    r = distances_of_columns(theta, X, model)
    total_it = 0
    ok = True  # every stage converged
    if sigma is not None:
        loss = "tukey" if robust else "linear"
        theta, f, total_it, ok = _lm(X, model, theta, loss, sigma, prior, max_iter, **WARM_TOL, columns=True)
    elif robust:
        sigma = robust_sigma(r)
        theta, _, it, ok = _lm(X, model, theta, "huber", sigma, prior, max_iter, **STAGE_TOL, columns=True)
        total_it += it
        for _ in range(3):  # re-estimate the scale, then redescend
            r = distances_of_columns(theta, X, model)
            sigma_new = robust_sigma(r)
            theta, f, it, conv = _lm(X, model, theta, "tukey", sigma_new, prior, max_iter, **STAGE_TOL, columns=True)
            total_it, ok = total_it + it, ok and conv
            if abs(sigma_new - sigma) <= 0.01 * sigma:
                sigma = sigma_new
                break
            sigma = sigma_new
        # final stage: least squares on the readings the biweight kept (hard rejection at the
        # biweight's zero-weight point), which restores the full efficiency of least squares on
        # partial clouds while the outliers stay out (cf. Gervini & Yohai 2002, REWLS)
        keep = None
        cut = sigma
        for _ in range(5):
            r = distances_of_columns(theta, X, model)
            if keep is not None:  # the kept readings' own RMS: efficient where the MAD is noisy
                cut = max(sigma, float(np.sqrt(np.mean(r[keep] ** 2))))
            new_keep = np.abs(r) <= TUKEY_C * cut
            if keep is not None and np.array_equal(new_keep, keep):
                break
            keep = new_keep
            if keep.sum() <= len(theta) + 2:
                break
            theta, f, it, conv = _lm(X[:, keep], model, theta, "linear", sigma, prior, max_iter, columns=True)
            total_it, ok = total_it + it, ok and conv
        sigma = cut
        loss = "tukey"
    else:
        sigma = max(float(np.sqrt(np.mean(r * r))), 1e-9)
        for _ in range(3):
            theta, f, it, conv = _lm(X, model, theta, "linear", sigma, prior, max_iter, columns=True)
            total_it, ok = total_it + it, ok and conv
            r = distances_of_columns(theta, X, model)
            sigma_new = max(float(np.sqrt(np.mean(r * r))), 1e-9)
            done = abs(sigma_new - sigma) <= 0.01 * sigma
            sigma = sigma_new
            if done:
                break
        loss = "linear"
    r, J = _distance_jacobian_cols(theta, X, model)
    J = J.T
    if robust:
        sigma = robust_sigma(r) if sigma is None else sigma
        inlier = np.abs(r) <= TUKEY_C * sigma
    else:
        inlier = np.ones(len(r), dtype=bool)
    f = objective(theta, X, model, loss, sigma, prior)
    _, Jq = prior_residuals(theta, d, model, prior)
    Ji = J[inlier]
    corr_time = correlation_time(np.where(inlier, r, 0.0))
    info_data = Ji.T @ Ji / sigma**2 / corr_time
    info_prior = Jq.T @ Jq
    try:
        cov = np.linalg.inv(info_data + info_prior)
    except np.linalg.LinAlgError:
        cov = np.full((len(theta), len(theta)), np.inf)
    return Refined(model, theta, r, inlier, sigma, f, total_it, cov, info_data, info_prior, corr_time, ok)
