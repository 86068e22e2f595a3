r"""High-breakdown screening: gross outliers are set aside before anything is averaged.

Why
    The normalisation (mean, RMS radius), the moment matrix behind the algebraic starts and the
    planarity test all average over every reading, so a single reading far from the cloud (the
    HMC5883L's overflow value -4096, a torn serial line, a glitch) moves them without bound: their
    breakdown point is 0. The M-estimation of :mod:`spherecal.fit.geometric` (Huber, then Tukey's
    biweight) rejects outliers only once it starts in the right basin. This stage gives it that
    start, with a breakdown point of 50 %, and sets aside the readings that are far from every
    ellipsoid the rest supports.

Method (least median of squares, Rousseeuw 1984; concentration steps of FAST-LTS, Rousseeuw &
Van Driessen 2006)
    0. *Nothing to screen*: when the Li-Griffiths ellipsoid of all the readings fits them to within
       5 % of the cloud's size (robust scale, in the units of z), has a radius within a factor 2 of
       the median distance, and leaves none of them beyond the rejection limit of step 6, the cloud has
       no far outliers and the steps below are skipped (a clean cloud pays one algebraic fit; far
       outliers drag that ellipsoid, so its scale, or the outliers' own residuals, betray them).
    1. *Robust normalisation*: :math:`c` the coordinate-wise median, :math:`s` the median of
       :math:`\lVert x_i - c\rVert` (the data are first divided by a power of two so that no square
       overflows); :math:`z_i = (x_i - c)/s`.
    2. *Candidates* :math:`(b_k, M_k)` in those coordinates: the median sphere (:math:`b = 0, M = I`),
       the Kasa sphere and the Li-Griffiths ellipsoid of all readings (right when there are no
       outliers), and Kasa spheres through ``n_subsets`` random subsets of five readings (with 40 %
       contamination a subset is clean with probability :math:`0.6^5 = 0.078`; 120 subsets miss every
       clean one with probability :math:`6\cdot10^{-5}`).
    3. *Score*: the norm residual in the units of :math:`z`,
       :math:`r_i = (\lVert M(z_i - b)\rVert - 1)/\det(M)^{1/3}` (a distance, exact for a sphere: the
       residual relative to the candidate's own radius would favour huge spheres through the cloud)
       and the criterion :math:`Q_k = \operatorname{med}_i |r_i|` (LMedS).
    4. *Concentration*: from the best candidates, repeatedly take the :math:`h = \lceil n/2\rceil`
       readings with the smallest :math:`|r_i|` and refit them (Li-Griffiths ellipsoid; Kasa sphere
       when that fails), until the set stops changing; each step cannot increase the trimmed sum
       :math:`\sum_{i \in H} r_i^2` of the algebraic objective it approximates. The winner has the
       smallest :math:`Q`.
    5. *Reweighting*: the readings within :math:`2.5\sigma_0` of the winner,
       :math:`\sigma_0 = 1.4826\,\operatorname{med}|r_i|`, are refitted (up to three times, while the
       median residual falls), which turns the half-sample fit into a fit of the whole cloud.
    6. *Scale and rejection*: :math:`\sigma_0` again, then
       :math:`\sigma` the RMS of the residuals within :math:`2.5\sigma_0` (divided by 0.9, its
       efficiency at the normal), both relative to the radius of the winner. A reading is set aside
       when its relative residual exceeds :math:`\max(k\sigma, f)` with
       :math:`k = 3 \times 4.685` (three times the biweight's rejection point, so the screen never
       removes a reading the final fit would keep) and :math:`f = 2\,\%` of the radius.

    7. *Confirmation* (only when step 6 sets readings aside): the least-median ellipsoid fits the
       majority, and when the readings crowd into a few places (static poses) the majority can be
       fitted by an ellipsoid that misses the rest, which are not outliers. So the winner and the
       Li-Griffiths ellipsoid of all readings are refined by the robust M-estimator of
       :mod:`spherecal.fit.geometric`, the winner on the readings of the sample it keeps, the other
       on the whole sample; the all-readings fit replaces the winner when
       it keeps 2 % more readings within :math:`4.685\sigma` of itself with a scale :math:`\sigma` at
       most twice the winner's or 2 % of its radius (a winner fitted to a few crowded places can have
       a scale far below the sensor's noise), and step 6 is repeated with the ellipsoid kept. Far outliers stay out
       (a fit dragged by them has a far larger scale, or keeps fewer readings); structure that one
       ellipsoid explains comes back.

    If fewer than half of the readings survive, the recording holds two clouds or mostly garbage,
    and no estimator can tell which part is the sensor: :class:`InsufficientDataError` says so.

The screened readings are counted as outliers in the quality figures, with their row numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InsufficientDataError
from ..geometry import colnorm, rownorm
from . import algebraic
from .geometric import median

MIN_READINGS = 30  # below this a robust scale is meaningless (the robust fit is off as well)
N_SUBSETS = 120
SUBSET_SIZE = 5
MAX_POINTS = 2000  # candidates are scored on at most this many readings
STAT_POINTS = 20000  # the median centre, scale and first fit of a larger cloud use a thinned copy
REJECT_SIGMAS = 3 * 4.685
REJECT_FLOOR = 0.02
MIN_KEPT = 0.5
CONFIRM_MORE, CONFIRM_SCALE = 1.02, 2.0
QUICK_SIGMA = 0.05


@dataclass(frozen=True)
class Screen:
    r"""Outcome of the screen: the robust ellipsoid and the rejection limit.

    The robust ellipsoid is :math:`\lVert W (x - c)\rVert = 1` with ``centre`` :math:`c` and the
    symmetric ``matrix`` :math:`W` in the raw unit (both None when more than half of the readings
    are one value); a reading is kept when :math:`|\lVert W(x - c)\rVert - 1| \le` ``limit``;
    ``sigma`` is the noise level of the start relative to its radius; ``keep`` the mask over the
    readings screened.
    """

    keep: np.ndarray
    centre: np.ndarray | None
    matrix: np.ndarray | None
    sigma: float
    limit: float = np.inf

    @property
    def n_rejected(self) -> int:
        return int(np.count_nonzero(~self.keep))

    def keeps(self, x: np.ndarray) -> np.ndarray:
        """Mask of the readings of ``x`` (any readings, e.g. a block of a streamed file) that pass."""
        return self.keeps_columns(np.ascontiguousarray(np.asarray(x, dtype=float).T))

    def keeps_columns(self, X: np.ndarray, out: dict | None = None) -> np.ndarray:
        """:meth:`keeps` of readings given as columns X (3, n); ``out`` (a dict) receives the
        screened directions ``e`` (3, n) and their lengths ``norm`` (a streamed pass reuses them)."""
        if self.centre is None:
            return np.ones(X.shape[1], dtype=bool)
        e = self.matrix.T @ (X - self.centre[:, None])
        norm = colnorm(e)
        if out is not None:
            out["e"], out["norm"] = e, norm.copy()
        norm -= 1.0
        return np.abs(norm, out=norm) <= self.limit


def _pow2_scale(x: np.ndarray) -> float:
    m = float(np.max(np.abs(x)))
    if not np.isfinite(m) or m == 0.0:
        return 1.0
    return float(2.0 ** np.round(np.log2(m)))


def _residuals(z: np.ndarray, b: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Norm residual of the candidate in the units of z: (|M(z - b)| - 1) / det(M)^(1/3)."""
    g = abs(float(np.linalg.det(M))) ** (1.0 / 3.0)
    return (rownorm((z - b) @ M) - 1.0) / max(g, 1e-300)


def _from_ellipsoid(ell):
    centre, A = ell
    w, V = np.linalg.eigh(0.5 * (A + A.T))
    if not np.all(np.isfinite(w)) or w[0] <= 0:
        return None
    return centre, (V * np.sqrt(w)) @ V.T


def _from_sphere(sph):
    if sph is None:
        return None
    centre, radius = sph
    if not (np.isfinite(radius) and radius > 0 and np.all(np.isfinite(centre))):
        return None
    return np.asarray(centre, float), np.eye(3) / radius


def _fit_subset(z: np.ndarray):
    """Li-Griffiths ellipsoid of the readings, or their Kasa sphere when it fails."""
    if len(z) >= 12:
        ell = algebraic.li_griffiths(algebraic.moment_matrix(z))
        if ell is not None:
            cand = _from_ellipsoid(ell)
            if cand is not None and np.linalg.cond(cand[1]) < 100:
                return cand
    return _from_sphere(algebraic.kasa(z))


def _median_abs(r: np.ndarray) -> float:
    return median(np.abs(r))


def _concentrate(z, cand, h, max_steps=20):
    b, M = cand
    prev = None
    for _ in range(max_steps):
        r = np.abs(_residuals(z, b, M))
        H = np.argpartition(r, h - 1)[:h]
        H.sort()
        if prev is not None and np.array_equal(H, prev):
            break
        prev = H
        nxt = _fit_subset(z[H])
        if nxt is None:
            break
        b, M = nxt
    return b, M


def _rejection(z, b, M, step: int = 1):
    """(keep mask, relative sigma, limit) of step 6 for the ellipsoid (b, M) in the units of z; the
    scale from every ``step``-th reading, the mask over all."""
    g = abs(float(np.linalg.det(M))) ** (1.0 / 3.0)
    r = _residuals(z, b, M) * g  # relative to the radius
    a = np.abs(r)
    rs, as_ = r[::step], a[::step]
    sigma0 = 1.4826 * median(as_)
    core = as_ <= 2.5 * sigma0
    sigma = float(np.sqrt(np.mean(rs[core] ** 2)) / 0.9) if np.any(core) else sigma0
    limit = max(REJECT_SIGMAS * sigma, REJECT_FLOOR)
    return a <= limit, sigma, limit


def _confirm(pts, cand, keep):
    """Step 7: the LMedS winner against the Li-Griffiths fit of all readings, both refined by the
    robust M-estimator (see the module docstring for the rule)."""
    from .geometric import TUKEY_C, distances, matrix_of, params_of, refine  # noqa: PLC0415 (a cycle otherwise)

    starts = [np.concatenate([cand[0], params_of("full", 3, cand[1])])]
    ell = algebraic.li_griffiths(algebraic.moment_matrix(pts))
    other = _from_ellipsoid(ell) if ell is not None else None
    if other is not None:
        starts.append(np.concatenate([other[0], params_of("full", 3, other[1])]))
    refined = []
    for th, on in zip(starts, (pts[keep], pts)):  # the winner on the readings it keeps, the other on all
        try:
            refined.append(refine(on, "full", th, robust=True, prior=0.1))
        except np.linalg.LinAlgError:
            refined.append(None)
    ok = [r is not None and np.all(np.isfinite(r.theta))
          and np.all(np.linalg.eigvalsh(matrix_of("full", 3, r.theta[3:])) > 0) for r in refined]
    if not ok or not ok[0]:
        return cand
    a = refined[0]
    if len(refined) > 1 and ok[1]:
        b = refined[1]
        n_a = np.count_nonzero(np.abs(distances(a.theta, pts, "full")) <= TUKEY_C * a.sigma)
        n_b = np.count_nonzero(np.abs(distances(b.theta, pts, "full")) <= TUKEY_C * b.sigma)
        radius_b = abs(float(np.linalg.det(matrix_of("full", 3, b.theta[3:])))) ** (-1.0 / 3.0)
        if n_b > CONFIRM_MORE * n_a and b.sigma <= max(CONFIRM_SCALE * a.sigma, REJECT_FLOOR * radius_b):
            a = b
    return a.theta[:3], matrix_of("full", 3, a.theta[3:])


def screen(x: np.ndarray, *, seed: int = 0, quick: bool = True) -> Screen:
    """Screen an (n, 3) array of finite readings (see the module docstring); ``quick`` allows step 0
    (the streaming fit turns it off: it uses the robust ellipsoid to spread its subsample)."""
    n = len(x)
    step = max(1, n // STAT_POINTS)  # the statistics of a large cloud from every step-th reading
    k = _pow2_scale(x[::step])
    xq = x[::step] / k
    cols = np.ascontiguousarray(xq.T)
    c = np.array([median(v) for v in cols])  # numpy.median(xq, axis=0)
    s = median(colnorm(cols - c[:, None]))
    if not s > 0:  # more than half of the readings are one value: leave it to the spread checks
        return Screen(np.ones(n, dtype=bool), None, None, 0.0)
    zq = (xq - c) / s
    ell = algebraic.li_griffiths(algebraic.moment_matrix(zq))
    first = _from_ellipsoid(ell) if ell is not None else None
    if quick and first is not None:  # step 0: a cloud the plain algebraic fit explains has nothing to screen
        _, sigma, limit = _rejection(zq, *first)
        radius = abs(float(np.linalg.det(first[1]))) ** (-1.0 / 3.0)  # in the units of z (about 1)
        if sigma * radius <= QUICK_SIGMA and abs(np.log(radius)) < np.log(2.0):
            test = Screen(np.ones(0, dtype=bool), (c + s * first[0]) * k, (first[1] / s) / k, sigma, limit)
            keep = np.concatenate([test.keeps_columns(np.ascontiguousarray(x[i:i + 65536].T))  # every reading, in
                                   for i in range(0, n, 65536)])  # the raw unit: one affine map and a norm
            if np.all(keep):
                return Screen(keep, None, None, sigma, limit)
    z = (x / k - c) / s
    rng = np.random.default_rng(seed)
    pts = z if n <= MAX_POINTS else z[np.sort(rng.choice(n, MAX_POINTS, replace=False))]
    m = len(pts)
    cands = [(np.zeros(3), np.eye(3)), _from_sphere(algebraic.kasa(pts)), first]
    for _ in range(N_SUBSETS):
        idx = rng.choice(m, SUBSET_SIZE, replace=False)
        cands.append(_from_sphere(algebraic.kasa(pts[idx])))
    scored = []
    for cand in cands:
        if cand is None:
            continue
        q = _median_abs(_residuals(pts, *cand))
        if np.isfinite(q):
            scored.append((q, cand))
    scored.sort(key=lambda t: t[0])
    h = (m + 1) // 2 + 2
    best_q, best = np.inf, None
    for _, cand in scored[:6]:
        b, M = _concentrate(pts, cand, min(h, m))
        q = _median_abs(_residuals(pts, b, M))
        if q < best_q:
            best_q, best = q, (b, M)
    b, M = best
    for _ in range(3):  # reweighting: refit the readings within 2.5 robust sigmas (all of them, not a sample)
        r = _residuals(z, b, M)
        a = np.abs(r)
        sigma0 = 1.4826 * median(a)
        core = a <= 2.5 * sigma0
        nxt = _fit_subset(z[core]) if np.count_nonzero(core) >= 12 else None
        if nxt is None or not _median_abs(_residuals(z, *nxt)) <= _median_abs(r):
            break
        b, M = nxt
    keep, sigma, limit = _rejection(z, b, M)
    if not np.all(keep):
        keep_pts = _rejection(pts, b, M)[0]
        if np.count_nonzero(keep_pts) > 12:
            b, M = _confirm(pts, (b, M), keep_pts)
            keep, sigma, limit = _rejection(z, b, M)
    if np.count_nonzero(keep) < MIN_KEPT * n:
        raise InsufficientDataError(
            f"samples: only {np.count_nonzero(keep)} of {n} readings ({100 * np.count_nonzero(keep) / n:.0f} %) lie "
            "near one ellipsoid; the others are far from it. A recording must be mostly one sensor's readings: "
            "check the columns (two sensors mixed?), the units and the serial line (torn or garbled lines), and "
            "record again if the sensor was glitching"
        )
    return Screen(keep, (c + s * b) * k, (M / s) / k, sigma, limit)
