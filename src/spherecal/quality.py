"""The quality figures of a calibration: an immutable record, defined once for every layer.

The figures are computed by :mod:`spherecal.fit.quality` (where every definition and reference is);
this module only holds them, converts them to and from strict JSON and states MotionCal's
thresholds of a good calibration (PJRC MotionCal, ``quality.c``).
"""

from __future__ import annotations

from dataclasses import dataclass, field as dc_field, fields
from typing import Any

import numpy as np


@dataclass(frozen=True)
class EmptyRegion:
    """A connected group of empty cells."""

    cells: int
    direction: tuple  # unit vector at the region's centre, sensor frame
    around: str  # closest signed sensor axis, e.g. "+Z"

    def to_dict(self) -> dict:
        return {"cells": self.cells, "direction": list(self.direction), "around": self.around}


CHANGE_KINDS = ("offset", "gain", "offset and gain", "drift", "switching", "states", "ellipsoid")


@dataclass(frozen=True)
class Change:
    """A change of the calibration found in a recording (:func:`spherecal.fit.changes.examine`).

    ``kind`` is one of :data:`CHANGE_KINDS` (``ellipsoid``: a stretch of readings on another ellipsoid,
    too far from the calibration for the robust fit to keep); ``index`` the row (of the input) of the first reading after
    the change (a drift: its first reading; switching states: the first switch) and ``time`` its
    time stamp when the recording has one; ``end_index`` / ``end_time`` the last reading a drift or
    a switching spans; ``size_percent`` the change of |calibrated| it causes, RMS over the readings
    around it, in % of the field; ``offset_percent`` the move of the offset in % of the field
    (calibrated frame) and ``axis`` the sensor axis closest to it, ``gain_percent`` the change of the
    gain (NaN where the readings cannot tell them apart, e.g. a cap of directions); ``count`` the
    number of switches; ``statistic`` the test statistic of eq. (3) (the likelihood ratio for states).
    """

    kind: str
    index: int | None
    time: float | None
    size_percent: float
    offset_percent: float = float("nan")
    gain_percent: float = float("nan")
    axis: str = ""
    end_index: int | None = None
    end_time: float | None = None
    count: int = 1
    statistic: float = float("nan")

    def to_dict(self) -> dict:
        """The change as strict-JSON values (NaN as None)."""
        return plain({f.name: getattr(self, f.name) for f in fields(self)})

    @classmethod
    def from_dict(cls, d: dict) -> "Change":
        """A change from :meth:`to_dict`'s output (unknown keys ignored)."""
        kw = {f.name: d[f.name] for f in fields(cls) if f.name in d}
        for k in ("size_percent", "offset_percent", "gain_percent", "statistic"):
            if kw.get(k) is None:
                kw[k] = float("nan")
        return cls(**kw)

    def where(self) -> str:
        """'at reading 1500 (t = 30.00 s)' and, for a span, its end."""
        def at(i, t):
            return f"reading {i}" + (f" (t = {t:.2f} s)" if t is not None else "")
        if self.end_index is not None:
            return f"from {at(self.index, self.time)} to {at(self.end_index, self.end_time)}"
        return f"at {at(self.index, self.time)}"

    def describe(self) -> str:
        """One sentence: what moved, by how much and where."""
        what = []
        if np.isfinite(self.offset_percent) and self.offset_percent >= 0.5:
            what.append(f"the offset by {self.offset_percent:.1f} % of the field"
                        + (f" (along {self.axis})" if self.axis else ""))
        if np.isfinite(self.gain_percent) and abs(self.gain_percent) >= 0.5:
            what.append(f"the gain by {self.gain_percent:+.1f} %")
        moved = " and ".join(what) if what else "the calibration"
        size = f"|calibrated| by {self.size_percent:.1f} % of the field"
        if self.kind == "ellipsoid":
            def at(i, t):
                return f"{i}" + (f" (t = {t:.2f} s)" if t is not None else "")
            end = f"reading {at(self.end_index, self.end_time)}" if self.end_index is not None else "the end"
            return (f"readings {at(self.index, self.time)} to {end}, {self.count} of them, lie off the ellipsoid "
                    f"the other readings follow by {self.size_percent:.1f} % of the field RMS, too far to be the same "
                    "calibration (another session, a remount)")
        if self.kind == "drift":
            return f"a drift {self.where()}: {moved} moved steadily, {size} end to end"
        if self.kind == "switching":
            return (f"the readings switch {self.count} times between two states {self.where()}: {moved} "
                    f"differs between them, {size}")
        if self.kind == "states":
            return f"the readings fall into two states: {moved} differs between them, {size}"
        return f"a change {self.where()}: {moved} moved, {size}"


GOOD = {"gaps_percent": 15.0, "variance_percent": 4.5, "wobble_percent": 4.0, "fit_error_percent": 5.0}


@dataclass(frozen=True)
class Quality:
    """Quality figures of a calibration (every definition is in :mod:`spherecal.fit.quality`).

    Attributes
    ----------
    n_samples, n_fitted, n_outliers, n_dropped : int
        Readings read, used by the refinement, set aside as outliers (rows in ``outliers``), ignored
        for NaN or range.
    residual_rms_percent, residual_rms_cv_percent, residual_before_percent, noise_percent : float
        RMS of |calibrated| - field in % of the field (in-sample, cross-validated, before), and the
        robust noise level.
    coverage_percent, cell_counts, empty_regions, advice
        The 100 equal-area cells: share occupied, counts, the empty regions and the motion that
        fills the largest.
    gaps_percent, variance_percent, wobble_percent
        MotionCal's figures (``fit_error_percent`` is the residual under its name).
    offset_std, matrix_std, field_std, covariance
        Standard deviations and the 13 x 13 covariance of (offset, matrix, field).
    predicted_norm_error_percent, predicted_norm_error_max_percent, predicted_direction_error_deg, \
predicted_heading_error_deg, prediction_domain
        Predicted errors over the sphere ("sphere") or the plane of a planar cloud ("plane").
    correlation_time : float
        Readings over which the residuals stay correlated.
    model_scores, held, warnings, basis
        The ladder's information criterion, parameters held and why, warnings, what was fitted.
    short_term_noise_percent, model_error_percent, readings_ordered
        The noise of one reading from the readings' short-term behaviour and the part of the
        residual it does not explain (included in the predicted errors), both NaN when the readings
        are not a trajectory in time order (``readings_ordered``; None: not examined).
    changes, segments
        The changes of the calibration found along the recording (:class:`Change`, empty on a
        stationary recording) and its stationary stretches as (first row, last row + 1, part): a
        step change starts a new part, two switching states alternate between parts 0 and 1.
    n_repeated, n_saturated, saturated
        Rows that repeated the reading before them beyond the sensor's own rate (a stuck logger)
        and were counted once; readings at a rail of an axis (clipping, or a converter's overflow
        value), set aside, the rails (axis, value, count) and the rows (``saturated_rows``).

    Examples
    --------
    >>> Quality.from_dict(Quality(n_samples=10, n_fitted=10, n_outliers=0).to_dict()).n_samples
    10
    """

    n_samples: int
    n_fitted: int
    n_outliers: int
    outliers: tuple = ()
    n_dropped: int = 0
    residual_rms_percent: float = float("nan")
    residual_rms_cv_percent: float = float("nan")
    residual_before_percent: float = float("nan")
    noise_percent: float = float("nan")
    coverage_percent: float = 0.0
    cell_counts: tuple = ()
    empty_regions: tuple = ()
    gaps_percent: float = float("nan")
    variance_percent: float = float("nan")
    wobble_percent: float = float("nan")
    offset_std: tuple = (float("nan"),) * 3
    matrix_std: tuple = ((float("nan"),) * 3,) * 3
    field_std: float = float("nan")
    predicted_norm_error_percent: float = float("nan")
    predicted_norm_error_max_percent: float = float("nan")
    predicted_direction_error_deg: float = float("nan")
    predicted_heading_error_deg: float = float("nan")
    correlation_time: float = 1.0  # readings over which residuals stay correlated (>= 1)
    prediction_domain: str = "sphere"  # where the predicted errors hold: "sphere", or "plane" (planar model)
    covariance: tuple = ()  # 13 x 13: (offset 3, matrix 9 row-major, field), raw and calibrated units
    model_scores: dict = dc_field(default_factory=dict)
    held: tuple = ()
    advice: str | None = None
    warnings: tuple = ()
    basis: str = "all samples"
    short_term_noise_percent: float = float("nan")
    model_error_percent: float = float("nan")
    readings_ordered: bool | None = None
    changes: tuple = ()
    segments: tuple = ()
    n_repeated: int = 0
    n_saturated: int = 0
    saturated: tuple = ()
    saturated_rows: tuple = ()

    @property
    def fit_error_percent(self) -> float:
        """MotionCal's "fit error": the in-sample residual RMS (the same figure, under its name)."""
        return self.residual_rms_percent

    @property
    def good(self) -> bool:
        """True when every MotionCal-style figure is inside its threshold."""
        return all(getattr(self, k) < v for k, v in GOOD.items())

    def to_dict(self) -> dict:
        """The figures as strict-JSON-ready values.

        Returns
        -------
        dict
            One key per field; NaN and inf as None.
        """
        d = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("empty_regions", "changes"):
                v = [r.to_dict() if hasattr(r, "to_dict") else r for r in v]
            d[f.name] = plain(v)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Quality":
        """The figures from :meth:`to_dict`'s output.

        Parameters
        ----------
        d : dict
            Unknown keys are ignored, None values take the defaults.

        Returns
        -------
        Quality
        """
        known = {f.name for f in fields(cls)}
        kw = {k: v for k, v in d.items() if k in known}
        for k in ("outliers", "cell_counts", "held", "warnings", "offset_std", "saturated", "saturated_rows"):
            if k in kw and kw[k] is not None:
                kw[k] = tuple(kw[k])
        if kw.get("covariance"):
            kw["covariance"] = tuple(tuple(r) for r in kw["covariance"])
        if "matrix_std" in kw and kw["matrix_std"] is not None:
            kw["matrix_std"] = tuple(tuple(r) for r in kw["matrix_std"])
        if "empty_regions" in kw:
            kw["empty_regions"] = tuple(
                EmptyRegion(r["cells"], tuple(r["direction"]), r["around"]) for r in kw["empty_regions"]
            )
        if kw.get("changes") is not None:
            kw["changes"] = tuple(Change.from_dict(c) for c in kw["changes"])
        if kw.get("segments") is not None:
            kw["segments"] = tuple(tuple(int(v) for v in s) for s in kw["segments"])
        for k, v in list(kw.items()):
            if v is None and k not in ("advice", "readings_ordered"):
                kw.pop(k)
        return cls(**kw)


def plain(v: Any):
    """``v`` with numpy scalars and arrays as Python numbers and lists, NaN and inf as None (strict JSON)."""
    if isinstance(v, dict):
        return {str(k): plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [plain(x) for x in (v.tolist() if isinstance(v, np.ndarray) else v)]
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if np.isfinite(f) else None
    if isinstance(v, np.integer):
        return int(v)
    return v
