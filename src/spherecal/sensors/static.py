r"""Still intervals in a continuous log: the static poses of an accelerometer session.

Following Tedaldi, Pretto & Menegatti (2014, "A robust and easy to implement method for IMU
calibration without external equipments", ICRA, sec. IV-A) and imu_tk:

1. the *static detector* is the norm of the per-axis variances over a centred moving window of
   ``window`` seconds,

   .. math:: \varsigma(t) = \sqrt{\mathrm{var}_w(a_x)^2 + \mathrm{var}_w(a_y)^2 + \mathrm{var}_w(a_z)^2}, \qquad (1)

2. the threshold is a multiple ``k`` of :math:`\varsigma` measured over the initial still period
   (``init_time`` seconds; when unknown, the 5th percentile of :math:`\varsigma` over the log stands
   in for it). Tedaldi et al. search ``k`` over integers; we pick, among k = 2..20, the one that
   yields the most distinct poses (ties: the smallest k);
3. runs of at least ``min_still`` seconds below the threshold are poses; each pose is the mean of
   its readings with a quarter of the window trimmed at both ends (the detector lags the motion);
4. poses whose mean directions are within ``merge_deg`` degrees of each other are the same
   orientation held twice and count once as *distinct*.

A gyroscope at rest reads its bias; averaging it over the still intervals estimates it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError, InsufficientDataError
from ..fit import coverage


@dataclass(frozen=True)
class Pose:
    start: int  # first reading (index in the log)
    stop: int  # one past the last
    mean: tuple  # mean reading of the pose
    std: tuple  # standard deviation of its readings per axis


@dataclass(frozen=True)
class StillResult:
    """The still poses found in a continuous accelerometer log (:func:`detect_still`).

    Attributes
    ----------
    poses : tuple of Pose
        Each still interval: ``start``, ``stop`` (reading indices), its mean reading and spread.
    threshold : float
        The detector level below which a window counts as still.
    k : int
        The threshold as a multiple of the noise reference, chosen by the detector.
    noise : float
        The detector level of the initial still period (the noise reference).
    distinct : int
        Poses whose mean directions are more than ``merge_deg`` apart.
    min_separation_deg : float
        The smallest angle between distinct poses.
    gyro_bias : tuple of float, optional
        The gyroscope's mean over the still intervals, when gyroscope readings were given.
    advice : list of str
        What to record to improve the poses (empty when they suffice).
    """

    poses: tuple
    threshold: float
    k: int
    noise: float
    distinct: int
    min_separation_deg: float
    gyro_bias: tuple | None = None
    advice: list = field(default_factory=list)

    @property
    def means(self) -> np.ndarray:
        """The mean reading of each pose, shape (len(poses), 3)."""
        return np.array([p.mean for p in self.poses])

    def mask(self, n: int) -> np.ndarray:
        """Which readings lie inside the poses.

        Parameters
        ----------
        n : int
            The number of readings in the log.

        Returns
        -------
        numpy.ndarray of bool, shape (n,)
            True for the readings inside a pose.
        """
        m = np.zeros(n, dtype=bool)
        for p in self.poses:
            m[p.start:p.stop] = True
        return m

    def to_dict(self) -> dict:
        """The result as recorded in a calibration's metadata.

        Returns
        -------
        dict
            Counts, the threshold multiple, the gyroscope bias, the intervals and the advice.
        """
        return {"poses": len(self.poses), "distinct_poses": self.distinct, "threshold_k": self.k,
                "min_separation_deg": self.min_separation_deg,
                "gyro_bias": list(self.gyro_bias) if self.gyro_bias is not None else None,
                "intervals": [[p.start, p.stop] for p in self.poses], "advice": list(self.advice)}


def moving_variance(x: np.ndarray, w: int) -> np.ndarray:
    """Variance over a centred window of w samples, per column (edges use shorter windows)."""
    n = len(x)
    w = max(2, min(int(w), n))
    c1 = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    c2 = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x * x, axis=0)])
    lo = np.clip(np.arange(n) - w // 2, 0, n)
    hi = np.clip(np.arange(n) - w // 2 + w, 0, n)
    cnt = (hi - lo)[:, None]
    m = (c1[hi] - c1[lo]) / cnt
    return np.maximum((c2[hi] - c2[lo]) / cnt - m * m, 0.0)


def _runs(mask: np.ndarray):
    d = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _distinct(means: np.ndarray, merge_deg: float):
    if not len(means):
        return 0, float("nan"), np.zeros((0, 3))
    u = means / np.linalg.norm(means, axis=1, keepdims=True)
    reps = []
    for v in u:
        if all(np.degrees(np.arccos(np.clip(v @ r, -1, 1))) > merge_deg for r in reps):
            reps.append(v)
    reps = np.asarray(reps)
    if len(reps) < 2:
        return len(reps), float("nan"), reps
    cosang = np.clip(reps @ reps.T, -1, 1)
    np.fill_diagonal(cosang, -1)
    return len(reps), float(np.degrees(np.arccos(cosang.max()))), reps


def detect_still(acc: np.ndarray, fs: float, *, gyro: np.ndarray | None = None, init_time: float | None = None,
                 window: float = 0.5, min_still: float = 0.5, merge_deg: float = 10.0,
                 k: int | None = None) -> StillResult:
    """Find the static poses of a continuous accelerometer log sampled at ``fs`` Hz.

    A window is still when the norm of its per-axis variance is below a multiple of the noise
    reference (the initial still period, or the quietest 5 % of the log).

    Parameters
    ----------
    acc : array_like, shape (n, 3)
        Raw accelerometer readings in time order.
    fs : float
        Sampling rate in Hz.
    gyro : array_like, shape (n, 3), optional
        Gyroscope readings of the same log: their mean over the poses is the bias.
    init_time : float, optional
        Seconds of stillness at the start of the log, the noise reference.
    window : float
        Variance window in seconds.
    min_still : float
        Shortest pose in seconds.
    merge_deg : float
        Poses whose mean directions are closer than this count as one orientation.
    k : int, optional
        The threshold multiple; chosen from the log when absent.

    Returns
    -------
    StillResult
        The poses, how many distinct orientations they hold, and advice when too few.

    Examples
    --------
    >>> import numpy as np
    >>> from spherecal.sensors import detect_still
    >>> rng = np.random.default_rng(0)
    >>> poses = [(0, 0, 1), (0, 0, -1), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0)]
    >>> acc = np.vstack([np.array(p) + 0.002 * rng.standard_normal((200, 3)) for p in poses])
    >>> detect_still(acc, fs=100.0).distinct
    6
    """
    a = np.asarray(acc, dtype=float)
    w = max(3, int(round(window * fs)))
    var = moving_variance(a, w)
    det = np.sqrt(np.sum(var * var, axis=1))
    if init_time and init_time * fs > len(a):
        raise InputError(
            f"init_time (--init-time): {init_time:g} s of stillness at the start is longer than the log "
            f"({len(a) / fs:g} s at {fs:g} Hz): the still reference would include the motion; give the seconds the "
            "device lay still before it was first moved, or leave the option out (the quietest 5 % is used)")
    if init_time:
        ni = int(init_time * fs)
        ref = float(np.median(det[w:max(ni - w, w + 1)])) if ni > 3 * w else float(np.percentile(det, 5))
    else:
        ref = float(np.percentile(det, 5))
    ref = max(ref, 1e-30)
    min_len = max(2, int(round(min_still * fs)))
    trim = w // 4

    def poses_for(kk):
        out = []
        for s, e in _runs(det < kk * ref):
            s2, e2 = s + trim, e - trim
            if e2 - s2 < min_len:
                continue
            seg = a[s2:e2]
            out.append(Pose(int(s2), int(e2), tuple(seg.mean(axis=0)), tuple(seg.std(axis=0))))
        return out

    ks = [k] if k else list(range(2, 21))
    best = None
    for kk in ks:
        ps = poses_for(kk)
        nd = _distinct(np.array([p.mean for p in ps]).reshape(-1, 3), merge_deg)[0]
        if best is None or nd > best[1]:
            best = (kk, nd, ps)
    kk, nd, ps = best
    means = np.array([p.mean for p in ps]).reshape(-1, 3)
    nd, sep, reps = _distinct(means, merge_deg)
    bias = None
    gyro_advice = []
    if gyro is not None and ps:
        g = np.asarray(gyro, dtype=float)
        sel = np.concatenate([np.arange(p.start, p.stop) for p in ps])
        # a gyroscope at rest reads its bias in every pose: pose means that differ by far more than the
        # readings scatter within a pose are not a gyroscope's (a magnetometer given as one reads the
        # field, which turns with the device); such a "bias" is not reported
        pm = np.array([g[p.start:p.stop].mean(axis=0) for p in ps])
        noise = float(np.median([np.linalg.norm(g[p.start:p.stop].std(axis=0)) for p in ps]))
        spread = float(np.max(np.linalg.norm(pm - np.median(pm, axis=0), axis=1))) if len(ps) > 1 else 0.0
        if len(ps) > 1 and spread > GYRO_POSE_SPREAD * max(noise, 1e-12):
            gyro_advice = [f"gyroscope: its mean changes by {spread:.3g} between still poses, {spread / max(noise, 1e-300):.0f} "
                           "times its scatter within a pose; a gyroscope at rest reads only its bias, so these are "
                           "not gyroscope readings (check the gyroscope columns): no bias is reported"]
        else:
            bias = tuple(float(v) for v in g[sel].mean(axis=0))
    advice = (pose_advice(reps) if nd < 12 else []) + gyro_advice
    return StillResult(tuple(ps), kk * ref, kk, ref, nd, sep, bias, advice)


# a gyroscope whose still-pose means differ by more than this many times its within-pose scatter is not
# a gyroscope at rest (the bias drifts by a fraction of the noise over a calibration session)
GYRO_POSE_SPREAD = 10.0


def pose_advice(directions: np.ndarray) -> list[str]:
    """What to add when there are too few distinct poses, and in which directions: the orientations
    farthest from every pose so far (greedy farthest-point sampling over the sphere)."""
    nd = len(directions)
    if nd >= 12:
        return []
    need_full = 12  # 9 parameters with 3 readings to spare
    add = max(need_full - nd, 1)
    msg = (f"found {nd} distinct static poses: the full model (offset, scales and cross-axis terms) needs at "
           f"least {need_full}" + (", so a reduced model was fitted" if nd < need_full else "") +
           f"; add {add} more")
    if nd:
        from ..geometry import fibonacci_sphere

        cand = fibonacci_sphere(400)
        have = list(np.asarray(directions) / np.linalg.norm(directions, axis=1, keepdims=True))
        picks = []
        for _ in range(min(add, 3)):
            cos_near = np.max(cand @ np.asarray(have).T, axis=1)
            best = cand[int(np.argmin(cos_near))]
            picks.append(describe_direction(best))
            have.append(best)
        # an accelerometer at rest reads +1 g along the axis that points up
        msg += ", for example held still with " + "; with ".join(picks)
    return [msg]


def describe_direction(v: np.ndarray) -> str:
    """How to hold the device so that direction v (sensor frame) points up, in words."""
    v = v / np.linalg.norm(v)
    big = [i for i in np.argsort(-np.abs(v)) if abs(v[i]) > 0.35]
    names = [("+" if v[i] >= 0 else "-") + coverage.AXIS_NAMES[i] for i in big]
    if len(names) <= 1:
        return f"its {coverage.axis_name(v)} axis up"
    if len(names) == 2:
        return f"the edge between its {names[0]} and {names[1]} axes up"
    return f"the corner between its {names[0]}, {names[1]} and {names[2]} axes up"


def require_poses(still: StillResult, minimum: int = 6) -> None:
    if still.distinct < minimum:
        raise InsufficientDataError(
            f"samples: only {still.distinct} distinct static poses were found (at least {minimum} are needed). "
            + (still.advice[0] if still.advice else "") +
            "; hold each pose still for a second or two, or fit all readings without --static"
        )
