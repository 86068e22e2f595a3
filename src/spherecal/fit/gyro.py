r"""Gyro-aided magnetometer calibration: the Earth's field is constant in the world frame.

A vehicle that cannot be tumbled gives a patch of the ellipsoid, which the readings alone fix
badly. Its gyroscope says how the body turned between any two readings; a correct calibration must
make the readings turn the same way. This module estimates jointly the ellipsoid, the gyroscope
bias and the rotation between the gyroscope's and the magnetometer's axes (and the delay between
the two streams) by maximum likelihood over the whole log.

Model
    Calibrated, normalised readings :math:`y_k = S(x_k - b)` (:math:`x_k = (\text{raw}_k - c)/s`,
    :math:`S` symmetric, as in :mod:`spherecal.fit.geometric`), world field :math:`h`,
    attitude :math:`C(t)` (world to body), so :math:`y_k = C(t_k)h + \text{noise}`. With the
    gyroscope's rates :math:`\omega` mapped into the magnetometer's axes,
    :math:`\omega_m = \sigma R (\omega - \beta)` (:math:`R` a rotation, :math:`\sigma = \pm 1`
    the handedness of the gyroscope's sign convention, :math:`\beta` its bias),

    .. math:: \dot C = -[\omega_m]_\times C, \qquad
              y_p = \Phi_{kp}\,y_k, \quad \Phi_{kp} = C(t_p) C(t_k)^\top. \qquad (1)

    :math:`\Phi` is integrated from the gyroscope (exponential map per sample, a parallel prefix
    product of quaternions) at the gyroscope's own time stamps shifted by the delay :math:`\delta`,
    and interpolated at the magnetometer's (constant rate within a gyroscope interval).

Residuals (negative log-likelihood = half their sum of squares)
    .. math:: r_k = \frac{\lVert y_k\rVert - 1}{g_k\,\sigma_e}, \qquad
              e_{kp} = \frac{S^{-1}R\,(R^\top y_p - \Phi^g_{kp}(\beta)\,R^\top y_k)}{\sqrt{\kappa\,v_{kp}}} \qquad (2)

    for every reading :math:`k` and the reading :math:`p` one window (default 1 s) later;
    :math:`r_k` is the Sampson distance of :mod:`spherecal.fit.geometric` (eq. 4, :math:`g_k`
    the gradient norm) and :math:`e_{kp}` is measured in the readings' unit, where the
    magnetometer's noise does not depend on :math:`S` (measured in the calibrated frame it would
    shrink with :math:`S`, and the fit would prefer small ellipsoids). Its variance per component

    .. math:: v_{kp} = 2\sigma_e^2 + \tfrac23\,q\,(t_p - t_k)\,\rho^2, \qquad
              \rho = \det(S)^{-1/3}, \qquad (4)

    adds to the two readings' noise the gyroscope's angle noise over the window at the raw radius
    :math:`\rho` (:math:`q` its white-noise angle variance per second, from the variance of its
    second differences); since it depends on :math:`S`, the log-determinant
    :math:`3\sum\log(v_{kp}/2\sigma_e^2)` is part of the cost. :math:`\kappa` (observed over
    predicted variance, from the median of :math:`\lVert e\rVert^2`) and :math:`\sigma_e` are
    re-estimated between passes. Also in the cost: the isotropy prior of
    :mod:`spherecal.fit.geometric` (eq. 7) on :math:`S`, a weak prior (1 rad) on the rotation's
    correction, and a Huber loss (:math:`c = 2`) bounding the weight of readings that do not fit (a
    passing magnet), minimised by Levenberg-Marquardt on the normal equations with IRLS weights.
    Comparing each reading with one a window earlier, propagated by the integrated rotation,
    keeps the gyroscope's drift out: only a window's worth of bias and noise enters a residual,
    and the bias is itself estimated. The bias enters :math:`\Phi` through its first-order
    sensitivity :math:`\Phi(\beta_0 + \Delta) \approx \Phi(\beta_0)\exp([J_{kp}\Delta]_\times)`,
    :math:`J` by finite differences of the integration, relinearised at each outer pass (3).

Covariance
    Overlapping windows share the gyroscope's noise, so :math:`(J^\top J)^{-1}` would be too
    small; the covariance is the sandwich :math:`H^{-1} B H^{-1}`, :math:`H = J^\top J`,
    :math:`B = \sum_b (J_b^\top r_b)(J_b^\top r_b)^\top` over batches of two windows of contiguous
    time (5) (White 1982), and it feeds the predicted errors of :mod:`spherecal.fit.uncertainty`.

Choice of method
    The full state-space maximum likelihood of Kok & Schön (2016, "Magnetometer calibration using
    inertial sensors", IEEE Sensors J. 16(14)) estimates the attitude at every sample with an
    extended Kalman smoother; it is the most efficient but needs tuning of process noise and an
    accelerometer. MAGYC (Rodríguez-Martínez & Troni 2024) and Vasconcelos et al. (2011,
    "Geometric approach to strapdown magnetometer calibration in sensor frame", IEEE T-AES 47(2))
    use the differential form :math:`\dot y = y \times \omega` at each sample, where the noise of
    a difference of consecutive readings swamps the small rotation between them at 100 Hz, and
    the gyroscope's axes must be the magnetometer's. Papafotis & Sotiriadis (2019, MAG.I.C.AL.,
    IEEE T-IM 68(10)) align the gyroscope to the calibrated magnetometer after the fact. The windowed
    likelihood (2) is the integral form of the differential one: over a window of a second the
    rotation is large against the magnetometer's noise, the gyroscope's noise integrates to
    :math:`\sigma_\omega\sqrt{T\,\Delta t}` (1 mrad for 0.01 rad/s at 100 Hz), the rotation and
    the handedness between the chips are free, and no attitude state is estimated.

Starts
    The plain fit (:func:`spherecal.fit`); for :math:`(\sigma R, \beta)` a closed form: over short
    windows :math:`y_p - y_k \approx T\,[\bar y]_\times(M\bar\omega - c)` is linear in
    :math:`M = \sigma R` and :math:`c = M\beta`; :math:`M` is projected onto the nearest orthogonal
    matrix (SVD, Kabsch/Wahba), whose determinant gives :math:`\sigma`. The delay comes from a grid
    of shifts of the gyroscope's time stamps (the one with the least residual, refined by a parabola).

What the gyroscope cannot fix
    A rotation about one axis leaves :math:`(I - \Phi)` blind along that axis, and so is the
    offset in (2): under pure yaw the offset along the yaw axis is unobservable with or without a
    gyroscope. When the posterior standard deviation of the offset along some direction exceeds
    10 % of the radius (as in :mod:`spherecal.fit.core`), that component is held at the plain
    fit's value and reported in ``quality.held``; when the plain fit is the planar reduced model
    (:mod:`spherecal.fit.planar`) it is reported, with the gyroscope's bias and rotation fitted to it.

Never worse than without the gyroscope
    The readings are cut into ten contiguous blocks; the plain and the gyro-aided fits are made on
    eight, and each is scored on the two held out by the mean Huber term of (2) per reading (the
    plain fit with its best gyroscope bias and rotation, both with the gyro-aided fit's noise levels).
    A gyroscope that disagrees with the magnetometer (another device, a scale-factor error, time
    stamps out of step) makes the gyro-aided fit score worse; when it is worse by more than three
    standard errors of the paired difference (batch means over batches of two windows), the plain
    calibration is reported, with the reason in its warnings; so it is when the window residuals of
    the whole log exceed what the two sensors' noise predicts (eq. 4) by more than a factor 2 in
    standard deviation (the readings do not turn as the rates say). Within three standard errors the two
    explain the held-out readings equally and the gyro-aided one is reported: on a patch of the
    sphere the held-out readings lie in the same patch, where a wrong ellipsoid still fits them.

With covariates (current, throttle, temperature: :mod:`spherecal.fit.covariates`), the offset of
(2) is :math:`b_0 + K z(t)` there (eq. 1): the columns are selected by that module, then :math:`K`
is estimated with the rest, and the quality figures are of the readings with the offset's motion
taken out.

Units: gyroscope rates in rad/s; a recording in deg/s read as rad/s is found from the ratio of the
turning the gyroscope reports to the turning of the calibrated readings (57 instead of 1) and refused.
"""

from __future__ import annotations

from dataclasses import dataclass, field as dc_field, replace
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np
from numpy.typing import ArrayLike

from ..calibration import Calibration
from ..errors import InputError, InsufficientDataError
from ..threads import single_blas_thread
from .geometric import TUKEY_C, Prior, correlation_time, matrix_of, params_of, prior_residuals, robust_sigma
from .options import FitOptions, options_from

if TYPE_CHECKING:  # scipy.spatial is imported where a rotation is made (see _rotation)
    from scipy.spatial.transform import Rotation

WINDOW_S = 1.0
GYRO_UNITS = ("rad/s", "deg/s")
START_WINDOW_S = 0.1
MAX_READINGS = 10000  # readings (and windows) the refinement uses, evenly spaced in time
MAX_RATE = 40.0  # rad/s: beyond any MEMS gyroscope's range (2000 deg/s = 34.9 rad/s)
OFFSET_UNDETERMINED = 0.1  # radii, as in spherecal.fit.core
DEG = np.pi / 180
DELAY_GRID_S = 0.3
HOLDOUT_BLOCKS = 10
HOLDOUT = (3, 8)
HOLDOUT_SE = 3.0  # the gyro-aided fit is refused when its held-out score is worse by more than this many SE
RATE_RATIO_RANGE = (1 / 3, 3.0)
KAPPA_MAX = 4.0  # observed over predicted variance of the window residuals beyond which the gyroscope disagrees
HUBER_C = 2.0  # of the Huber loss, in noise standard deviations
TIME_BACK_TOLERANCE = 1.0  # s: a step back beyond this is a restarted log, not jitter


# ---- small rotation helpers ---------------------------------------------------------------------
def _skew(v: np.ndarray) -> np.ndarray:
    """[v]x of each row of v (n, 3) -> (n, 3, 3)."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], -1), np.stack([v[:, 2], z, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], z], -1)], 1)


def _rotate(rv: np.ndarray, u: np.ndarray) -> np.ndarray:
    """exp([rv]x) u for rows (Rodrigues)."""
    th = np.linalg.norm(rv, axis=1, keepdims=True)
    safe = np.where(th > 1e-12, th, 1.0)
    k = rv / safe
    c, s = np.cos(th), np.sin(th)
    kxu = np.cross(k, u)
    out = u * c + kxu * s + k * np.sum(k * u, axis=1, keepdims=True) * (1 - c)
    small = th[:, 0] <= 1e-12
    if np.any(small):
        out[small] = u[small] + np.cross(rv[small], u[small])
    return out


def _rotation():
    """scipy's Rotation, imported on first use (0.37 s: the command line loads this module for its
    option defaults, and most commands never rotate anything)."""
    from scipy.spatial.transform import Rotation

    return Rotation


def _prefix_product(rot: Rotation) -> Rotation:
    """P_j = E_j E_{j-1} ... E_0 of a stack of rotations (Hillis-Steele scan, log2 n passes)."""
    q = rot.as_quat()
    n = len(q)
    shift = 1
    while shift < n:
        a = _rotation().from_quat(q[shift:])
        b = _rotation().from_quat(q[:-shift])
        q = np.concatenate([q[:shift], (a * b).as_quat()])
        shift *= 2
    return _rotation().from_quat(q)


def integrate(tg: np.ndarray, w: np.ndarray, tm: np.ndarray) -> np.ndarray:
    """Attitudes C(t) (world to body, C(tg[0]) = I) at the times ``tm`` of body rates ``w`` (rad/s)
    sampled at ``tg``, eq. (1): constant rate (the mean of its ends) over each gyroscope interval."""
    dt = np.diff(tg)
    wbar = 0.5 * (w[1:] + w[:-1])
    inc = _rotation().from_rotvec(-wbar * dt[:, None])
    P = _prefix_product(inc)
    C = np.concatenate([np.eye(3)[None], P.as_matrix()])  # C at tg
    j = np.clip(np.searchsorted(tg, tm, side="right") - 1, 0, len(tg) - 2)
    tau = np.clip(tm - tg[j], 0.0, dt[j])
    E = _rotation().from_rotvec(-wbar[j] * tau[:, None]).as_matrix()
    return E @ C[j]


# ---- input checks -----------------------------------------------------------------------------
def clean_time(t: ArrayLike, name: str = "time") -> tuple[np.ndarray, str | None]:
    """Time stamps made usable: checked, and host stamps that arrive in bursts spread out.

    Parameters
    ----------
    t : array_like, shape (n,)
        Time stamps in seconds.
    name : str
        How the stamps are named in the messages.

    Returns
    -------
    (numpy.ndarray, str or None)
        The stamps (a running mean over about 20 readings when they arrive in bursts: many steps
        far below the median spacing, as host time stamps of a USB or serial stream), and a note
        saying so, or None.

    Raises
    ------
    InputError
        Not finite, or a step back by more than a second (a restarted log: fit its parts apart).
    """
    t = np.asarray(t, dtype=float).ravel()
    if len(t) < 2 or not np.all(np.isfinite(t)):
        raise InputError(f"{name}: expected finite time stamps in seconds, found "
                         f"{'fewer than 2' if len(t) < 2 else 'NaN or infinite values'}")
    d = np.diff(t)
    back = np.flatnonzero(d < -TIME_BACK_TOLERANCE)
    if len(back):
        i = int(back[0]) + 1
        raise InputError(f"{name}: goes back by {-d[i - 1]:.3g} s at reading {i} (from {t[i - 1]:.6g} to {t[i]:.6g} s): "
                         "a restarted or concatenated log; fit each part on its own")
    span = t[-1] - t[0]
    if span <= 0:
        raise InputError(f"{name}: all time stamps are equal ({t[0]:.6g}); give the sampling rate (--fs)")
    mean_dt = span / (len(t) - 1)
    bursty = np.mean(d < 0.35 * mean_dt) > 0.3 or np.any(d < 0)
    if not bursty:
        return t, None
    k = 10
    pad = np.concatenate([np.full(k, np.nan), t, np.full(k, np.nan)])
    win = np.lib.stride_tricks.sliding_window_view(pad, 2 * k + 1)
    ts = np.nanmean(win, axis=1)
    idx = np.arange(len(t), dtype=float)
    edge = np.r_[np.arange(k), np.arange(len(t) - k, len(t))]  # a line through the ends
    for lo, hi in ((0, min(len(t), 2 * k + 1)), (max(0, len(t) - 2 * k - 1), len(t))):
        c = np.polyfit(idx[lo:hi], t[lo:hi], 1)
        sel = edge[(edge >= lo) & (edge < hi)]
        ts[sel] = np.polyval(c, idx[sel])
    ts = np.maximum.accumulate(ts)
    note = (f"{name}: the time stamps arrive in bursts ({100 * np.mean(d < 0.35 * mean_dt):.0f} % of the steps are "
            f"under a third of the mean spacing {1000 * mean_dt:.3g} ms): host time stamps; they were spread out by a "
            f"running mean over {2 * k + 1} readings")
    return ts, note


def _usable_gyro(w: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """A mask of usable gyroscope readings (finite, not saturated) and notes on those that are not."""
    ok = np.all(np.isfinite(w), axis=1)
    notes = []
    if not np.all(ok):
        notes.append(f"gyroscope: {int((~ok).sum())} readings missing (NaN); the windows over them are left out")
    for a in range(3):
        v = np.abs(w[ok, a])
        if not len(v):
            continue
        top = v.max()
        at = v >= 0.999 * top
        if top > 0 and at.sum() >= 3 and at.mean() < 0.2:
            bad = np.zeros(len(w), dtype=bool)
            bad[np.flatnonzero(ok)[at]] = True
            ok &= ~bad
            notes.append(f"gyroscope: axis {'XYZ'[a]} saturated at {top:.4g} rad/s in {int(at.sum())} readings; "
                         "the windows over them are left out")
    return ok, notes


# ---- the problem ------------------------------------------------------------------------------
@dataclass
class Problem:
    """Everything the residuals need, in normalised coordinates."""

    xe: np.ndarray  # readings of the norm residual
    xk: np.ndarray  # window start and end readings
    xp: np.ndarray
    tk: np.ndarray
    tp: np.ndarray
    tg: np.ndarray
    w: np.ndarray  # gyroscope rates, rad/s
    sign: float = 1.0
    delay: float = 0.0
    tau: float | None = 0.1
    gvar: float = 0.0  # the gyroscope's white-noise angle variance per second, rad^2/s (per axis)
    te: np.ndarray | None = None  # times of the readings of the norm residual
    ze: np.ndarray | None = None  # covariates (centred, scaled) at the norm readings and the window ends
    zk: np.ndarray | None = None
    zp: np.ndarray | None = None

    def attitudes(self, beta: np.ndarray):
        C = integrate(self.tg - self.delay, self.sign * (self.w - beta), np.concatenate([self.tk, self.tp]))
        n = len(self.tk)
        return C[n:] @ np.transpose(C[:n], (0, 2, 1))

    def linearise(self, beta0: np.ndarray, eps: float = 1e-3):
        """Phi(beta0) and J of eq. (3)."""
        Phi0 = self.attitudes(beta0)
        J = np.empty((len(Phi0), 3, 3))
        for i in range(3):
            b = beta0.copy()
            b[i] += eps
            d = np.transpose(Phi0, (0, 2, 1)) @ self.attitudes(b)
            J[:, :, i] = _rotation().from_matrix(d).as_rotvec() / eps
        return Phi0, J


def _unpack(p, free_b, b_ref, fixed_ellipsoid, nk: int = 0):
    """(b, S, K, bias correction, rotation correction) of a parameter vector: the offset's free
    coordinates, S, the covariates' K (3 x nk), then the gyroscope's six; or only those six when the
    ellipsoid is ``fixed_ellipsoid`` = (b, S, K)."""
    q = free_b.shape[1]
    if fixed_ellipsoid is not None:
        b, S, K = fixed_ellipsoid
        rest = p
    else:
        b = b_ref + free_b @ p[:q]
        S = matrix_of("full", 3, p[q:q + 6])
        K = p[q + 6:q + 6 + 3 * nk].reshape(3, nk)
        rest = p[q + 6 + 3 * nk:]
    return b, S, K, rest[:3], rest[3:6]


def _moved(x, z, K):
    """Readings less the offset's motion K z (eq. 1 of spherecal.fit.covariates)."""
    return x if z is None or K.shape[1] == 0 else x - z @ K.T


def _residuals(p, prob: Problem, lin, R0, free_b, b_ref, sig_e, sig_g, fixed_ellipsoid=None, parts=False):
    nk = 0 if prob.ze is None else prob.ze.shape[1]
    b, S, K, dbeta, r = _unpack(p, free_b, b_ref, fixed_ellipsoid, nk)
    Phi0, J = lin
    R = _rotation().from_rotvec(r).as_matrix() @ R0
    ye = (_moved(prob.xe, prob.ze, K) - b) @ S
    ny = np.linalg.norm(ye, axis=1)
    g = np.linalg.norm((ye / ny[:, None]) @ S, axis=1)  # Sampson distance, geometric eq. (4)
    re = (ny - 1.0) / g / sig_e
    uk = (_moved(prob.xk, prob.zk, K) - b) @ S @ R  # R^T y_k as rows
    up = (_moved(prob.xp, prob.zp, K) - b) @ S @ R
    v = _rotate(J @ dbeta, uk)
    # in the readings' unit (S^-1 R e_g), eq. (4): the magnetometer's noise is the readings' whatever
    # S, the gyroscope's grows with the window and the raw radius det(S)^(-1/3)
    e = np.linalg.solve(S, R @ (up - np.einsum("nij,nj->ni", Phi0, v)).T).T
    var = kinematic_variance(prob, S, sig_e)
    e = e / np.sqrt(sig_g * var)[:, None]
    if parts:
        return re, e
    # the log-determinant of the parameter-dependent variance, eq. (4), split over the windows
    logdet = np.sqrt(np.maximum(3.0 * np.log(var / (2 * sig_e**2)), 0.0))
    rows = [re, e.ravel(), logdet, r / 1.0]
    if fixed_ellipsoid is None and prob.tau:
        theta = np.concatenate([np.zeros(3), params_of("full", 3, S)])
        rows.append(prior_residuals(theta, 3, "full", Prior(prob.tau))[0])
    return np.concatenate(rows)


def kinematic_variance(prob: "Problem", S: np.ndarray, sig_e: float) -> np.ndarray:
    """Variance per component of each window's residual, eq. (4): the two readings' noise plus the
    gyroscope's angle noise over the window, at the raw radius."""
    radius = abs(float(np.linalg.det(S))) ** (-1.0 / 3.0)
    return 2 * sig_e**2 + (2.0 / 3.0) * prob.gvar * (prob.tp - prob.tk) * radius**2


@dataclass
class GyroSolution:
    """The result of :func:`solve`: ellipsoid (normalised), gyroscope bias and rotation, noise, covariance."""

    b: np.ndarray
    S: np.ndarray
    beta: np.ndarray
    M: np.ndarray  # omega_mag = M (omega - beta); orthogonal, det = sign
    delay: float
    sig_e: float
    sig_g: float
    cov: np.ndarray | None  # of (b, S params) when the ellipsoid was fitted
    held_dir: np.ndarray | None
    n_windows: int
    K: np.ndarray = dc_field(default_factory=lambda: np.zeros((3, 0)))  # covariates' offset motion (normalised)


def start_rotation(prob: Problem, y_of, t: np.ndarray, x: np.ndarray, window: float, delays) -> tuple:
    """Closed-form start of (sign, R, beta, delay): linear least squares of the short-window
    differences (module docstring, Starts) over a grid of delays."""
    y = y_of(x)
    k, p = _pairs(t, window)
    if len(k) < 20:
        raise InsufficientDataError("time: too few pairs of readings a short window apart to use the gyroscope")
    T = (t[p] - t[k])[:, None]
    ybar = 0.5 * (y[k] + y[p])
    dy = (y[p] - y[k]) / T
    Y = _skew(ybar)  # (n, 3, 3)
    grid = np.asarray(delays, dtype=float)
    scores = np.array([_start_solve(prob, t, k, p, T, Y, dy, dd)[0] for dd in grid])
    i = int(np.argmin(scores))
    d = float(grid[i])
    if 0 < i < len(grid) - 1:
        a, b_, c = scores[i - 1:i + 2]
        den = a - 2 * b_ + c
        if den > 0:
            d = float(grid[i] + 0.5 * (a - c) / den * (grid[1] - grid[0]))
    sol = _start_solve(prob, t, k, p, T, Y, dy, d)[1]
    M = sol[:9].reshape(3, 3)
    c = sol[9:]
    U, sv, Vt = np.linalg.svd(M)
    Q = U @ Vt
    sign = float(np.sign(np.linalg.det(Q))) or 1.0
    R0 = sign * Q
    beta = Q.T @ c
    ratio = 1.0 / float(np.mean(sv)) if np.mean(sv) > 0 else float("inf")  # gyroscope's turning over the readings'
    return sign, R0, beta, d, ratio


def _start_solve(prob, t, k, p, T, Y, dy, d):
    cum = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (prob.w[1:] + prob.w[:-1]) * np.diff(prob.tg)[:, None], 0)])
    tgd = prob.tg - d
    ints = np.stack([np.interp(t[p], tgd, cum[:, a]) - np.interp(t[k], tgd, cum[:, a]) for a in range(3)], 1)
    wbar = ints / T
    A = np.concatenate([np.einsum("nij,nk->nijk", Y, wbar).reshape(len(k), 3, 9), -Y], axis=2).reshape(-1, 12)
    sol, *_ = np.linalg.lstsq(A, dy.ravel(), rcond=None)
    return float(np.sum((A @ sol - dy.ravel()) ** 2)), sol


def _kappa(e: np.ndarray) -> float:
    """Observed over predicted variance of the window residuals (robust: the median of the squared
    norm over that of a chi-square with 3 degrees of freedom, 2.366)."""
    return max(float(np.median(np.sum(e**2, axis=1))) / 2.366, 1e-12)


def gyro_noise_variance(w: np.ndarray, tg: np.ndarray) -> float:
    """The gyroscope's white-noise angle variance per second (rad^2/s, per axis): the variance of
    its second differences over 6 (1.4826 MAD), times the median sampling interval."""
    d2 = np.diff(w, 2, axis=0)
    if len(d2) < 10:
        return 0.0
    sig = np.mean([robust_sigma(d2[:, a] - np.median(d2[:, a]), 1e-12) for a in range(3)])
    return float(sig**2 / 6.0 * np.median(np.diff(tg)))


def _pairs(t: np.ndarray, window: float, valid: np.ndarray | None = None, seg: np.ndarray | None = None):
    """Index pairs (k, p): p the first reading at least ``window`` after k, within 1.5 windows, both
    ``valid`` and in the same ``seg`` (no unusable gyroscope interval between them)."""
    p = np.searchsorted(t, t + window)
    k = np.arange(len(t))
    ok = p < len(t)
    k, p = k[ok], p[ok]
    ok = (t[p] - t[k]) <= 1.5 * window
    if valid is not None:
        ok &= valid[k] & valid[p]
    if seg is not None:
        ok &= seg[k] == seg[p]
    return k[ok], p[ok]


def _even(idx: np.ndarray, m: int) -> np.ndarray:
    if len(idx) <= m:
        return idx
    return idx[np.linspace(0, len(idx) - 1, m).round().astype(int)]


def solve(xn: np.ndarray, t: np.ndarray, tg: np.ndarray, w: np.ndarray, valid: np.ndarray, b0: np.ndarray,
          S0: np.ndarray, *, window: float = WINDOW_S, estimate_delay: bool = True, tau: float | None = 0.1,
          fit_ellipsoid: bool = True, hold: np.ndarray | None = None, start=None,
          seg: np.ndarray | None = None, Z: np.ndarray | None = None, K0: np.ndarray | None = None) -> GyroSolution:
    """The maximum-likelihood estimate of eq. (2) from the start (b0, S0) (normalised coordinates).

    ``valid`` marks the readings usable (inliers of the plain fit, inside the gyroscope's usable
    span); ``hold`` a unit direction along which the offset is held at ``b0``; ``start`` a previous
    (sign, R0, beta, delay) to skip the closed-form start; ``Z`` (n, k) centred and scaled covariates
    and ``K0`` (3, k) the start of their offset motion (:mod:`spherecal.fit.covariates`).
    """
    nk = 0 if Z is None else Z.shape[1]
    K0 = np.zeros((3, nk)) if K0 is None else np.asarray(K0, dtype=float).reshape(3, nk)
    prob = Problem(xn[0:0], xn[0:0], xn[0:0], t[0:0], t[0:0], tg, w, tau=tau, gvar=gyro_noise_variance(w, tg))
    if start is None:
        delays = np.arange(-DELAY_GRID_S, DELAY_GRID_S + 1e-9, 0.01) if estimate_delay else [0.0]
        iv = np.flatnonzero(valid)
        xs = _moved(xn[iv], None if Z is None else Z[iv], K0)
        sign, R0, beta, delay, _ = start_rotation(prob, lambda x: (x - b0) @ S0, t[iv], xs, START_WINDOW_S, delays)
    else:
        sign, R0, beta, delay = start
    prob.sign, prob.delay = sign, delay
    k, p = _pairs(t, window, valid, seg)
    if len(k) < 20:
        raise InsufficientDataError(f"time: fewer than 20 pairs of usable readings {window:g} s apart: the recording "
                                    "is too short (or the gyroscope unusable) for a gyro-aided fit")
    sel = _even(np.arange(len(k)), MAX_READINGS)
    k, p = k[sel], p[sel]
    ie = _even(np.flatnonzero(valid), MAX_READINGS)
    prob.xe, prob.xk, prob.xp, prob.tk, prob.tp, prob.te = xn[ie], xn[k], xn[p], t[k], t[p], t[ie]
    if Z is not None:
        prob.ze, prob.zk, prob.zp = Z[ie], Z[k], Z[p]
    if hold is not None:
        h = hold / np.linalg.norm(hold)
        free_b = np.linalg.svd(np.eye(3) - np.outer(h, h))[0][:, :2]
    else:
        free_b = np.eye(3)
    q = free_b.shape[1]
    b_ref = b0.copy()
    fixed = None if fit_ellipsoid else (b0, S0, K0)
    ell0 = np.concatenate([np.zeros(q), params_of("full", 3, S0), K0.ravel()]) if fit_ellipsoid else np.zeros(0)
    p_ell = ell0
    r_acc = np.zeros(3)
    sig_e = sig_g = None
    for it in range(4):
        lin = prob.linearise(beta)
        if sig_e is None:
            pe = np.concatenate([p_ell, np.zeros(3), r_acc])
            re, _ = _residuals(pe, prob, lin, R0, free_b, b_ref, 1.0, 1.0, fixed, parts=True)
            sig_e = robust_sigma(re, 1e-6)
            _, e = _residuals(pe, prob, lin, R0, free_b, b_ref, sig_e, 1.0, fixed, parts=True)
            sig_g = _kappa(e)
        p0 = np.concatenate([p_ell, np.zeros(3), r_acc])
        args = (prob, lin, R0, free_b, b_ref, sig_e, sig_g, fixed)
        pe = huber_lm(_residuals, p0, args)
        n_ell = len(p_ell)
        p_ell = pe[:n_ell]
        dbeta = pe[n_ell:n_ell + 3]
        r_acc = pe[n_ell + 3:n_ell + 6]
        beta = beta + dbeta
        pe = np.concatenate([p_ell, np.zeros(3), r_acc])
        lin_new = prob.linearise(beta)
        re, _ = _residuals(pe, prob, lin_new, R0, free_b, b_ref, 1.0, 1.0, fixed, parts=True)
        new_e = robust_sigma(re, 1e-6)
        _, e = _residuals(pe, prob, lin_new, R0, free_b, b_ref, new_e, 1.0, fixed, parts=True)
        new_g = _kappa(e)
        done = np.linalg.norm(dbeta) < 1e-5 and abs(new_e / sig_e - 1) < 0.05 and abs(new_g / sig_g - 1) < 0.05
        sig_e, sig_g = new_e, new_g
        if done:
            break
        if estimate_delay and it == 0:
            _refine_delay(prob, np.concatenate([p_ell, np.zeros(3), r_acc]), beta, R0, free_b, b_ref, sig_e, sig_g,
                          fixed)
    lin = prob.linearise(beta)
    pe = np.concatenate([p_ell, np.zeros(3), r_acc])
    b, S, K, _, _ = _unpack(pe, free_b, b_ref, fixed, nk)
    R = _rotation().from_rotvec(r_acc).as_matrix() @ R0
    cov = None
    held_dir = None if hold is None else hold / np.linalg.norm(hold)
    if fit_ellipsoid:
        args = (prob, lin, R0, free_b, b_ref, sig_e, sig_g, fixed)
        Jm = _jacobian(pe, args)
        cz = sandwich(Jm, _residuals(pe, *args), prob, window)
        # back to (b (3), S params (6))
        T = np.zeros((9, len(pe)))
        T[:3, :q] = free_b
        T[3:9, q:q + 6] = np.eye(6)
        cov = T @ cz @ T.T
    return GyroSolution(b, S, beta, sign * R, prob.delay, sig_e, sig_g, cov, held_dir, len(k), K)


def huber_lm(fun, p0: np.ndarray, args: tuple, c: float = HUBER_C, max_iter: int = 25) -> np.ndarray:
    """Levenberg-Marquardt on the normal equations with Huber weights (IRLS), the Jacobian by
    forward differences: a few parameters against many residuals, so J^T J is small."""
    p = p0.copy()

    def cost(r):
        a = np.abs(r)
        return float(np.sum(np.where(a <= c, 0.5 * a**2, c * a - 0.5 * c**2)))

    r = fun(p, *args)
    f = cost(r)
    lam = 1e-3
    for _ in range(max_iter):
        J = _jacobian(p, args, f0=r, fun=fun)
        w = np.minimum(1.0, c / np.maximum(np.abs(r), 1e-300))
        Jw = J * w[:, None]
        H = J.T @ Jw
        g = Jw.T @ r
        improved = False
        for _ in range(8):
            step = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), -g)
            pn = p + step
            rn = fun(pn, *args)
            fn = cost(rn)
            if np.isfinite(fn) and fn < f:
                improved = True
                done = f - fn < 1e-10 * max(f, 1.0)
                p, r, f = pn, rn, fn
                lam = max(lam / 10, 1e-9)
                break
            lam *= 10
        if not improved or done:
            break
    return p


def sandwich(J: np.ndarray, r: np.ndarray, prob: Problem, window: float) -> np.ndarray:
    """Covariance of the estimate, eq. (5): H^-1 B H^-1 with H = J^T J and B the sum over batches
    of two windows of contiguous time of (J_b^T r_b)(J_b^T r_b)^T (the prior's rows counted as
    in H). Overlapping windows share the gyroscope's noise, which J^T J alone would count many
    times over."""
    ne, nk = len(prob.xe), len(prob.tk)
    t_rows = np.concatenate([prob.te, np.repeat(prob.tk, 3), prob.tk])
    nd = ne + 4 * nk
    Jd, rd = J[:nd], r[:nd]
    H = J.T @ J
    batch = np.floor((t_rows - t_rows.min()) / (2 * window)).astype(int)
    G = np.zeros((batch.max() + 1, J.shape[1]))
    np.add.at(G, batch, Jd * rd[:, None])
    B = G.T @ G + J[nd:].T @ J[nd:]
    Hi = np.linalg.pinv(H)
    return Hi @ B @ Hi


def _refine_delay(prob: Problem, p, beta, R0, free_b, b_ref, sig_e, sig_g, fixed) -> None:
    """The delay minimising the kinematic cost with everything else held (bounded, +-0.1 s about
    the start); sets ``prob.delay``."""
    from scipy.optimize import minimize_scalar

    d0 = prob.delay

    def cost(d):
        prob.delay = d
        lin = (prob.attitudes(beta), np.zeros((len(prob.tk), 3, 3)))
        _, e = _residuals(p, prob, lin, R0, free_b, b_ref, sig_e, sig_g, fixed, parts=True)
        return float(np.sum(np.minimum(e**2, 9.0)))

    r = minimize_scalar(cost, bounds=(d0 - 0.1, d0 + 0.1), method="bounded", options={"xatol": 1e-3})
    prob.delay = float(r.x) if r.fun <= cost(d0) else d0


def _jacobian(p, args, h=1e-6, f0=None, fun=None):
    fun = fun or _residuals
    f0 = fun(p, *args) if f0 is None else f0
    J = np.empty((len(f0), len(p)))
    for i in range(len(p)):
        dp = p.copy()
        dp[i] += h
        J[:, i] = (fun(dp, *args) - f0) / h
    return J


def heldout_terms(sol: GyroSolution, xn, t, tg, w, valid, window, seg=None, Z=None) -> tuple[np.ndarray, np.ndarray]:
    """The Huber terms of the residuals (2) of ``sol`` over the readings ``valid``, as one value per
    reading (norm term, plus the kinematic term of the window that starts there; sigmas of ``sol``)."""
    sign = float(np.sign(np.linalg.det(sol.M)))
    R = sign * sol.M
    k, p = _pairs(t, window, valid, seg)
    iv = np.flatnonzero(valid)
    if len(k) < 5:
        return np.zeros(0), np.zeros(0)
    prob = Problem(xn[iv], xn[k], xn[p], t[k], t[p], tg, w, sign=sign, delay=sol.delay, gvar=gyro_noise_variance(w, tg))
    if Z is not None:
        prob.ze, prob.zk, prob.zp = Z[iv], Z[k], Z[p]
    lin = (prob.attitudes(sol.beta), np.zeros((len(k), 3, 3)))
    re, e = _residuals(np.zeros(6), prob, lin, R, np.eye(3), sol.b, sol.sig_e, sol.sig_g, (sol.b, sol.S, sol.K), parts=True)

    def hub(z):
        return np.where(np.abs(z) <= 2.0, 0.5 * z**2, 2.0 * np.abs(z) - 2.0)

    term = np.zeros(len(t))
    term[iv] = hub(re)
    term[k] += np.sum(hub(e), axis=1)
    return t[iv], term[iv]


def compare_heldout(gyro: GyroSolution, plain: GyroSolution, sigmas: GyroSolution, xn, t, tg, w, test, window,
                    seg=None, Z=None) -> dict:
    """Held-out scores (mean Huber term per reading, with the noise levels of ``sigmas``) of the
    gyro-aided and the plain fit, and the standard error of their difference (batch means over
    batches of two windows, for the residuals' correlation in time)."""
    g = replace(gyro, sig_e=sigmas.sig_e, sig_g=sigmas.sig_g)
    pl = replace(plain, sig_e=sigmas.sig_e, sig_g=sigmas.sig_g)
    tt, a = heldout_terms(g, xn, t, tg, w, test, window, seg, Z)
    _, b = heldout_terms(pl, xn, t, tg, w, test, window, seg, Z)
    if len(a) < 20:
        raise InsufficientDataError("time: too few held-out readings to compare the fits")
    d = a - b
    batch = np.floor((tt - tt[0]) / (2 * window)).astype(int)
    sums = np.bincount(batch, d)
    cnt = np.bincount(batch)
    m = sums[cnt > 0] / cnt[cnt > 0]
    se = float(np.std(m, ddof=1) / np.sqrt(len(m))) if len(m) > 2 else float("inf")
    return {"gyro": float(a.mean()), "plain": float(b.mean()), "difference": float(d.mean()), "standard_error": se}


# ---- the entry point ------------------------------------------------------------------------------
def check_rates(w: np.ndarray) -> None:
    """Refuse gyroscope rates too large for rad/s (beyond any MEMS range: they are deg/s)."""
    v = np.abs(w[np.all(np.isfinite(w), axis=1)])
    if len(v) and np.percentile(v, 99) > MAX_RATE:
        raise InputError(f"gyro units: expected rates in rad/s, found {np.percentile(v, 99):.4g} at the 99th percentile, "
                         f"beyond any gyroscope's range ({MAX_RATE:g} rad/s): the rates are in deg/s; state "
                         "--gyro-units deg/s (gyro_units='deg/s')")


def fit_gyro(samples: ArrayLike, gyro: ArrayLike, time: ArrayLike, options: FitOptions | None = None, *,
             gyro_time: ArrayLike | None = None, gyro_units: str = "rad/s", window: float = WINDOW_S,
             estimate_delay: bool = False, covariates: Mapping[str, ArrayLike] | None = None,
             metadata: dict | None = None, rows: ArrayLike | None = None, **option_values: Any) -> Calibration:
    """Gyro-aided fit of a magnetometer: the ellipsoid, the gyroscope's bias and its axes (module docstring).

    Parameters
    ----------
    samples : array_like, shape (n, 3)
        Raw magnetometer readings.
    gyro : array_like, shape (m, 3)
        Gyroscope rates, at the magnetometer's times (``gyro_time`` None) or at ``gyro_time``.
    time : array_like, shape (n,)
        Time stamps of the readings in seconds (host stamps that arrive in bursts are spread out).
    options : FitOptions, optional
        As :func:`spherecal.fit` (field, model, prior, checks, ...).
    gyro_time : array_like, shape (m,), optional
        Time stamps of the gyroscope's readings, on the same clock.
    gyro_units : {"rad/s", "deg/s"}
        Unit of ``gyro``; the bias is reported in it.
    window : float
        Seconds between the two readings of each kinematic residual (eq. 2).
    estimate_delay : bool
        Estimate the delay between the two streams (within +-0.3 s).
    covariates : mapping of str to array_like, optional
        Columns the offset moves with (current, throttle, temperature), one value per reading: selected
        by :func:`spherecal.fit.covariates.fit_covariates`, then their offset motion is estimated with
        the rest (the offset of eq. 2 becomes that of eq. 1 there).
    metadata : dict, optional
        Entries merged into the calibration's metadata.
    rows : array_like of int, shape (n,), optional
        The readings' row numbers in the recording (a part of it), which the report gives.
    **option_values
        Any field of :class:`FitOptions`.

    Returns
    -------
    Calibration
        With ``gyro_bias`` (in ``gyro_units``) and ``mag_to_gyro`` set; ``method`` is
        ``"gyro-aided"``, or the plain fit's when the gyroscope did not improve the held-out
        score (the reason is among the warnings).

    Raises
    ------
    InputError
        Bad shapes, time stamps that go back, rates in deg/s stated as rad/s (or the reverse).
    InsufficientDataError
        As :func:`spherecal.fit`, or too short a recording for the windows.

    Examples
    --------
    >>> import spherecal
    >>> from spherecal.simulate import simulate_vehicle
    >>> s = simulate_vehicle("yaw10", seconds=30, fs=25, seed=5)  # turns, +-10 deg of tilt
    >>> cal = fit_gyro(s.raw, s.gyro, s.time)
    >>> cal.method, bool(np.abs(cal.gyro_bias - s.gyro_bias).max() < 0.005)
    ('gyro-aided', True)
    >>> bool(s.score(cal)["norm_rms"] < s.score(spherecal.fit(s.raw, checks=False))["norm_rms"] / 3)
    True
    """
    from .core import renumbered
    from .prepare import check_rows

    opts = options_from(options, option_values)
    given = check_rows(rows, len(np.asarray(samples)))
    with single_blas_thread():
        cal = _fit_gyro(samples, gyro, time, opts, gyro_time, gyro_units, window, estimate_delay, metadata,
                        covariates, given)
    return renumbered(cal, given)


def _fit_gyro(samples, gyro, time, opts: FitOptions, gyro_time, gyro_units, window, estimate_delay,
              metadata, covariates=None, given=None) -> Calibration:
    from .core import fit

    x = np.asarray(samples, dtype=float)
    w = np.asarray(gyro, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3:
        raise InputError(f"samples: expected shape (n, 3), found {x.shape}")
    if w.ndim != 2 or w.shape[1] != 3:
        raise InputError(f"gyro: expected shape (m, 3), found {w.shape}")
    if gyro_units not in GYRO_UNITS:
        raise InputError(f"gyro_units: expected 'rad/s' or 'deg/s', found {gyro_units!r}")
    scale = DEG if gyro_units == "deg/s" else 1.0
    t_raw = np.asarray(time, dtype=float).ravel()
    if len(t_raw) != len(x):
        raise InputError(f"time: expected {len(x)} stamps (one per reading), found {len(t_raw)}")
    notes: list[str] = []
    t, note = clean_time(t_raw, "time")
    notes += [note] if note else []
    if gyro_time is None:
        if len(w) != len(x):
            raise InputError(f"gyro: expected {len(x)} rates (one per reading) without gyro_time, found {len(w)}")
        tg = t
    else:
        tg, note = clean_time(gyro_time, "gyro_time")
        notes += [note] if note else []
        if len(tg) != len(w):
            raise InputError(f"gyro_time: expected {len(w)} stamps (one per gyroscope reading), found {len(tg)}")
    w = w * scale
    if gyro_units == "rad/s":
        check_rates(w)
    ok_g, gnotes = _usable_gyro(w)
    notes += gnotes
    if ok_g.sum() < 10:
        raise InsufficientDataError("gyro: fewer than 10 usable gyroscope readings")
    tg, w, ok_g = _strictly_increasing(tg, w, ok_g)
    bad_cum = np.concatenate([[0], np.cumsum(~(ok_g[1:] & ok_g[:-1]))])
    w = np.where(ok_g[:, None], w, 0.0)
    meta = dict(metadata or {})
    fin = np.all(np.isfinite(x), axis=1)
    if covariates:
        from .covariates import fit_covariates  # here: it builds on this module's huber_lm

        plain = fit_covariates(x, covariates, opts, metadata=meta, time_check=False)
    else:
        plain = fit(x, opts, metadata=meta, time_check=False)  # step 9 runs on the result, below
    terms = plain.offset_terms or {}
    C = np.column_stack([np.asarray(covariates[k], dtype=float).ravel() for k in terms]) if terms else None
    if C is not None:
        fin &= np.all(np.isfinite(C), axis=1)
    inside = (t >= tg[0]) & (t <= tg[-1]) & fin
    out = np.zeros(len(x), dtype=bool)
    if plain.quality is not None and len(plain.quality.outliers):
        out[np.asarray(plain.quality.outliers, dtype=int)] = True
    valid = inside & ~out
    # a window must not span an unusable gyroscope interval: readings are numbered by the count of
    # unusable intervals before them, and a window's ends must share that number
    seg = bad_cum[np.clip(np.searchsorted(tg, t, side="right") - 1, 0, len(tg) - 1)]
    centre = np.mean(x[fin], axis=0)
    s = float(np.sqrt(np.mean(np.sum((x[fin] - centre) ** 2, axis=1))))
    xn = np.where(fin[:, None], (x - centre) / s, 0.0)
    Z = Kn = None
    moved = np.zeros_like(x)  # the offset's motion with the covariates, raw units
    off_mean = np.asarray(plain.offset, dtype=float)
    if C is not None:
        cm, csd = C[fin].mean(axis=0), C[fin].std(axis=0)
        Z = np.where(fin[:, None], (C - cm) / csd, 0.0)
        kv = np.column_stack([np.asarray(v) for v in terms.values()])  # raw unit per unit, (3, k)
        off_mean = off_mean + kv @ cm
        Kn = kv * csd / s
        moved = s * Z @ Kn.T
    b0 = (off_mean - centre) / s
    M0 = np.asarray(plain.matrix) * s / plain.field
    S0 = _sqrtm_psd(M0.T @ M0)
    xs_start = _moved(xn, Z, Kn) if Z is not None else xn
    delays = np.arange(-DELAY_GRID_S, DELAY_GRID_S + 1e-9, 0.01) if estimate_delay else [0.0]
    iv = np.flatnonzero(valid)
    if len(iv) < 50:
        raise InsufficientDataError("time: fewer than 50 readings inside the gyroscope's span")
    prob = Problem(xn[0:0], xn[0:0], xn[0:0], t[0:0], t[0:0], tg, w)
    sign, R0, beta0, delay, ratio = start_rotation(prob, lambda z: (z - b0) @ S0, t[iv], xs_start[iv], START_WINDOW_S,
                                                   delays)
    _check_ratio(ratio, gyro_units)
    start = (sign, R0, beta0, delay)
    tau = opts.prior if opts.prior and opts.prior > 0 else None
    base = dict(window=window, estimate_delay=estimate_delay, tau=tau, seg=seg, Z=Z, K0=Kn)
    planar = plain.model.startswith("planar")
    # held-out comparison: plain and gyro-aided fits on 8 of 10 blocks, scored on the other 2
    blocks = np.minimum((np.arange(len(x)) * HOLDOUT_BLOCKS) // len(x), HOLDOUT_BLOCKS - 1)
    test = np.isin(blocks, HOLDOUT) & valid
    train = ~np.isin(blocks, HOLDOUT) & valid
    verdict = None
    scores = {}
    if not planar:
        try:
            plain_tr = fit((x - moved)[train], replace(opts, checks=False))
            bt = (plain_tr.offset - centre) / s
            Mt = np.asarray(plain_tr.matrix) * s / plain_tr.field
            St = _sqrtm_psd(Mt.T @ Mt)
            g_plain = solve(xn, t, tg, w, train, bt, St, fit_ellipsoid=False, start=start, **base)
            g_tr = solve(xn, t, tg, w, train, bt, St, start=start, **base)
            scores = compare_heldout(g_tr, g_plain, g_tr, xn, t, tg, w, test, window, seg, Z)
            if scores["difference"] > HOLDOUT_SE * scores["standard_error"]:
                verdict = (f"the gyro-aided fit scored worse than the plain one on held-out readings (mean "
                           f"{scores['gyro']:.4g} against {scores['plain']:.4g}, more than {HOLDOUT_SE:g} standard errors "
                           f"of {scores['standard_error']:.2g}; two of ten blocks held out): the gyroscope does not "
                           "agree with the magnetometer (another device, a scale-factor error, unsynchronised time "
                           "stamps?); the plain fit is reported")
        except InsufficientDataError as exc:
            verdict = f"the held-out comparison could not be made ({exc}): the plain fit is reported"
    gyro_meta = {"window_s": window, "delay_s": float(delay), "handedness": int(sign), "heldout_scores": scores,
                 "rate_ratio": ratio}
    if planar or verdict is not None:
        g = solve(xn, t, tg, w, valid, b0, S0, fit_ellipsoid=False, start=start, **base)
        why = verdict or ("the readings lie in a plane: the offset along the turning axis cannot be found with or "
                          "without a gyroscope (held as the planar model says); the planar fit is reported")
        return _in_time(_with_gyro(plain, g, s, scale, notes + [why], {**gyro_meta, "chosen": "plain", "reason": why},
                                   method=plain.method), x, t, fin, opts, C, given)
    g = solve(xn, t, tg, w, valid, b0, S0, start=start, **base)
    if g.sig_g > KAPPA_MAX:
        why = (f"the gyroscope does not agree with the magnetometer: the readings turn unlike the integrated rates "
               f"(window residuals {np.sqrt(g.sig_g):.2g} times the two sensors' noise; 1 expected; another device's "
               "gyroscope, other columns, a scale-factor error, or time stamps out of step?): the plain fit is reported")
        gp = solve(xn, t, tg, w, valid, b0, S0, fit_ellipsoid=False, start=start, **base)
        return _in_time(_with_gyro(plain, gp, s, scale, notes + [why], {**gyro_meta, "chosen": "plain", "reason": why},
                                   method=plain.method), x, t, fin, opts, C, given)
    held = []
    cb = g.cov[:3, :3] if g.cov is not None else None
    if cb is not None and np.all(np.isfinite(cb)):
        lam, V = np.linalg.eigh(0.5 * (cb + cb.T))
        if np.sqrt(max(lam[-1], 0)) > OFFSET_UNDETERMINED:
            v = V[:, -1]
            g = solve(xn, t, tg, w, valid, b0, S0, hold=v, start=(float(np.sign(np.linalg.det(g.M))),
                                                                       float(np.sign(np.linalg.det(g.M))) * g.M,
                                                                       g.beta, g.delay), **base)
            vv = np.round(v * np.sign(v[np.argmax(np.abs(v))]), 3).tolist()
            held.append(f"offset along {vv} held at the plain fit's value: the rotations seen leave it undetermined "
                        f"(posterior std {np.sqrt(lam[-1]):.2f} radii with the gyroscope); under pure yaw the offset "
                        "along the yaw axis cannot be found with or without a gyroscope")
    return _assemble(plain, g, xn, valid, centre, s, scale, opts, notes, held, {**gyro_meta, "chosen": "gyro"},
                     Z=Z, covariate_names=list(terms), C=C, fin=fin, t=t, given=given)


def _in_time(cal: Calibration, x: np.ndarray, t: np.ndarray, fin: np.ndarray, opts: FitOptions,
             C: np.ndarray | None, given: np.ndarray | None) -> Calibration:
    """Step 9 of :mod:`spherecal.fit.core` and the refusal rules on the readings the calibration takes
    as they are (the covariates' offsets taken out), in their order."""
    from .core import check_in_time

    rows = np.flatnonzero(fin)
    xc = x[rows]
    if C is not None and cal.offset_terms:
        xc = xc - C[rows] @ np.column_stack([np.asarray(v) for v in cal.offset_terms.values()]).T
    out = np.asarray(cal.quality.outliers, dtype=np.int64) if cal.quality is not None else np.zeros(0, dtype=np.int64)
    return check_in_time(cal, xc, opts, time=t[rows], rows=rows if given is None else given[rows],
                         fitted=~np.isin(rows, out))


def _check_ratio(ratio: float, units: str) -> None:
    lo, hi = RATE_RATIO_RANGE
    if lo <= ratio <= hi or not np.isfinite(ratio):
        return
    if 57.3 * lo <= ratio <= 57.3 * hi:
        raise InputError(f"gyro units: the gyroscope reports {ratio:.3g} times the turning of the magnetometer's readings "
                         f"with the rates in {units}: they are in deg/s; state --gyro-units deg/s (gyro_units='deg/s')")
    if lo / 57.3 <= ratio <= hi / 57.3:
        raise InputError(f"gyro units: the gyroscope reports {ratio:.3g} times the turning of the magnetometer's readings "
                         f"with the rates in {units}: they are in rad/s; state --gyro-units rad/s (gyro_units='rad/s')")
    raise InputError(f"gyro: the gyroscope reports {ratio:.3g} times the turning of the magnetometer's readings (1 "
                     "expected): are these the gyroscope columns of the same device, in rad/s or deg/s?")


def _strictly_increasing(tg, w, ok):
    keep = np.concatenate([[True], np.diff(tg) > 0])
    if keep.all():
        return tg, w, ok
    return tg[keep], w[keep], ok[keep]


def _sqrtm_psd(A):
    lam, V = np.linalg.eigh(0.5 * (A + A.T))
    return (V * np.sqrt(np.maximum(lam, 0))) @ V.T


def _gyro_fields(g: GyroSolution, scale: float) -> dict:
    return {"gyro_bias": g.beta / scale, "mag_to_gyro": g.M.T}


def _with_gyro(cal: Calibration, g: GyroSolution, s, scale, notes, gyro_meta, method) -> Calibration:
    meta = dict(cal.metadata)
    meta["fit"] = {**meta.get("fit", {}), "gyro": _gyro_meta(g, gyro_meta)}
    q = cal.quality
    if q is not None:
        q = replace(q, warnings=tuple(q.warnings) + tuple(notes))
    return cal.replace(metadata=meta, quality=q, method=method, **_gyro_fields(g, scale))


def _gyro_meta(g: GyroSolution, extra: dict) -> dict:
    return {**extra, "delay_s": float(g.delay), "windows": int(g.n_windows), "sigma_norm": float(g.sig_e),
            "sigma_kinematic": float(g.sig_g)}


def _assemble(plain, g: GyroSolution, xn, valid, centre, s, scale, opts, notes, held, gyro_meta, *, Z=None,
              covariate_names=(), C=None, fin=None, t=None, given=None) -> Calibration:
    from .core import changes, judge, with_time_check
    from .prepare import prepare
    from .solution import Frame, Solution, assemble

    theta = np.concatenate([g.b, params_of("full", 3, g.S)])
    x = xn * s + centre
    moved = s * (Z @ g.K.T) if Z is not None and g.K.shape[1] else np.zeros_like(x)
    xc = x - moved  # the readings with the offset's motion taken out: the quality figures are of these
    ok = np.all(np.isfinite(xc), axis=1) if fin is None else fin
    prep = prepare(xc[ok], robust=False)
    frame = Frame(centre, s, np.eye(3))
    r = np.linalg.norm((_moved(xn, Z, g.K) - g.b) @ g.S, axis=1) - 1.0
    inlier = np.abs(r) <= TUKEY_C * g.sig_e
    sol = Solution(theta, "full", frame, g.cov, g.sig_e, inlier[ok], float("nan"), {},
                   tuple(held), int(valid.sum()), f"gyro-aided, {g.n_windows} windows", (),
                   corr_time=correlation_time(r[valid]), notes={"gyro": _gyro_meta(g, gyro_meta)})
    meta = dict(plain.metadata)
    cm_info = meta.get("covariates") or {}
    notes = [f"covariate {n!r} explains nothing (the information criterion did not improve with it): dropped"
             for n in cm_info.get("dropped", [])] + ([cm_info["reason"]] if cm_info.get("reason") else []) + list(notes)
    cal = assemble(prep, sol, field=opts.field, method="gyro-aided", sensor=opts.sensor, units=opts.units,
                   calibrated_units=opts.calibrated_units, metadata=meta)
    rows = np.flatnonzero(ok)  # step 9 on the compensated readings, which this offset takes
    rows = rows if given is None else given[rows]
    tc = changes.examine(xc[ok], cal.offset, cal.matrix, cal.field, rows=rows, fitted=inlier[ok],
                         time=None if t is None else t[ok])
    cal = with_time_check(cal, tc).replace(**_gyro_fields(g, scale))
    if covariate_names:
        cm, csd = C[ok].mean(axis=0), C[ok].std(axis=0)
        per = {n: s * g.K[:, j] / csd[j] for j, n in enumerate(covariate_names)}
        off0 = cal.offset - sum(per[n] * cm[j] for j, n in enumerate(covariate_names))
        cov_meta = dict(meta.get("covariates") or {})
        cov_meta["gyro_aided_per_unit"] = {n: v.tolist() for n, v in per.items()}
        meta = {**dict(cal.metadata), "covariates": cov_meta}
        cal = cal.replace(offset=off0, offset_terms=per, metadata=meta, method="gyro-aided+covariates")
        notes = list(notes) + ["with covariates the quality figures are those of the readings with the offset's "
                               "motion taken out"]
    if notes and cal.quality is not None:
        cal = cal.replace(quality=replace(cal.quality, warnings=tuple(cal.quality.warnings) + tuple(notes)))
    return judge(cal, opts.nominal_gain, opts.checks)
