r"""Algebraic ellipsoid fits: the starting points of the geometric refinement, and the paper baseline.

All functions work on *normalised* coordinates (cloud centred and scaled to unit RMS radius, see
:mod:`spherecal.fit.core`), which keeps the moment matrices well conditioned whatever the units.

General quadric
    :math:`a x^2 + b y^2 + c z^2 + 2f yz + 2g xz + 2h xy + 2p x + 2q y + 2r z + d = 0`, i.e.
    :math:`v^\top D(x) = 0` with the design row

    .. math:: D(x) = (x^2, y^2, z^2, 2yz, 2xz, 2xy, 2x, 2y, 2z, 1). \qquad (1)

    With :math:`Q = [[a,h,g],[h,b,f],[g,f,c]]` and :math:`w = (p,q,r)` the centre is
    :math:`x_0 = -Q^{-1}w` and :math:`(x-x_0)^\top A (x-x_0) = 1` with
    :math:`A = Q / (x_0^\top Q x_0 - d)`; it is an ellipsoid iff :math:`A \succ 0`.

Li & Griffiths (2004), "Least squares ellipsoid specific fitting", GMP 2004, eqs. (8)-(15)
    Minimise :math:`v^\top S v` with :math:`S = \frac1n\sum D D^\top` subject to
    :math:`4J - I^2 = 1` (:math:`I = a+b+c`, :math:`J = ab+bc+ac-f^2-g^2-h^2`), which implies an
    ellipsoid whenever the shortest axis is at least half the longest (always the case for a
    sensor after normalisation). Splitting :math:`v = (v_1, v_2)` (6 quadratic, 4 linear terms)
    and :math:`S` accordingly, :math:`v_2 = -S_{22}^{-1}S_{21}v_1` and :math:`v_1` is the
    eigenvector of :math:`C_1^{-1}(S_{11} - S_{12}S_{22}^{-1}S_{21})` with the single positive
    eigenvalue, where :math:`C_1` holds the constraint (k = 4):
    :math:`C_1 = [[-1,1,1],[1,-1,1],[1,1,-1]] \oplus \mathrm{diag}(-4,-4,-4)`.

Adjusted least squares, Kukush, Markovsky & Van Huffel (2004), "Consistent estimation in an
implicit quadratic measurement error model", CSDA 47, sec. 3-4
    With Gaussian noise of variance :math:`\sigma^2` on every coordinate, :math:`E[\tilde x^k]` is
    biased; the unbiased substitutes are the Hermite polynomials
    :math:`h_0=1, h_1=x, h_2=x^2-\sigma^2, h_3=x^3-3\sigma^2x, h_4=x^4-6\sigma^2x^2+3\sigma^4`
    and the moment :math:`\overline{x^a y^b z^c}` is replaced by
    :math:`\overline{h_a(x)h_b(y)h_c(z)}`. This gives :math:`\psi(\sigma^2) = \Psi_0 + \sigma^2\Psi_1
    + \sigma^4\Psi_2` (eq. 21); :math:`\hat\sigma^2` is the smallest value making
    :math:`\psi` singular (eq. 24). We use :math:`\psi(\hat\sigma^2)` in place of :math:`S` in the
    Li-Griffiths step, which removes the noise bias of the start (it matters on partial clouds).

Paper baseline (the published method this project starts from)
    Centre by the mean :math:`\bar x`, then ordinary least squares of
    :math:`[x^2, y^2, z^2]\,\theta = 1` with :math:`\theta = (1/a^2, 1/b^2, 1/c^2)`, solved from the
    moment matrix by :func:`spherecal.fit.core.fit_paper`.

Kasa (1976) sphere / circle
    Linear least squares of :math:`|x|^2 = 2 x_0^\top x + c`; radius :math:`\sqrt{c + |x_0|^2}`.
"""

from __future__ import annotations

from functools import lru_cache
from itertools import combinations_with_replacement

import numpy as np

# exponents (x, y, z) and coefficient of each column of the design row (1)
_EXPONENTS = np.array(
    [(2, 0, 0), (0, 2, 0), (0, 0, 2), (0, 1, 1), (1, 0, 1), (1, 1, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 0, 0)]
)
_COEFS = np.array([1, 1, 1, 2, 2, 2, 2, 2, 2, 1], dtype=float)
# Hermite-type deconvolution: h_a(x) = sum_k _HERMITE[a][k] * x^k * (sigma^2)^((a-k)/2)
_HERMITE = {0: {0: 1.0}, 1: {1: 1.0}, 2: {2: 1.0, 0: -1.0}, 3: {3: 1.0, 1: -3.0}, 4: {4: 1.0, 2: -6.0, 0: 3.0}}


def design(x: np.ndarray) -> np.ndarray:
    """The (n, 10) design matrix of eq. (1)."""
    x0, y0, z0 = x[:, 0], x[:, 1], x[:, 2]
    return np.column_stack([x0 * x0, y0 * y0, z0 * z0, 2 * y0 * z0, 2 * x0 * z0, 2 * x0 * y0,
                            2 * x0, 2 * y0, 2 * z0, np.ones_like(x0)])


def design_rows(X: np.ndarray) -> np.ndarray:
    """The transposed design matrix (10, n) of readings given as columns X (3, n)."""
    x0, y0, z0 = X[0], X[1], X[2]
    D = np.empty((10, X.shape[1]))
    np.multiply(x0, x0, out=D[0])
    np.multiply(y0, y0, out=D[1])
    np.multiply(z0, z0, out=D[2])
    np.multiply(y0, z0, out=D[3])
    np.multiply(x0, z0, out=D[4])
    np.multiply(x0, y0, out=D[5])
    D[3:6] *= 2
    np.multiply(X, 2, out=D[6:9])
    D[9] = 1.0
    return D


def moment_sum(X: np.ndarray) -> np.ndarray:
    """Sum of D D^T (10 x 10) over readings given as columns X (3, n)."""
    D = design_rows(X)
    return D @ D.T


def moment_matrix(x: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """S = mean of D D^T (10 x 10); it holds every raw moment of degree <= 4 (in bounded memory)."""
    S = np.zeros((10, 10))
    for i in range(0, len(x), chunk):
        S += moment_sum(np.ascontiguousarray(x[i:i + chunk].T))
    return S / len(x)


@lru_cache(maxsize=1)
def _moment_layout():
    """The 35 exponents (a, b, c) with a+b+c <= 4, and for each an (i, j) entry of S holding it."""
    exps, where = [], []
    for i, j in combinations_with_replacement(range(10), 2):
        e = tuple(int(v) for v in _EXPONENTS[i] + _EXPONENTS[j])
        if e not in exps:
            exps.append(e)
            where.append((i, j, _COEFS[i] * _COEFS[j]))
    return exps, where


def raw_moments(S: np.ndarray) -> dict:
    """The 35 raw moments mean(x^a y^b z^c), a+b+c <= 4, read off the moment matrix."""
    exps, where = _moment_layout()
    return {e: S[i, j] / c for e, (i, j, c) in zip(exps, where)}


@lru_cache(maxsize=1)
def _als_tensor() -> np.ndarray:
    """T (3, 10, 10, 35) with psi_k = T[k] @ m: the Hermite substitution of eq. (21) as a linear map
    of the 35 raw moments (computed once)."""
    exps, _ = _moment_layout()
    index = {e: n for n, e in enumerate(exps)}
    T = np.zeros((3, 10, 10, len(exps)))
    for i in range(10):
        for j in range(i, 10):
            a, b, c = _EXPONENTS[i] + _EXPONENTS[j]
            coef = _COEFS[i] * _COEFS[j]
            for ka, ca in _HERMITE[a].items():
                for kb, cb in _HERMITE[b].items():
                    for kc, cc in _HERMITE[c].items():
                        power = ((a - ka) + (b - kb) + (c - kc)) // 2
                        T[power, i, j, index[(ka, kb, kc)]] += coef * ca * cb * cc
            T[:, j, i] = T[:, i, j]
    T.setflags(write=False)
    return T


def als_polynomial(S: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Psi0, Psi1, Psi2) with psi(s2) = Psi0 + s2 Psi1 + s2^2 Psi2 (Kukush et al., eq. 21)."""
    exps, where = _moment_layout()
    m = np.array([S[i, j] / c for i, j, c in where])
    psi = _als_tensor() @ m
    return psi[0], psi[1], psi[2]


def als_noise_variance(S: np.ndarray) -> tuple[float, np.ndarray]:
    """Estimate sigma^2 (normalised units) as the smallest root of lambda_min(psi(s2)) = 0.

    lambda_min decreases through zero at the root; it is found by Newton steps on lambda_min(s2)
    from s2 = 0, whose derivative is v^T (Psi1 + 2 s2 Psi2) v for the eigenvector v, kept inside a
    bisection bracket (a step that leaves the bracket is a bisection), to a bracket of 1e-15 or
    until lambda_min is zero to working precision (``|lambda_min| <= 1e-15 max|lambda|``, a few
    times the eigensolver's rounding: below that, bisecting on its sign only wanders about the
    root). Returns (sigma2, psi(sigma2)). If psi never turns singular below s2 = 0.25 (noise half
    the radius: nonsense for a sensor), returns (0, S).
    """
    p0, p1, p2 = als_polynomial(S)

    def lam(s2):
        w, V = np.linalg.eigh(p0 + s2 * p1 + s2 * s2 * p2)
        v = V[:, 0]
        return w[0], float(v @ (p1 + 2 * s2 * p2) @ v), max(abs(w[0]), abs(w[-1]))

    lo, hi = 0.0, 0.25
    if lam(hi)[0] > 0:
        return 0.0, S
    s2 = 0.0  # lambda_min(S) > 0 there, and Newton's first step lands next to the root (noise << radius)
    for _ in range(100):
        f, df, scale = lam(s2)
        if f > 0:
            lo = s2
        else:
            hi = s2
        if abs(f) <= 1e-15 * scale:
            lo = s2  # a root to working precision
            break
        if hi - lo <= 1e-15 * max(hi, 1e-300):
            break
        nxt = s2 - f / df if df < 0 else -1.0
        s2 = nxt if lo < nxt < hi else 0.5 * (lo + hi)
    return lo, p0 + lo * p1 + lo * lo * p2


def quadric_to_ellipsoid(v: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(centre, A) of the quadric v, with (x-c)^T A (x-c) = 1, or None if it is not an ellipsoid."""
    a, b, c, f, g, h, p, q, r, d = v
    Q = np.array([[a, h, g], [h, b, f], [g, f, c]])
    w = np.array([p, q, r])
    try:
        centre = -np.linalg.solve(Q, w)
    except np.linalg.LinAlgError:
        return None
    k = centre @ Q @ centre - d
    if not np.isfinite(k) or k == 0:
        return None
    A = Q / k
    A = 0.5 * (A + A.T)
    ev = np.linalg.eigvalsh(A)
    if not np.all(np.isfinite(ev)) or ev[0] <= 0:
        return None
    return centre, A


_C1 = np.zeros((6, 6))
_C1[:3, :3] = np.array([[-1.0, 1.0, 1.0], [1.0, -1.0, 1.0], [1.0, 1.0, -1.0]])
_C1[3:, 3:] = -4.0 * np.eye(3)
# its inverse, exact in binary: [[0, 1/2, 1/2], [1/2, 0, 1/2], [1/2, 1/2, 0]] and -I/4
_C1_INV = np.zeros((6, 6))
_C1_INV[:3, :3] = 0.5 * (np.ones((3, 3)) - np.eye(3))
_C1_INV[3:, 3:] = -0.25 * np.eye(3)


def li_griffiths(S: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Ellipsoid-specific fit (Li & Griffiths 2004) from a 10x10 moment matrix S."""
    S11, S12, S22 = S[:6, :6], S[:6, 6:], S[6:, 6:]
    try:
        T = np.linalg.solve(S22, S12.T)  # S22^-1 S21
    except np.linalg.LinAlgError:
        return None
    R = S11 - S12 @ T
    evals, evecs = np.linalg.eig(_C1_INV @ R)
    evecs = np.real(evecs)
    # minimise v^T R v subject to v^T C v = 1: among eigenvectors with v^T C v > 0 the one with the
    # smallest v^T R v / v^T C v (the single positive eigenvalue when R is definite; the null
    # vector when R is singular, as the noise-adjusted moments are by construction)
    best, best_val = None, np.inf
    for k in range(evecs.shape[1]):
        v1 = evecs[:, k]
        c = v1 @ _C1 @ v1
        if c <= 0:
            continue
        val = (v1 @ R @ v1) / c
        if val < best_val:
            best, best_val = v1, val
    if best is None:
        return None
    v = np.concatenate([best, -T @ best])
    return quadric_to_ellipsoid(v)


def als_li_griffiths(S: np.ndarray) -> tuple[tuple[np.ndarray, np.ndarray] | None, float]:
    """Li-Griffiths on the noise-adjusted moments psi(sigma^2); returns (ellipsoid, sigma^2)."""
    s2, psi = als_noise_variance(S)
    if s2 <= 0:
        return li_griffiths(S), 0.0
    return li_griffiths(psi), s2


def kasa(x: np.ndarray) -> tuple[np.ndarray, float] | None:
    """Algebraic sphere (3-D) or circle (2-D) fit: (centre, radius) or None."""
    n, d = x.shape
    A = np.column_stack([2 * x, np.ones(n)])
    rhs = np.einsum("ij,ij->i", x, x)
    sol, *_ = np.linalg.lstsq(A, rhs, rcond=None)
    centre, c = sol[:d], sol[d]
    r2 = c + centre @ centre
    if not np.isfinite(r2) or r2 <= 0:
        return None
    return centre, float(np.sqrt(r2))


@lru_cache(maxsize=1)
def _kasa_layout():
    """Where :func:`kasa_from_moments` reads its moments in S: for G (4 x 4, flat) and the right-hand
    side (4 x 3 terms), the (i, j) entries of S and their factors (the normal equations' 4 and 2 over
    the design matrix's coefficients: powers of two, so each product is exact)."""
    exps, where = _moment_layout()
    pos = {e: (i, j, c) for e, (i, j, c) in zip(exps, where)}
    e = np.eye(3, dtype=int)

    def at(powers, factor):
        i, j, c = pos[tuple(int(v) for v in powers)]
        return i, j, factor / c

    g = [at(e[i] + e[j], 4.0) for i in range(3) for j in range(3)]
    gi = []
    for i in range(4):
        for j in range(4):
            if i < 3 and j < 3:
                gi.append(g[3 * i + j])
            elif i == 3 and j == 3:
                gi.append((9, 9, 0.0))  # S[9, 9] = 1 times 0; G[3, 3] = 1 is set afterwards
            else:
                gi.append(at(e[min(i, j)], 2.0))
    ri = [[at(e[i] + 2 * e[k], 2.0) for k in range(3)] for i in range(3)] + [[at(2 * e[k], 1.0) for k in range(3)]]
    flat = np.array(gi)
    rflat = np.array(ri).reshape(12, 3)
    return (flat[:, 0].astype(int), flat[:, 1].astype(int), flat[:, 2],
            rflat[:, 0].astype(int), rflat[:, 1].astype(int), rflat[:, 2])


def kasa_from_moments(S: np.ndarray) -> tuple[np.ndarray, float] | None:
    """The Kasa sphere fit from the moment matrix alone (no pass over the readings).

    Normal equations of |x|^2 = 2 x0.x + c with regressors (2x, 2y, 2z, 1): their entries are
    moments of degree <= 2 (left) and <= 3 (right), all held by S.
    """
    gi, gj, gf, ri, rj, rf = _kasa_layout()
    G = (S[gi, gj] * gf).reshape(4, 4)
    G[3, 3] = 1.0
    rhs = (S[ri, rj] * rf).reshape(4, 3).sum(axis=1)
    try:
        sol = np.linalg.solve(G, rhs)
    except np.linalg.LinAlgError:
        return None
    centre, c = sol[:3], sol[3]
    r2 = c + centre @ centre
    if not np.isfinite(r2) or r2 <= 0:
        return None
    return centre, float(np.sqrt(r2))
