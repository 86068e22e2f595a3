r"""Readings the sensor did not measure: values stuck at a rail of an axis, and rows a logger repeated.

Saturation (clipping)
    A sensor whose range is too small for the field reads its limit on an axis for as long as the
    field is beyond it: the readings pile up at one value, the extreme of that axis, while a free
    cloud thins out towards its extremes. For each axis and each end (the largest and the smallest
    value :math:`v`), with :math:`k` the readings exactly at :math:`v` and :math:`k'` those within 2 %
    of the axis's span short of it, :math:`v` is a rail when

    .. math:: k \ge \max(5,\ 0.002\,n) \quad\text{and}\quad k > k', \qquad (1)

    with the band at least 3 steps of the converter wide (the smallest difference between the
    axis's values: at a few counts per field, an extreme value repeats because there are few values),
    and the readings at :math:`v` moving on another axis (a standard deviation of 2 % of its span:
    a device turning while clipped; a still pose at the top of an axis is no rail) or sitting at an
    extreme of every axis (a converter's overflow value, such as the HMC5883L's -4096);

    or, for an integer converter limit (:math:`2^b - 1` or :math:`-2^b`, :math:`b` = 7..15: the
    int8..int16 rails, 12-bit 2047 / -2048 and the like), :math:`k \ge 3` and :math:`k > k'`. Readings at
    a rail are set aside and counted: they lie on a plane through the rail, not on the ellipsoid,
    and would bend the fit (a 9 % clipped share moves it by 10 times the noise). When more than
    :data:`MAX_SATURATED` of the readings are at rails the recording is refused (the sensor's range
    setting is too small for the field).

Repeated rows (a logger faster than its sensor, or stuck)
    Runs of consecutive identical rows are normal when the sensor is slower than the logger (each
    value is repeated :math:`N` times, :math:`N` the median run length); a run longer than
    :math:`\max(32, 8N, 0.005\,n)` (a quantised sensor lying still repeats its value for a while) is
    a logger that kept writing the last value while the sensor was not read (a dropped bus, a hung
    driver). Such a run counts as :math:`N` readings, so that it cannot
    outweigh the measured ones (200 000 repeats of one value beside 1000 readings made the screen
    set the readings aside). Runs of the sensor's own rate are kept: their correlated residuals
    make the fit's uncertainty count the distinct readings (eq. (6) of :mod:`spherecal.fit.geometric`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .coverage import AXIS_NAMES

MAX_SATURATED = 0.2  # share of the readings at rails above which the recording is refused
RAIL_MIN, RAIL_SHARE, RAIL_BAND, RAIL_QUANTA, RAIL_MOVING = 5, 0.002, 0.02, 3, 0.02
CONVERTER_BITS = range(7, 16)
CONVERTER_MIN = 3
RUN_MIN, RUN_FACTOR, RUN_SHARE = 32, 8, 0.005


@dataclass(frozen=True)
class Rail:
    """An axis's rail: the axis, its value, the end ("max" or "min") and the readings at it."""

    axis: str
    value: float
    end: str
    count: int

    def to_dict(self) -> dict:
        return {"axis": self.axis, "value": self.value, "end": self.end, "count": self.count}


def _converter_limit(v: float) -> bool:
    return any(v == 2.0**b - 1 or v == -(2.0**b) for b in CONVERTER_BITS)


def _quantum(col: np.ndarray) -> float:
    """The step of a column's values (its smallest positive difference): 1 for counts, 0 for floats
    that differ by less than one part in 10^12."""
    d = np.diff(np.unique(col))
    d = d[d > 1e-12 * max(float(np.abs(col).max()), 1e-300)]
    return float(d.min()) if len(d) else 0.0


def rails(x: np.ndarray) -> tuple[np.ndarray, tuple]:
    """Mask of the readings at a rail of any axis (eq. 1), and the rails (:class:`Rail`)."""
    n = len(x)
    at = np.zeros(n, dtype=bool)
    if n < RAIL_MIN:
        return at, ()
    X = np.ascontiguousarray(x.T)  # columns: every reduction below runs over contiguous values
    hi, lo = X.max(axis=1), X.min(axis=1)
    k_hi, k_lo = np.count_nonzero(X == hi[:, None], axis=1), np.count_nonzero(X == lo[:, None], axis=1)
    span = hi - lo
    found = []
    for j in range(3):  # only an extreme held by a few readings is looked at further (a free cloud's is held by one)
        if not span[j] > 0:
            continue
        col = X[j]
        for v, k, end in ((float(hi[j]), int(k_hi[j]), "max"), (float(lo[j]), int(k_lo[j]), "min")):
            if k < CONVERTER_MIN or (k < max(RAIL_MIN, RAIL_SHARE * n) and not _converter_limit(v)):
                continue
            band = max(RAIL_BAND * float(span[j]), RAIL_QUANTA * _quantum(col))  # a few steps of the converter
            inside = (col < v) & (col >= v - band) if end == "max" else (col > v) & (col <= v + band)
            hit = col == v
            if k > int(np.count_nonzero(inside)) and _moving(X, j, hit, hi, lo, span):
                at |= hit
                found.append(Rail(AXIS_NAMES[j], v, end, k))
    return at, tuple(found)


def _moving(X: np.ndarray, j: int, hit: np.ndarray, hi, lo, span) -> bool:
    """The readings at a value of axis ``j`` move on another axis (clipping of a turning device), or
    sit at an extreme of the other axes too (a converter's overflow value on every axis); a still
    pose at the top of an axis does neither."""
    others = [i for i in range(3) if i != j and span[i] > 0]
    for i in others:
        h = X[i][hit]
        if float(h.std()) >= RAIL_MOVING * float(span[i]):
            return True
    return bool(others) and all(np.mean((X[i][hit] == hi[i]) | (X[i][hit] == lo[i])) >= 0.9 for i in others)


def repeated_runs(x: np.ndarray) -> tuple[np.ndarray, dict | None]:
    """Mask of the rows kept (a run of a stuck logger keeps its first N rows, N the median run length)
    and, when some were dropped, {"rows": dropped, "longest": (first row, length), "typical": N}."""
    n = len(x)
    keep = np.ones(n, dtype=bool)
    if n < RUN_MIN:
        return keep, None
    new = np.ones(n, dtype=bool)
    new[1:] = np.any(x[1:] != x[:-1], axis=1)
    if new.all():  # no repeat at all (most recordings of a noisy sensor)
        return keep, None
    starts = np.flatnonzero(new)
    lengths = np.diff(np.append(starts, n))
    typical = int(np.median(lengths))
    limit = max(RUN_MIN, RUN_FACTOR * typical, RUN_SHARE * n)
    long = np.flatnonzero(lengths > limit)
    if not len(long):
        return keep, None
    for k in long:
        keep[starts[k] + typical:starts[k] + lengths[k]] = False
    j = int(long[np.argmax(lengths[long])])
    return keep, {"rows": int(n - np.count_nonzero(keep)), "longest": (int(starts[j]), int(lengths[j])),
                  "typical": typical, "runs": int(len(long))}
