r"""Did the sensor change while it was recorded? Change points, drift, switching states, stretches
on another ellipsoid, and the short-term noise that tells misfit from noise.

Every fit assumes one ellipsoid for the whole recording. This module examines a fitted calibration
against the readings *in the order they were recorded* and finds where that assumption fails: two
sessions appended into one file, a remount, a motor that switches the hard iron on and off, an
offset that drifts as the board warms, a range change. It is a pure function of arrays
(:func:`examine`); the estimator (:mod:`spherecal.fit.core`, step 9) turns its findings into the
refusal reason ``changed``, the ``quality.changes`` list and the model error of the predicted figures.

Residual and local model
    With the calibration :math:`(b, M, F)`, :math:`y_i = M(x_i - b)/F`, :math:`u_i = y_i/\lVert y_i\rVert`
    and the norm residual :math:`e_i = \lVert y_i\rVert - 1`. A change of the offset by
    :math:`\delta` and of the gain by :math:`\gamma` moves the residual, to first order, by

    .. math:: e_i \approx z_i^\top\theta, \qquad z_i = (-u_i, 1), \qquad
              \theta = (M\delta/F,\ \gamma), \qquad (1)

    so the parameters of a stretch of readings :math:`[a, t)` are the weighted least-squares
    solution :math:`\hat\theta = A^{-1}g`, :math:`A = \sum w_i z_iz_i^\top`, :math:`g = \sum w_i z_ie_i`,
    and fitting it reduces the residual sum of squares by :math:`R(a, t) = g^\top A^{-1} g`. Both
    come from cumulative sums in O(1) per stretch (a tiny ridge, :math:`10^{-9}\operatorname{tr}A`,
    keeps stretches that cover one direction solvable: they determine only what they see). What a
    quadratic function of the direction explains (a model held below the full ellipsoid) is taken
    out of :math:`e` first: it is no change in time.

Order and short-term noise
    Consecutive identical readings count once. The readings form a trajectory when the median
    step between consecutive readings is below 0.25 of the radius (a device turned by hand at 50 Hz
    moves 1-5 degrees per reading; the same readings in random order, 80 degrees). Along a smooth
    trajectory the misfit of a wrong model varies smoothly and the sensor's noise does not, so the
    third difference of the residual series is noise alone (Rice 1984; von Neumann 1941 for the
    first difference): for white noise of standard deviation :math:`\sigma`,
    :math:`\operatorname{var}\Delta^3e = 20\sigma^2`, and

    .. math:: \sigma_s = \max(1.4826\,\operatorname{med}\lvert\Delta^3 e_i\rvert/\sqrt{20},\ 0.1\,\%). \qquad (2)

    (the floor: quantised readings of a still device can have no third difference at all).

    The residual's RMS :math:`\sigma_r` over the fitted readings includes what the model does not
    explain; the **model error** is :math:`m = \sqrt{\max(\sigma_r^2 - (\kappa\sigma_s)^2, 0)}` with
    :math:`\kappa = 1 + 3 \times 1.4/\sqrt n`: on clean recordings (hand trajectories at 10-100 Hz,
    0.2-4 % noise, 150-10 000 readings) :math:`\sigma_r/\sigma_s` scatters about 1 by
    :math:`1.2\text{-}2.1/\sqrt n`, so a residual within 3 of those scatters of the short-term noise is
    noise. The estimator adds :math:`m` to the predicted errors. When the readings are no trajectory
    (in random order, a logger at a few Hz, or a sparse sample of a streamed file) the residual stands
    in for :math:`\sigma_s` and there is no model error; the tests of time below still run when the
    residuals' lag-1 autocorrelation exceeds :math:`4/\sqrt n` (in random order it is 0 within
    :math:`1/\sqrt n`): their order is time.

Stretches the fit set aside
    A part of the recording far enough from the rest (sessions far apart, a remount) is set aside
    by the robust fit as outliers, and the calibration is that of the other part. The share of
    readings set aside is segmented in time (binary segmentation of a Bernoulli rate; a split holds
    when its likelihood ratio exceeds 50 and the shares either side differ by one half): a stretch
    of 5 % of the readings or more, mostly set aside, is a change of kind ``ellipsoid``.

Change points (persistent changes)
    The moving-sum statistic of scale :math:`h` (MOSUM; Eichinger & Kirch 2018) at :math:`t`,
    :math:`T_h(t) = R(t-h, t) + R(t, t+h) - R(t-h, t+h)`, the Chow (1960) statistic of one split,
    is scanned at :math:`h` = 5 %, 12.5 % and 33 % of the readings, small scales first; its local
    maxima above :math:`30\sigma_s^2` are candidates (a candidate of a larger scale within
    :math:`h/2` of an accepted one is the same change). Each candidate is then placed where it
    best splits the stretch between its neighbours (least squares, Bai & Perron 1998), and the
    candidates are pruned backwards: the weakest goes until every change point :math:`t` between
    neighbours :math:`a, b` passes both

    .. math:: W = \frac{R(a,t) + R(t,b) - R(a,b)}{\hat\Omega} \ge 400, \qquad
              v = \sqrt{\frac{\max(W - 4, 0)\,\hat\Omega\,(n_L + n_R)}{n_L\,n_R}}
              \ge \max(1.5\,\%, \sigma_s), \qquad (3)

    with :math:`\hat\Omega` the long-run variance of the residuals left by the piecewise model
    (variance times the integrated autocorrelation time, eq. (6) of :mod:`spherecal.fit.geometric`;
    estimated under the alternative, Vogelsang 1999, so that the change itself does not hide it)
    and :math:`v` the change of :math:`\lVert y\rVert` it causes, RMS over the readings either side
    (the first-order bias removed). The first test is significance against everything the residuals
    hold, correlated misfit included; the second, that the change matters: a change of the residual
    below 1.5 % of the field, or below the noise of one reading, shifts the calibration by less than
    the model error already reports. Two change points around a stretch shorter than 3 minimum
    lengths that one change point explains as well (the second adds less than 400 long-run
    variances) are that one. Where a change happened is uncertain where the device pointed across
    the move: the splits whose statistic is within 10 long-run variances of the best (Bai 1997) belong
    to no stationary stretch. Stretches are at least 5 % of the readings long (and 40 readings), so
    a burst of motion is not a change; a reading's weight is 1, less in a direction cell (400
    equal-area cells) visited more than three times as often as the median cell, so that a still
    period counts as much as one well-visited direction, as in the fit's spread subsample.

Drift
    The same model with :math:`\theta` linear in time, :math:`e_i \approx z_i^\top(\theta_0 + s_i\theta_1)`,
    :math:`s_i \in [-\frac12, \frac12]`; :math:`\theta_1` passes (3) with its end-to-end change
    :math:`v = \lVert z^\top\theta_1\rVert_\mathrm{RMS}`. When both the change points and the drift pass,
    the one with the smaller residual sum of squares plus :math:`\hat\Omega\log n` per parameter wins.

Switching states
    A device whose offset switches between two values (a motor, a heater, a relay) at any rate, or
    readings of two sessions in random order, give residuals drawn from two states,
    :math:`e_i \sim \pi N(q_i^\top\beta_1, \sigma^2) + (1-\pi)N(q_i^\top\beta_2, \sigma^2)`, with
    :math:`q_i` every quadratic function of :math:`u_i` (the fit of both states at once bends the
    shared ellipsoid, and each state sees that bend differently): a mixture of regressions, fitted by
    EM (Dempster, Laird & Rubin 1977; De Veaux 1989) from the direction of the largest excess
    variance of :math:`e^2` over :math:`u_iu_i^\top`, from each sensor axis and from two random
    directions (the start that ends with the highest likelihood wins). It is tried when nothing
    above explains a model error of at least half the short-term noise, or, for readings in no time
    order, when the residuals' skewness or kurtosis is 4 standard errors from a normal
    distribution's; the states are two when the likelihood ratio exceeds 60, the states' separation
    :math:`\lVert q^\top(\beta_1 - \beta_2)\rVert_\mathrm{RMS}` exceeds both 4 within-state noise levels
    (a continuous wander of the gain splits into two overlapping states, 3 levels apart) and
    :math:`\max(1.5\,\%, \sigma_s)`, and the smaller state holds 5 % of the readings. In a trajectory
    the states' sequence gives the switches (counted on the readings the states tell apart) and the
    stretches of each state.

References: G. C. Chow, Econometrica 28 (1960) 591; J. Bai & P. Perron, Econometrica 66 (1998) 47;
T. J. Vogelsang, J. Econometrics 88 (1999) 283; B. Eichinger & C. Kirch, Bernoulli 24 (2018) 526;
J. Bai, Rev. Econ. Stat. 79 (1997) 551; J. Rice, Ann. Statist. 12 (1984) 1215;
R. D. De Veaux, Comput. Stat. Data Anal. 8 (1989) 227;
A. P. Dempster, N. M. Laird & D. B. Rubin, J. R. Stat. Soc. B 39 (1977) 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..quality import Change
from .coverage import axis_name
from .geometric import correlation_time, median

ORDERED_STEP = 0.25  # median step between consecutive readings, in radii, below which they are a trajectory
NOISE_FLOOR = 0.001  # relative: quantised readings of a still device can have no third difference at all
NOISE_SCATTER = 1.4  # the ratio residual / short-term noise of a clean recording scatters by this / sqrt(n)
MIN_SEGMENT = 40  # readings on each side of a change point, at least
SEGMENT_SHARE = 0.05  # ... and this share of the readings
SCAN_FACTOR = 30.0  # candidates: the window statistic above this many short-term variances
SIGNIFICANCE = 400.0  # eq. (3): a change's statistic in long-run variances
MIN_SIZE = 0.015  # eq. (3): the smallest change of |y| that is reported (RMS over the readings it affects)
MAX_BLOCKS = 4096  # the scan works on at most this many blocks of consecutive readings
DWELL = 3.0  # a direction cell visited more than this many times as often as the median cell is a dwell
MIX_LR, MIX_SEPARATION, MIX_SHARE, MIX_MOMENTS = 60.0, 4.0, 0.05, 4.0
MIN_MIXTURE = 100  # readings, below which no mixture is fitted
ASIDE_SHARE = 0.01  # readings set aside by the fit, above which a stationary-looking residual is examined
RUN_MIN = 10  # readings set aside in a row that make a run (a random outlier share p gives runs of 1 / (1 - p))


@dataclass(frozen=True)
class TimeCheck:
    """What :func:`examine` found.

    ``ordered``: the readings form a trajectory (their order is time); ``noise`` the short-term noise
    (2) and ``residual`` the residual RMS, relative to the field (``noise`` NaN when not ordered);
    ``model_error`` the part of the residual the noise does not explain; ``changes`` the changes
    found (a tuple of :class:`Change`); ``segments`` the stationary stretches as (first row, last row + 1,
    part) of the input, ``part`` numbering the calibrations (a step change starts a new part, and the
    readings where it could have happened belong to neither; two switching states alternate between
    parts 0 and 1); ``checked`` False when the order of the readings allowed no test of time.
    """

    ordered: bool
    noise: float
    residual: float
    model_error: float
    changes: tuple = ()
    segments: tuple = ()
    checked: bool = True


def design(u: np.ndarray) -> np.ndarray:
    """Rows :math:`z_i = (-u_i, 1)` of eq. (1)."""
    return np.column_stack([-u, np.ones(len(u))])


def short_term_noise(e: np.ndarray) -> float:
    """Eq. (2): the white-noise level of a time-ordered residual series (NaN below 8 readings)."""
    if len(e) < 8:
        return float("nan")
    return float(1.4826 * median(np.abs(np.diff(e, 3))) / np.sqrt(20.0))


def long_run_variance(r: np.ndarray) -> float:
    """Variance times the integrated autocorrelation time of a residual series."""
    r = r - r.mean()
    return max(float(np.mean(r * r)) * correlation_time(r), 1e-30)


def _solve(A, g):
    """(g^T A^-1 g, A^-1 g), batched over leading axes, with a ridge of 1e-9 tr A."""
    p = A.shape[-1]
    ridge = (1e-9 * np.trace(A, axis1=-2, axis2=-1) + 1e-300)[..., None, None] * np.eye(p)
    th = np.linalg.solve(A + ridge, g[..., None])[..., 0]
    return np.einsum("...i,...i->...", g, th), th


def _wls(Z, e, w):
    Zw = Z * w[:, None]
    return _solve(Zw.T @ Z, Zw.T @ e)


class _Sums:
    """Cumulative sums of w z z^T, w z e and w over blocks of consecutive readings (eq. 1)."""

    def __init__(self, Z, e, w, block: int = 1):
        n, p = Z.shape
        nb = -(-n // block)
        pad = nb * block - n
        Zw = Z * w[:, None]
        if block > 1:
            Zp = np.concatenate([Z, np.zeros((pad, p))]).reshape(nb, block, p)
            Zwp = np.concatenate([Zw, np.zeros((pad, p))]).reshape(nb, block, p)
            ep = np.concatenate([e, np.zeros(pad)]).reshape(nb, block)
            A = np.einsum("bki,bkj->bij", Zwp, Zp)
            g = np.einsum("bki,bk->bi", Zwp, ep)
            W = np.concatenate([w, np.zeros(pad)]).reshape(nb, block).sum(axis=1)
        else:
            A = Zw[:, :, None] * Z[:, None, :]
            g = Zw * e[:, None]
            W = w
        self.A = np.concatenate([np.zeros((1, p, p)), np.cumsum(A, axis=0)])
        self.g = np.concatenate([np.zeros((1, p)), np.cumsum(g, axis=0)])
        self.N = np.concatenate([[0.0], np.cumsum(W)])
        self.n = nb
        self.block = block

    def window(self, a, b):
        return self.A[b] - self.A[a], self.g[b] - self.g[a]

    def split(self, a, t, b):
        """Chow statistic R(a,t) + R(t,b) - R(a,b) (eq. 3's numerator), batched."""
        iL, _ = _solve(*self.window(a, t))
        iR, _ = _solve(*self.window(t, b))
        iS, _ = _solve(*self.window(a, b))
        return iL + iR - iS

    def params(self, a, b):
        """theta of the stretch [a, b) and its inverse normal matrix."""
        A, g = self.window(a, b)
        _, th = _solve(A, g)
        ridge = (1e-9 * np.trace(A) + 1e-300) * np.eye(len(g))
        return th, np.linalg.inv(A + ridge)


def _scan(sums: _Sums, h: int, threshold: float) -> list:
    """Local maxima of the MOSUM statistic of scale ``h`` above ``threshold`` (block positions)."""
    n = sums.n
    step = max(1, h // 8)
    tau = np.arange(h, n - h + 1, step)
    if not len(tau):
        return []
    T = sums.split(tau - h, tau, tau + h)
    out, taken = [], np.zeros(len(T), dtype=bool)
    for k in np.argsort(T)[::-1]:
        if T[k] < threshold:
            break
        if taken[k]:
            continue
        taken[max(0, k - 8):k + 9] = True
        fine = np.arange(max(h, int(tau[k]) - step), min(n - h, int(tau[k]) + step) + 1)
        out.append(int(fine[np.argmax(sums.split(fine - h, fine, fine + h))]))
    return out


def _place(sums: _Sums, cps: list, m: int) -> list:
    """Each change point where it best splits the stretch between its neighbours (least squares)."""
    cps = list(cps)
    for j in range(len(cps)):
        a = cps[j - 1] if j else 0
        b = cps[j + 1] if j + 1 < len(cps) else sums.n
        t = np.arange(a + m, b - m + 1)
        if len(t):
            cps[j] = int(t[np.argmax(sums.split(np.full(len(t), a), t, np.full(len(t), b)))])
    return sorted(set(cps))


def _edges(cps, n):
    return [0, *cps, n]


def _piecewise_residuals(sums: _Sums, Z, e, cps):
    r = e.copy()
    k = sums.block
    edges = _edges(cps, sums.n)
    for a, b in zip(edges[:-1], edges[1:]):
        th, _ = sums.params(a, b)
        r[a * k:b * k] -= Z[a * k:b * k] @ th
    return r


def _piecewise_gain(sums: _Sums, cps: list) -> float:
    """RSS reduction of the piecewise model over one stretch: sum of R(segment) - R(all)."""
    edges = _edges(cps, sums.n)
    total = sum(float(_solve(*sums.window(a, b))[0]) for a, b in zip(edges[:-1], edges[1:]))
    return total - float(_solve(*sums.window(0, sums.n))[0])


def _tests(sums: _Sums, cps: list, lrv: float) -> list:
    """(W, v) of eq. (3) for each change point between its neighbours."""
    edges = _edges(cps, sums.n)
    out = []
    for j in range(1, len(edges) - 1):
        a, t, b = edges[j - 1], edges[j], edges[j + 1]
        W = float(sums.split(a, t, b)) / lrv
        nl, nr = sums.N[t] - sums.N[a], sums.N[b] - sums.N[t]
        v2 = max(W - 4.0, 0.0) * lrv * (nl + nr) / max(nl * nr, 1e-300)
        out.append((W, float(np.sqrt(v2))))
    return out


def change_points(Z, e, w, s2: float, m: int, gate: float, block: int = 1, extra=()):
    """Persistent change points of a residual series (positions in readings), with (W, v) of each,
    the long-run variance of the residuals they leave and the sums (see the module docstring);
    ``extra``: more candidates (positions in readings)."""
    sums = _Sums(Z, e, w, block)
    n, mb = sums.n, max(1, -(-m // block))
    cps: list = sorted({int(p) // block for p in extra if mb <= int(p) // block <= n - mb})
    for h in sorted({mb, max(mb, n // 8), max(mb, n // 3)}):  # small scales first
        if 2 * h > n:
            continue
        for pos in _scan(sums, h, SCAN_FACTOR * s2):
            if all(abs(pos - q) >= h // 2 for q in cps):
                cps.append(pos)
    cps = _place(sums, sorted(cps), mb)
    lrv = long_run_variance(_piecewise_residuals(sums, Z, e, cps))
    for _ in range(3):  # drop the weakest until every one holds, place them again, once more
        cps = _eliminate(sums, cps, lrv, gate)
        moved = _place(sums, cps, mb)
        lrv = long_run_variance(_piecewise_residuals(sums, Z, e, moved))
        if moved == cps:
            break
        cps = moved
    cps = _merge_pairs(sums, _eliminate(sums, cps, lrv, gate), lrv, mb)
    cps = _eliminate(sums, cps, lrv, gate)
    return cps, _tests(sums, cps, lrv), lrv, sums


def uncertain(sums: _Sums, cps: list, lrv: float, m: int) -> list:
    """For each change point, the positions (first, last + 1) where it could be as well: the splits
    of the stretch between its neighbours whose statistic is within 10 long-run variances of the best
    (the likelihood-ratio interval of a break date, Bai 1997): where the device pointed across the
    move the readings cannot say when it happened."""
    mb = max(1, -(-m // sums.block))
    edges = _edges(cps, sums.n)
    out = []
    for j in range(1, len(edges) - 1):
        a, b = edges[j - 1], edges[j + 1]
        t = np.arange(a + mb, b - mb + 1)
        T = sums.split(np.full(len(t), a), t, np.full(len(t), b))
        near = t[T >= T.max() - 10 * lrv]
        out.append((int(near.min()) * sums.block, int(near.max() + 1) * sums.block))
    return out


def _merge_pairs(sums: _Sums, cps: list, lrv: float, m: int) -> list:
    """Two change points around a short stretch (under 3 minimum lengths) that one change explains as
    well (the second adds less than eq. (3)'s significance) are that one change: a change where the
    device pointed across the move is seen on both sides of it."""
    cps = list(cps)
    merged = True
    while merged and len(cps) >= 2:
        merged = False
        edges = _edges(cps, sums.n)
        for j in range(1, len(edges) - 2):
            a, c1, c2, b = edges[j - 1], edges[j], edges[j + 1], edges[j + 2]
            if c2 - c1 >= 3 * m:
                continue
            two = sum(float(_solve(*sums.window(lo, hi))[0]) for lo, hi in ((a, c1), (c1, c2), (c2, b)))
            t = np.arange(a + m, b - m + 1)
            if not len(t):
                continue
            T = sums.split(np.full(len(t), a), t, np.full(len(t), b))
            k = int(np.argmax(T))
            one = float(T[k]) + float(_solve(*sums.window(a, b))[0])
            if (two - one) / lrv < SIGNIFICANCE:
                cps = sorted(set(cps[:j - 1] + [int(t[k])] + cps[j + 1:]))
                merged = True
                break
    return cps


def _eliminate(sums: _Sums, cps: list, lrv: float, gate: float) -> list:
    """Backward elimination: the weakest change point goes until every one passes eq. (3)."""
    cps = list(cps)
    while cps:
        score = [min(W / SIGNIFICANCE, v / gate) for W, v in _tests(sums, cps, lrv)]
        k = int(np.argmin(score))
        if score[k] >= 1.0:
            break
        cps.pop(k)
    return cps


def drift(Z, e, w, s):
    """Offset and gain linear in ``s`` (-1/2 .. 1/2 over the recording): (W of eq. 3, end-to-end
    change v, RSS reduction over one stretch, the slope theta_1 and its inverse normal block,
    the long-run variance of its residuals)."""
    Zd = np.concatenate([Z, s[:, None] * Z], axis=1)
    Zw = Zd * w[:, None]
    A, g = Zw.T @ Zd, Zw.T @ e
    imp_d, th = _solve(A, g)
    imp_0, _ = _solve(A[:4, :4], g[:4])
    lrv = long_run_variance(e - Zd @ th)
    slope = th[4:]
    v = float(np.sqrt(np.average((Z @ slope) ** 2, weights=w)))
    T = float(imp_d - imp_0)
    Ainv = np.linalg.inv(A + (1e-9 * np.trace(A) + 1e-300) * np.eye(8))
    return T / lrv, v, T, slope, Ainv[4:, 4:], lrv


def two_states(Z, e, w, iterations: int = 60):
    """The two-state mixture of regressions (EM) on the design ``Z`` (:func:`quadratic_design`) from
    several starts: (likelihood ratio against one state, separation, within-state noise, share of
    state 1, state-1 probability of each reading, theta_1, theta_2) of the start that ends with the
    highest likelihood."""
    u = Z[:, 1:4]
    n = len(e)
    Q = np.column_stack([u * u, 2 * u[:, 0] * u[:, 1], 2 * u[:, 0] * u[:, 2], 2 * u[:, 1] * u[:, 2], np.ones(n)])
    _, q = _wls(Q, e * e, w)  # excess variance as a quadratic form in u: its main axis is the first start
    S = np.array([[q[0], q[3], q[4]], [q[3], q[1], q[5]], [q[4], q[5], q[2]]])
    starts = [np.linalg.eigh(S)[1][:, -1], *np.eye(3), *np.random.default_rng(0).normal(size=(2, 3))]
    _, th0 = _wls(Z, e, w)
    s0 = max(float(np.average((e - Z @ th0) ** 2, weights=w)), 1e-30)
    W = float(w.sum())
    ll0 = -0.5 * W * (np.log(2 * np.pi * s0) + 1)
    best = None
    for v in starts:
        got = _em(Z, e, w, (e * (u @ v) > 0).astype(float), th0, s0, iterations)
        if best is None or got[0] > best[0]:
            best = got
    ll1, r, t1, t2, s2 = best
    sep = float(np.sqrt(np.average((Z @ (t1 - t2)) ** 2, weights=w)))
    return 2 * (ll1 - ll0), sep, float(np.sqrt(s2)), float(np.average(r, weights=w)), r, t1, t2


def _em(Z, e, w, r, th0, s0, iterations):
    """EM of the two-state mixture from the state-1 probabilities ``r``: (log-likelihood, r, theta_1,
    theta_2, within-state variance)."""
    t1 = t2 = th0
    s2 = s0
    lse = np.zeros(len(e))
    for _ in range(iterations):
        pi = float(np.clip(np.average(r, weights=w), 1e-6, 1 - 1e-6))
        _, t1 = _wls(Z, e, w * r + 1e-12)
        _, t2 = _wls(Z, e, w * (1 - r) + 1e-12)
        d1, d2 = e - Z @ t1, e - Z @ t2
        s2 = max(float(np.average(r * d1 * d1 + (1 - r) * d2 * d2, weights=w)), 1e-30)
        l1 = np.log(pi) - d1 * d1 / (2 * s2)
        l2 = np.log(1 - pi) - d2 * d2 / (2 * s2)
        mx = np.maximum(l1, l2)
        lse = mx + np.log(np.exp(l1 - mx) + np.exp(l2 - mx))
        r_new = np.exp(l1 - lse)
        done = float(np.max(np.abs(r_new - r))) < 1e-4
        r = r_new
        if done:
            break
    return float(np.sum(w * lse)) - 0.5 * float(w.sum()) * np.log(2 * np.pi * s2), r, t1, t2, s2


def quadratic_design(u: np.ndarray) -> np.ndarray:
    """Rows (1, u, u_x^2 - u_z^2, u_y^2 - u_z^2, u_x u_y, u_x u_z, u_y u_z): every quadratic function of a
    unit direction (what an offset, gain and shape perturbation of an ellipsoid does to the residual)."""
    return np.column_stack([np.ones(len(u)), u, u[:, 0] ** 2 - u[:, 2] ** 2, u[:, 1] ** 2 - u[:, 2] ** 2,
                            u[:, 0] * u[:, 1], u[:, 0] * u[:, 2], u[:, 1] * u[:, 2]])


def smooth_part(u: np.ndarray, e: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """The part of the residual that is a quadratic function of the direction (:func:`quadratic_design`:
    a model held below the full ellipsoid, a sphere forced on an ellipsoid), fitted on the readings
    ``sel`` with the dwell weights."""
    Q = quadratic_design(u)
    i = np.flatnonzero(sel)
    _, beta = _wls(Q[i], e[i], dwell_weights(u[i]))
    return Q @ beta


def dwell_weights(u: np.ndarray) -> np.ndarray:
    """1 for a reading in a direction cell visited about as often as most, less where the device
    dwelt (a cell visited k > 3 x the median cell's count weighs 3 x median / k)."""
    from .subsample import N_FINE, fine_cells

    cells = fine_cells(u)
    counts = np.bincount(cells, minlength=N_FINE)
    typical = DWELL * float(median(counts[counts > 0].astype(float)))
    return np.minimum(1.0, typical / counts[cells])


def _autocorrelated(e) -> bool:
    """The residuals' lag-1 autocorrelation is above 4 / sqrt(n): the readings, in no smooth trajectory,
    still hold an order in time (a logger at a few Hz; in random order it is 0 within 1 / sqrt(n))."""
    n = len(e)
    if n < MIN_MIXTURE:
        return False
    d = e - e.mean()
    v = float(d @ d)
    return v > 0 and float(d[1:] @ d[:-1]) / v > 4.0 / np.sqrt(n)


def _moments_suspect(e) -> bool:
    """Skewness or kurtosis 4 standard errors from a normal distribution's (readings in no order)."""
    n = len(e)
    d = e - e.mean()
    d2 = d * d
    v = float(d2.mean())
    if v <= 0:
        return False
    skew = float((d2 * d).mean()) / v**1.5
    kurt = float((d2 * d2).mean()) / v**2
    return abs(skew) > MIX_MOMENTS * np.sqrt(6.0 / n) or abs(kurt - 3.0) > MIX_MOMENTS * np.sqrt(24.0 / n)


def examine(raw, offset, matrix, field, *, rows=None, time=None, fitted=None, sparse: bool = False) -> TimeCheck:
    """Examine a calibration against the readings in their recorded order (the module docstring).

    Parameters
    ----------
    raw : array_like, shape (n, 3)
        The usable readings, in the order they were recorded.
    offset, matrix, field
        The calibration ``calibrated = matrix @ (raw - offset)``, ``|calibrated| = field``.
    rows : array_like of int, optional
        Row number of each reading in the input (default 0..n-1), for the report.
    time : array_like, optional
        Time stamp of each reading (seconds), for the report.
    fitted : array_like of bool, optional
        The readings the fit kept (inliers); the others are examined too (a set-aside stretch may
        be the other session), with their residuals limited to +-max(10 residuals, 5 %).
    sparse : bool
        The readings are a sample of a longer recording in time order (a streamed fit's): the
        short-term noise cannot be measured, the residual RMS stands in for it.

    Returns
    -------
    TimeCheck
    """
    x = np.asarray(raw, dtype=float)
    n = len(x)
    rows = np.arange(n) if rows is None else np.asarray(rows)
    fitted = np.ones(n, dtype=bool) if fitted is None else np.asarray(fitted, dtype=bool)
    if n < 8:
        return TimeCheck(False, float("nan"), float("nan"), 0.0, checked=False)
    X = np.ascontiguousarray(x.T)  # columns: the passes below run over contiguous values
    Y = (np.asarray(matrix, dtype=float) / float(field)) @ (X - np.asarray(offset, dtype=float)[:, None])
    nr = np.sqrt(Y[0] * Y[0] + Y[1] * Y[1] + Y[2] * Y[2])
    e = nr - 1.0
    distinct = np.ones(n, dtype=bool)
    distinct[1:] = (X[0, 1:] != X[0, :-1]) | (X[1, 1:] != X[1, :-1]) | (X[2, 1:] != X[2, :-1])
    every_distinct, every_fitted = bool(distinct.all()), bool(fitted.all())
    fd = distinct if every_fitted else fitted & distinct
    ed = e if every_distinct and every_fitted else e[fd]
    if len(ed) < 8:
        return TimeCheck(False, float("nan"), float("nan"), 0.0, checked=False)
    res = float(np.sqrt(ed @ ed / len(ed)))
    dY = np.diff(Y if every_distinct else Y[:, distinct], axis=1)
    steps = np.sqrt(dY[0] * dY[0] + dY[1] * dY[1] + dY[2] * dY[2])
    ordered = not sparse and len(steps) >= 20 and float(median(steps)) < ORDERED_STEP
    if not ordered and not sparse and _autocorrelated(ed):
        sparse = True  # no trajectory (a slow logger, a fast turn), but the residuals hold their order
    u = (Y / np.maximum(nr, 1e-300)).T  # the calibrated directions, rows
    noise = max(short_term_noise(ed), NOISE_FLOOR) if ordered else float("nan")
    ratio = 1.0 + 3.0 * NOISE_SCATTER / np.sqrt(len(ed))  # a residual up to this many noise levels is noise
    model_error = float(np.sqrt(max(res**2 - (ratio * noise) ** 2, 0.0))) if ordered else 0.0
    floor = noise if ordered else res  # the noise of one reading: short-term, or (sparse) the residual
    gate = max(MIN_SIZE, floor)
    changes: list = []
    segments = ((int(rows[0]), int(rows[-1]) + 1, 0),)
    aside = 0.0 if every_fitted else float(np.mean(~fitted[distinct]))
    stretches, stretch_segments = [], segments
    if ordered and aside >= ASIDE_SHARE:  # stretches of readings the fit set aside: another ellipsoid
        stretches, stretch_segments = _aside_stretches(e, fitted, rows, time, segments)
        if not stretches:  # ... or runs of them, alternating with the fitted ones: a second state
            change, runs = _aside_runs(x, e, fitted, rows, time, noise)
            if change is not None:
                return TimeCheck(ordered, noise, res, model_error, (change,), runs, checked=True)
    if (ordered and (model_error > 0 or aside >= ASIDE_SHARE)) or sparse:
        e = e - smooth_part(u, e, fd)  # what a function of the direction explains is no change in time
        keep = distinct & (fitted | (np.abs(e) < 0.5))
        idx = np.flatnonzero(keep)
        lim = max(10 * res, 0.05)
        ek = np.clip(e[idx], -lim, lim)
        Z = design(u[idx])
        w = dwell_weights(u[idx])
        m = max(MIN_SEGMENT, int(SEGMENT_SHARE * len(idx)))
        block = max(1, -(-len(idx) // MAX_BLOCKS))
        found = []
        if len(idx) >= 2 * m:  # the stretches' ends are candidates too: placed and tested as the others
            ends = [c.index for c in stretches] + [c.end_index for c in stretches if c.end_index is not None]
            pos = np.searchsorted(rows[idx], ends) if ends else []
            cps, stats, lrv, sums = change_points(Z, ek, w, floor**2, m, gate, block, extra=pos)
            found = [(p * block, W, v) for p, (W, v) in zip(cps, stats)]
            spans = uncertain(sums, cps, lrv, m)
        s = (np.arange(len(idx)) + 0.5) / len(idx) - 0.5
        if time is not None:
            tk = np.asarray(time, dtype=float)[idx]
            if np.all(np.isfinite(tk)) and tk[-1] > tk[0]:
                s = (tk - tk[0]) / (tk[-1] - tk[0]) - 0.5
        Wd, vd, Td, slope, Sd, lrvd = drift(Z, ek, w, s)
        drifting = Wd >= SIGNIFICANCE and vd >= gate
        if drifting and found:  # both explain the readings: the smaller penalised residual wins
            gain_pw = _piecewise_gain(sums, [p // block for p, _, _ in found])
            pen = np.log(len(idx))
            drifting = Td - 8 * lrvd * pen >= gain_pw - 4 * (len(found) + 1) * lrv * pen
        if drifting:
            changes.append(_drift_change(slope, Sd, vd, Wd, idx, rows, time, matrix, field, lrvd))
        elif found:
            cuts = [0, *[p for p, _, _ in found], len(idx)]
            for j, (p, W, v) in enumerate(found):
                changes.append(_step_change(Z, ek, w, cuts[j], p, cuts[j + 2], v, W, idx, rows, time,
                                            matrix, field, lrv))
            # the stationary stretches leave out where each change could be (its uncertain span)
            starts = [0, *[min(hi, len(idx) - 1) for _, hi in spans]]
            ends = [*[lo for lo, _ in spans], len(idx)]
            segments = tuple((int(rows[idx[a]]) if a else int(rows[0]),
                              int(rows[idx[b]]) if b < len(idx) else int(rows[-1]) + 1, k)
                             for k, (a, b) in enumerate(zip(starts, ends)) if b > a)
    if not changes and stretches:  # set aside, and on an ellipsoid eq. (1) does not reach (a remount)
        changes, segments = list(stretches), stretch_segments
    if not changes and len(ed) >= MIN_MIXTURE:
        # the readings the fit kept and those near it (a state the screen set aside is one of the two)
        sel = np.flatnonzero(distinct & (fitted | (np.abs(e) < 0.5)))
        try_mix = model_error >= 0.5 * noise if ordered else _moments_suspect(e[sel])
        if try_mix:
            ws = dwell_weights(u[sel])
            if not (ordered or sparse):
                e = e - smooth_part(u, e, fd)
            Zs = quadratic_design(u[sel])  # each state its own quadratic: the shared fit bends both
            LR, sep, within, pi, r, t1, t2 = two_states(Zs, e[sel], ws)
            if (LR >= MIX_LR and sep >= MIX_SEPARATION * within and sep >= gate
                    and MIX_SHARE <= pi <= 1 - MIX_SHARE):
                change, runs = _states_change(r, t1, t2, sep, LR, within, Zs, sel, rows, time, matrix, field,
                                              ordered or sparse)
                changes.append(change)
                if runs:
                    segments = runs
    return TimeCheck(ordered, noise, res, model_error, tuple(changes), segments, checked=ordered or sparse)


def _rate_splits(a: np.ndarray, m: int) -> list:
    """Change points of the share of set-aside readings (binary segmentation of a Bernoulli rate: a
    split is kept when its likelihood ratio exceeds 50 and the shares differ by at least one half)."""
    n = len(a)
    c = np.concatenate([[0.0], np.cumsum(a)])

    def ll(k, N):
        p = np.clip(k / np.maximum(N, 1), 1e-12, 1 - 1e-12)
        return k * np.log(p) + (N - k) * np.log(1 - p)

    out, stack = [], [(0, n)]
    while stack:
        lo, hi = stack.pop()
        t = np.arange(lo + m, hi - m + 1)
        if not len(t):
            continue
        kL, kR = c[t] - c[lo], c[hi] - c[t]
        nL, nR = t - lo, hi - t
        LR = 2 * (ll(kL, nL) + ll(kR, nR) - ll(c[hi] - c[lo], hi - lo))
        j = int(np.argmax(LR))
        if LR[j] >= 50 and abs(kL[j] / nL[j] - kR[j] / nR[j]) >= 0.5:
            out.append(int(t[j]))
            stack += [(lo, int(t[j])), (int(t[j]), hi)]
    return sorted(out)


def _aside_runs(x, e, fitted, rows, time, floor):
    """The readings set aside in runs (each at least :data:`RUN_MIN` long, together 5 % of the readings
    and 50), when they lie on one ellipsoid of their own (an algebraic fit of them leaves at most
    3 x the noise floor, and 2 %): a second state of the sensor too far from the fitted one for the
    robust fit to keep (a motor's field far larger than the noise, switched on and off). Returns the
    Change and the segments (parts 0 and 1 alternating), or (None, None)."""
    from . import algebraic

    n = len(e)
    a = ~fitted
    edges = np.flatnonzero(np.diff(np.concatenate([[0], a.astype(np.int8), [0]])))
    runs: list = []
    for lo, hi in zip(edges[::2], edges[1::2]):  # runs apart by fewer fitted readings than RUN_MIN are one
        if runs and lo - runs[-1][1] < RUN_MIN:
            runs[-1] = (runs[-1][0], int(hi))
        else:
            runs.append((int(lo), int(hi)))
    runs = [(lo, hi) for lo, hi in runs if hi - lo >= RUN_MIN]
    inside = sum(int(np.count_nonzero(a[lo:hi])) for lo, hi in runs)
    if not runs or inside < max(50, SEGMENT_SHARE * n) or inside < 0.5 * np.count_nonzero(a):
        return None, None
    other = np.concatenate([x[lo:hi][a[lo:hi]] for lo, hi in runs])
    c = other.mean(axis=0)
    s = float(np.sqrt(np.mean(np.sum((other - c) ** 2, axis=1))))
    if not s > 0:
        return None, None
    X = ((other - c) / s).T
    ell = algebraic.li_griffiths(algebraic.moment_sum(X) / X.shape[1])
    if ell is None:
        return None, None
    centre, A = ell
    d = X.T - centre
    r = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", d, A, d), 0.0)) - 1.0
    if not float(np.sqrt(np.mean(r * r))) <= max(3 * floor, MIN_SIZE + 0.005):
        return None, None
    size = float(np.sqrt(np.mean(np.minimum(np.concatenate([e[lo:hi][a[lo:hi]] for lo, hi in runs]) ** 2, 1.0))))
    i, ti = _at(runs[0][0], rows, time)
    last = runs[-1]
    j, tj = (_at(last[1], rows, time) if last[1] < n else _at(last[0], rows, time))
    count = 2 * len(runs) - (runs[0][0] == 0) - (last[1] == n)
    kind = "switching" if len(runs) >= 2 else "ellipsoid"
    change = Change(kind, i, ti, 100 * size, end_index=j, end_time=tj, count=int(count) if kind == "switching"
                    else int(inside))
    out, pos = [], 0
    for lo, hi in runs:
        if lo > pos:
            out.append((int(rows[pos]), int(rows[lo]), 0))
        out.append((int(rows[lo]), int(rows[hi]) if hi < n else int(rows[-1]) + 1, 1))
        pos = hi
    if pos < n:
        out.append((int(rows[pos]), int(rows[-1]) + 1, 0))
    return change, tuple(out)


def _aside_stretches(e, fitted, rows, time, segments):
    """Stretches of at least 5 % of the readings (and 40) of which the fit set aside most: a part of
    the recording on another ellipsoid, too far from this one for the robust fit to keep it (sessions
    appended far apart, a remount); found as change points of the share set aside. (changes,
    segments) as :func:`examine` returns them."""
    n = len(e)
    m = max(MIN_SEGMENT, int(SEGMENT_SHARE * n))
    a = (~fitted).astype(float)
    cuts = [0, *_rate_splits(a, m), n]
    spans = [(lo, hi, float(a[lo:hi].mean())) for lo, hi in zip(cuts[:-1], cuts[1:])]
    if not any(p >= 0.5 for _, _, p in spans):
        return [], segments
    merged: list = []  # neighbouring spans of the same kind (mostly set aside, or mostly fitted) joined
    for lo, hi, p in spans:
        off = p >= 0.5
        if merged and merged[-1][2] == off:
            merged[-1] = (merged[-1][0], hi, off)
        else:
            merged.append((lo, hi, off))
    changes, out, part = [], [], 1
    for lo, hi, off in merged:
        end = int(rows[hi]) if hi < n else int(rows[-1]) + 1
        out.append((int(rows[lo]), end, part if off else 0))
        if off:
            i, ti = _at(lo, rows, time)
            j, tj = (_at(hi, rows, time) if hi < n else (None, None))
            size = float(np.sqrt(np.mean(np.minimum(e[lo:hi] ** 2, 1.0))))
            changes.append(Change("ellipsoid", i, ti, 100 * size, end_index=j, end_time=tj, count=int(hi - lo)))
            part += 1
    return changes, tuple(out)


def _offset_gain(d, cov, matrix, field):
    """(offset %, gain %, axis) of a change theta d = (M delta / F, gamma) with covariance ``cov``;
    NaN where a part is not determined (its standard deviation above half its value and 0.5 %)."""
    a, g = d[:3], float(d[3])
    sa = float(np.sqrt(max(np.linalg.eigvalsh(cov[:3, :3])[-1], 0.0)))
    sg = float(np.sqrt(max(cov[3, 3], 0.0)))
    off = float(np.linalg.norm(a))
    delta = np.linalg.solve(np.asarray(matrix, dtype=float) / float(field), a)  # raw frame, in field units
    ok_a = sa <= max(0.5 * off, 0.005)
    ok_g = sg <= max(0.5 * abs(g), 0.005)
    return (100 * off if ok_a else float("nan"), 100 * g if ok_g else float("nan"),
            axis_name(delta) if ok_a and off > 0 else "")


def _kind(off, gain) -> str:
    o = off if np.isfinite(off) else 0.0
    g = abs(gain) if np.isfinite(gain) else 0.0
    if g < 0.3 * o:
        return "offset"
    if o < 0.3 * g:
        return "gain"
    return "offset and gain"


def _at(i, rows, time):
    return int(rows[i]), (float(time[i]) if time is not None and np.isfinite(time[i]) else None)


def _step_change(Z, e, w, a, t, b, v, W, idx, rows, time, matrix, field, lrv) -> Change:
    _, tL = _wls(Z[a:t], e[a:t], w[a:t])
    _, tR = _wls(Z[t:b], e[t:b], w[t:b])
    cov = np.zeros((4, 4))
    for lo, hi in ((a, t), (t, b)):
        Zw = Z[lo:hi] * w[lo:hi, None]
        A = Zw.T @ Z[lo:hi]
        cov += lrv * np.linalg.inv(A + (1e-9 * np.trace(A) + 1e-300) * np.eye(4))
    off, gain, axis = _offset_gain(tR - tL, cov, matrix, field)
    i, ti = _at(idx[t], rows, time)
    return Change(_kind(off, gain), i, ti, 100 * v, off, gain, axis, statistic=W)


def _drift_change(slope, Sd, v, W, idx, rows, time, matrix, field, lrv) -> Change:
    off, gain, axis = _offset_gain(slope, lrv * Sd, matrix, field)
    i, ti = _at(idx[0], rows, time)
    j, tj = _at(idx[-1], rows, time)
    return Change("drift", i, ti, 100 * v, off, gain, axis, end_index=j, end_time=tj, statistic=W)


def _states_change(r, t1, t2, sep, LR, within, Z, sel, rows, time, matrix, field, ordered):
    """The Change of two states and, in a trajectory, its runs (first row, last row + 1, state) with
    state 0 the larger; readings between two runs go to the nearer."""
    state = r > 0.5
    big = bool(np.mean(state) >= 0.5)  # state True is the larger
    q = t2 - t1 if big else t1 - t2  # from the larger state to the smaller
    d = np.concatenate([-q[1:4], q[:1]])  # its offset (the u terms) and gain (the constant), as in eq. (1)
    off, gain, axis = _offset_gain(d, np.zeros((4, 4)), matrix, field)
    plain = Change("states", None, None, 100 * sep, off, gain, axis, statistic=LR)
    if not ordered:
        return plain, ()
    # switches, counted on the readings whose two states are told apart (3 within-state noise
    # levels between them) and confidently assigned; a run must hold 2 of them
    clear = (np.abs(Z @ (t1 - t2)) >= MIX_SEPARATION * within) & ((r < 0.05) | (r > 0.95))
    k = np.flatnonzero(clear)
    if len(k) < 2:
        return plain, ()
    sk = state[k]
    starts = np.concatenate([[0], np.flatnonzero(np.diff(sk.astype(np.int8))) + 1])
    lengths = np.diff(np.append(starts, len(sk)))
    merged: list = []  # (first clear index, last clear index, state)
    for a, m in zip(starts, lengths):
        if m < 2:
            continue
        st = bool(sk[a])
        if merged and merged[-1][2] == st:
            merged[-1] = (merged[-1][0], int(a + m - 1), st)
        else:
            merged.append((int(a), int(a + m - 1), st))
    if len(merged) < 2:
        return plain, ()
    i, ti = _at(sel[k[merged[1][0]]], rows, time)
    j, tj = _at(sel[k[merged[-1][0]]], rows, time)
    change = Change("switching", i, ti, 100 * sep, off, gain, axis, end_index=j, end_time=tj, count=len(merged) - 1,
                    statistic=LR)
    bounds = [int(rows[0])]
    for (_, last, _), (first, _, _) in zip(merged[:-1], merged[1:]):
        bounds.append(int(rows[sel[(k[last] + k[first] + 1) // 2]]))
    bounds.append(int(rows[-1]) + 1)
    runs = tuple((bounds[q], bounds[q + 1], 0 if merged[q][2] == big else 1) for q in range(len(merged)))
    return change, runs
