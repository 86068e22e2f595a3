r"""Steps 1-2 of the pipeline: validate the readings, screen gross outliers, normalise.

Validation
    The readings are an (n, 3) array of real numbers; rows with NaN, infinite values or values
    beyond :data:`MAX_ABS` (whose squares would overflow) are ignored and counted; fewer than
    :data:`MIN_SAMPLES` usable readings, text, complex numbers or objects are refused.

Readings not measured (robust method only, :mod:`spherecal.fit.rails`)
    Runs of a stuck logger count as the sensor's own repeat; readings at a rail of an axis
    (clipping, a converter's overflow value) are set aside and counted.

Screening (robust method only)
    The high-breakdown screen of :mod:`spherecal.fit.screen` sets far outliers aside (their row
    numbers are kept for the quality report) and gives a robust start.

Normalisation
    :math:`x_n = (x - c)/s` with :math:`c` the mean and :math:`s` the RMS distance to it, computed
    on readings divided by a power of two (exact) so that neither 1e90 nor 1e-90 over- or underflows
    when squared; the 10 x 10 moment matrix :math:`S = \overline{D(x_n) D(x_n)^\top}` of eq. (1) of
    :mod:`spherecal.fit.algebraic` holds every moment of degree <= 4 the algebraic starts need.
"""

from __future__ import annotations

from dataclasses import dataclass, field as dataclass_field, replace
from typing import Callable, Iterator

import numpy as np

from ..errors import InputError, InsufficientDataError
from ..geometry import rownorm
from ..profiling import stage
from . import algebraic, geometric, rails as rails_mod, screen as screen_mod

MIN_SAMPLES = 7

MAX_ABS = 1e100  # readings beyond this are ignored like NaN (their squares would overflow); spreads
MIN_SPREAD = 1e-100  # below this are refused: the problem is scale-free, but not without bound


def usable_rows(x: np.ndarray) -> np.ndarray:
    """Mask of the rows of an (n, 3) float array with three finite values within +-MAX_ABS."""
    with np.errstate(invalid="ignore"):
        if x.size and max(float(x.max()), -float(x.min())) <= MAX_ABS:  # the common case (NaN fails it)
            return np.ones(len(x), dtype=bool)
        return np.all(np.abs(x) <= MAX_ABS, axis=1)


def validate(samples) -> tuple[np.ndarray, int, np.ndarray]:
    """(usable readings, number ignored, their row numbers) of an (n, 3) array, or an error."""
    a = samples if isinstance(samples, np.ndarray) else None
    if a is None:
        try:
            a = np.asarray(samples)
        except (TypeError, ValueError) as exc:
            raise InputError(f"samples: expected an (n, 3) array of numbers ({exc})") from exc
    if a.dtype.kind not in "biuf":
        what = {"c": "complex numbers", "U": "text", "S": "bytes", "O": "Python objects",
                "M": "dates", "m": "time spans"}.get(a.dtype.kind, f"values of type {a.dtype}")
        raise InputError(f"samples: expected real numbers, found {what} (dtype {a.dtype}); "
                         "convert the readings to floating point first")
    x = np.asarray(a, dtype=float, order="C")
    if x.ndim != 2 or x.shape[1] != 3:
        raise InputError(
            f"samples: expected shape (n, 3), one row per reading with its x, y, z values; found shape {x.shape}"
        )
    ok = usable_rows(x)
    idx = np.flatnonzero(ok)
    if len(idx) < len(x):
        x = x[idx]
    if len(x) < MIN_SAMPLES:
        with np.errstate(invalid="ignore"):
            huge = np.all(np.isfinite(x_all := np.asarray(a, dtype=float)), axis=1) & ~ok
        if np.count_nonzero(huge) >= MIN_SAMPLES:
            big = float(np.median(np.abs(x_all[huge]).max(axis=1)))
            raise InputError(
                f"samples: {np.count_nonzero(huge)} readings are of magnitude about {big:.3g}, beyond the range "
                f"spherecal fits (+-{MAX_ABS:g} in any unit): divide them by a power of ten first (the calibration "
                "scales back exactly), or check the columns and the unit"
            )
        raise InsufficientDataError(
            f"samples: only {len(x)} usable readings, at least {MIN_SAMPLES} are needed (a few hundred "
            "spread over all orientations give a good calibration): record longer while rotating the device"
        )
    return x, int(len(ok) - len(idx)), idx


@dataclass(frozen=True)
class Prepared:
    """What the estimator needs from the readings, however they were read.

    ``x`` are the readings used for refinement and quality (all finite readings, or a bounded
    well-spread subsample when streaming), ``idx`` their row numbers in the input, ``c`` and ``s``
    the normalisation, ``S`` the moment matrix of *all* readings in normalised coordinates.
    """

    x: np.ndarray
    idx: np.ndarray
    n_total: int
    n_dropped: int
    c: np.ndarray
    s: float
    S: np.ndarray
    basis: str = "all samples"
    rejected: np.ndarray = dataclass_field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    start: tuple | None = None  # (centre, W) of the robust screen: |W (x - centre)| = 1, raw units
    n_rejected: int | None = None  # readings set aside by the screen (default: len(rejected))
    sample: np.ndarray | None = None  # a uniform random sample of every usable reading (streamed fits: x is
    # spread over directions, not uniform); the refusal rules judge the share of outliers on it
    sample_rows: np.ndarray | None = None  # its positions among the usable readings, in stream order
    rejected_x: np.ndarray | None = None  # the readings the screen set aside (rows ``rejected``), in memory
    time: np.ndarray | None = None  # time stamp (seconds) of each reading of ``x``, when known
    rejected_time: np.ndarray | None = None  # ... and of each of ``rejected_x``
    n_repeated: int = 0  # rows of a stuck logger, counted once (spherecal.fit.rails)
    repeats: dict | None = None
    n_saturated: int = 0  # readings at a rail of an axis, set aside
    rails: tuple = ()
    rail_rows: np.ndarray | None = None  # their rows

    @property
    def rejected_count(self) -> int:
        """Readings the screen set aside."""
        return len(self.rejected) if self.n_rejected is None else int(self.n_rejected)

    @property
    def xn(self) -> np.ndarray:
        """The readings, normalised."""
        return (self.x - self.c) / self.s

    def blocks(self, size: int = 65536) -> Iterator[np.ndarray]:
        """Normalised readings in blocks (bounded memory for large recordings)."""
        for i in range(0, len(self.x), size):
            yield (self.x[i:i + size] - self.c) / self.s

    def map_blocks(self, fn: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """Concatenate fn(block) over the normalised blocks."""
        return np.concatenate([fn(b) for b in self.blocks()])

    def column_blocks(self, size: int = 65536) -> Iterator[np.ndarray]:
        """Normalised readings in blocks of columns (3, k): the layout of the fit's inner loops."""
        for i in range(0, len(self.x), size):
            X = np.ascontiguousarray(self.x[i:i + size].T)
            X -= self.c[:, None]
            X /= self.s
            yield X

    def map_column_blocks(self, fn: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """Concatenate fn(columns) over :meth:`column_blocks`."""
        return np.concatenate([fn(X) for X in self.column_blocks()])

    def distances(self, theta, model) -> np.ndarray:
        """Distances (eq. 4 of :mod:`spherecal.fit.geometric`) of every reading, in blocks."""
        return self.map_column_blocks(lambda X: geometric.distances_of_columns(theta, X, model))

    def gauss_newton_info(self, theta, model):
        """(J^T J, robust sigma) of the distances over all readings, block by block."""
        A, rs = 0.0, []
        for b in self.blocks():
            r, J = geometric.distance_jacobian(theta, b, model)
            A = A + J.T @ J
            rs.append(r)
        return A, geometric.robust_sigma(np.concatenate(rs))

    def covariance(self) -> np.ndarray:
        """Covariance of the normalised readings (their mean is 0 by construction)."""
        m = algebraic.raw_moments(self.S)
        C = np.empty((3, 3))
        for i in range(3):
            for j in range(3):
                e = [0, 0, 0]
                e[i] += 1
                e[j] += 1
                mi = [0, 0, 0]
                mi[i] = 1
                mj = [0, 0, 0]
                mj[j] = 1
                C[i, j] = m[tuple(e)] - m[tuple(mi)] * m[tuple(mj)]
        return C


def prepare(samples, *, robust: bool = False, seed: int = 0, time=None, rows=None) -> Prepared:
    """Validate an (n, 3) array and normalise it (steps 1-2); with ``robust`` the runs of a stuck logger
    count once, the readings at a rail are set aside (:mod:`spherecal.fit.rails`) and the high-breakdown
    screen of :mod:`spherecal.fit.screen` sets gross outliers aside. ``time``: the rows' time
    stamps, kept for the report of :mod:`spherecal.fit.changes`; ``rows``: the row number of each
    reading in the recording (default 0..n-1), which every report of rows gives."""
    x, n_dropped, idx = validate(samples)  # idx: positions in samples until the end
    n_total = len(x) + n_dropped
    t = check_time(time, n_total)
    rowmap = check_rows(rows, n_total)
    keep, repeats, at_rail, found = np.ones(len(x), dtype=bool), None, np.zeros(len(x), dtype=bool), ()
    if robust:  # the robust method's defences; the others fit what they are given
        keep, repeats = rails_mod.repeated_runs(x)
        at_rail, found = rails_mod.rails(x[keep] if repeats else x)
    n_repeated = repeats["rows"] if repeats else 0
    rail_rows = None
    if repeats or found:
        kept = np.flatnonzero(keep)
        sel = kept[~at_rail] if found else kept
        rail_rows = idx[kept[at_rail]] if found else None
        if len(sel) < MIN_SAMPLES:
            raise InsufficientDataError(
                f"samples: only {len(sel)} readings are neither repeats of a stuck logger nor at the limit of an axis "
                f"({n_repeated} repeated, {int(np.count_nonzero(at_rail))} at a rail): the sensor was not read or "
                "saturated; check the logger and the sensor's range setting, and record again")
        x, idx = x[sel], idx[sel]
    rejected = np.zeros(0, dtype=np.int64)
    rejected_x = None
    start = None
    if robust and len(x) >= screen_mod.MIN_READINGS:
        with stage("screen"):
            sc = screen_mod.screen(x, seed=seed)
        if sc.n_rejected:
            rejected, rejected_x = idx[~sc.keep], x[~sc.keep]
            x, idx = x[sc.keep], idx[sc.keep]
        if sc.centre is not None:
            start = (sc.centre, sc.matrix)
    c, s = normalisation(x)
    check_spread(s, c, len(x))
    t_x = t[idx] if t is not None else None
    t_rej = t[rejected] if t is not None and len(rejected) else None
    if rowmap is not None:  # positions to the recording's row numbers
        idx, rejected = rowmap[idx], rowmap[rejected]
        rail_rows = rowmap[rail_rows] if rail_rows is not None else None
    prep = Prepared(x, idx, n_total, n_dropped, c, s, np.zeros((10, 10)), rejected=rejected, start=start,
                    rejected_x=rejected_x, time=t_x, rejected_time=t_rej, n_repeated=n_repeated, repeats=repeats,
                    n_saturated=int(np.count_nonzero(at_rail)), rails=found, rail_rows=rail_rows)
    S = np.zeros((10, 10))
    for X in prep.column_blocks():  # in bounded memory
        S += algebraic.moment_sum(X)
    return replace(prep, S=S / len(x))


def check_time(time, n: int) -> np.ndarray | None:
    """The rows' time stamps as floats (NaN where missing), or an error naming ``time``."""
    if time is None:
        return None
    a = np.asarray(time)
    if a.dtype.kind not in "biuf" and a.dtype != object:
        raise InputError(f"time: expected time stamps in seconds (real numbers), found {a.dtype}; convert dates "
                         "to seconds first")
    try:
        t = np.asarray(a, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"time: expected one time stamp in seconds per reading ({exc})") from None
    if t.ndim != 1 or len(t) != n:
        raise InputError(f"time: expected one time stamp per reading ({n}), found shape {t.shape}")
    return t


def check_rows(rows, n: int) -> np.ndarray | None:
    """The readings' row numbers as integers, or an error naming ``rows``."""
    if rows is None:
        return None
    r = np.asarray(rows)
    if r.ndim != 1 or len(r) != n or r.dtype.kind not in "iu":
        raise InputError(f"rows: expected one integer row number per reading ({n}), found {r.dtype} of shape {r.shape}")
    return r.astype(np.int64)


def normalisation(x: np.ndarray) -> tuple[np.ndarray, float]:
    """Mean and RMS distance to it, computed on readings divided by a power of two (exact) so that
    neither 1e300 nor 1e-300 over- or underflows when squared."""
    m = float(np.max(np.abs(x))) if len(x) else 0.0
    k = float(2.0 ** np.round(np.log2(m))) if np.isfinite(m) and m > 0 else 1.0
    # block by block (in cache), two passes: the mean, then the mean squared distance to it
    tot = np.zeros(x.shape[1])
    for i in range(0, len(x), _NORM_BLOCK):
        tot += (x[i:i + _NORM_BLOCK] / k).sum(axis=0)
    c = tot / len(x)
    ss = 0.0
    for i in range(0, len(x), _NORM_BLOCK):
        d = rownorm(x[i:i + _NORM_BLOCK] / k - c)
        ss += float(d @ d)
    return c * k, float(np.sqrt(ss / len(x))) * k


_NORM_BLOCK = 65536


def check_spread(s: float, c: np.ndarray, n: int) -> None:
    """Refuse a cloud whose spread is zero, rounding noise, or below :data:`MIN_SPREAD`."""
    if not (s > 0 and s > 1e-12 * float(np.abs(c).max())):  # the spread is rounding noise of the values
        raise InsufficientDataError(
            f"samples: all {n} readings are the same ({np.asarray(c).tolist()}): the sensor is stuck, "
            "not connected, or the device was not rotated"
        )
    if s < MIN_SPREAD:
        raise InputError(
            f"samples: the readings spread over only {s:.3g} (their values are about "
            f"{float(np.abs(c).max()):.3g}): spherecal fits readings whose spread is at least {MIN_SPREAD:g} in "
            "any unit; multiply them by a power of ten first (the calibration scales back exactly)"
        )
