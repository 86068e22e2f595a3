r"""Refusal rules: when the quality figures say the readings cannot support the calibration.

A fit always produces numbers; these rules decide from its quality figures (not only from counts)
whether those numbers are a calibration. Each rule that holds is named in the refusal, with the
figure, the limit and what to record instead; :func:`spherecal.fit` raises
:class:`~spherecal.errors.InsufficientDataError` (exit 3 on the command line) unless
``checks=False``, in which case the reasons become warnings.

=================  ==========================================================================
rule               holds when
=================  ==========================================================================
``not-ellipsoid``  the in-sample residual exceeds 15 % of the field: the readings do not lie on
                   an ellipsoid (their spread is at the level of their noise, as for a still
                   device, or the columns are not one sensor's). MotionCal calls 5 % poor.
``undetermined``   the predicted norm error over the domain of the prediction exceeds 50 % RMS
                   (the parameters are not determined by the readings); or the cross-validated
                   residual exceeds 50 %, or both 2.5 x the in-sample one and the in-sample one + 5
                   points while the predicted error exceeds 5 % (each part of the recording is
                   explained only by itself, and the fit's own uncertainty agrees). A large
                   cross-validated residual alone is a warning: in a session of static poses each
                   block in time is a pose the others never saw, so it measures what one pose is
                   worth, not whether all of them determine the calibration.
``magnitude``      a magnetometer in a physical unit whose raw radius (the field it reads,
                   :math:`F/\det(M)^{1/3}`) lies outside 15-80 uT. The Earth's field is 22-67 uT
                   (WMM2025); the margin allows for gain errors and local anomalies.
                   An accelerometer in g or m/s^2 (or counts with a nominal sensitivity) whose raw
                   radius lies outside 0.5-2 g, or whose offset exceeds 0.5 g (MEMS zero-g offsets
                   are within about 0.15 g; larger means motion in the log or a wrong unit), or
                   whose correction scales some direction by less than 0.8 or more than 1.25 (the
                   singular values of the matrix over the nominal gain: MEMS sensitivities are
                   within a few % of nominal, so a larger correction fits the vehicle's motion,
                   not the sensor).
``mixed``          more than half of the usable readings were set aside as outliers (the screen
                   and the M-estimator together; a streamed fit, whose M-estimator judges only a
                   subsample spread over directions, estimates the share on the uniform random
                   sample of its first pass): the fit describes a minority of the readings, as when
                   two sensors' columns are interleaved; the screen applies the same 50 % rule
                   before the fit.
``changed``        the readings, in the order they were recorded, do not follow one ellipsoid: a
                   persistent change (sessions appended, a remount, a range change), a drift or
                   two switching states was found (:mod:`spherecal.fit.changes`, eq. (3) there);
                   the reason says what moved, by how much, where, and how to fit each part.
``saturated``      more than 20 % of the readings are at a rail of an axis
                   (:mod:`spherecal.fit.rails`): the sensor's range is too small for the field.
=================  ==========================================================================

A ``magnitude`` refusal whose readings fit another unit of the same kind exactly where a unit was
stated (a magnetometer reading 22-67 uT, an accelerometer 0.8-1.25 g in it: gauss taken for uT, g
for m/s^2) is a wrong option, not poor data: :func:`unit_mismatch` names the unit, and
:func:`spherecal.fit` raises :class:`~spherecal.errors.InputError` (exit 2) with it.

Notes that are warnings, not refusals:

* ``model error``: the residual exceeds the short-term noise of consecutive readings by more than
  1 % of the field and more than that noise (:mod:`spherecal.fit.changes`, eq. (2)): the model does
  not explain part of the readings; the predicted errors include it.
* ``saturated`` below its limit and ``repeated`` rows: the readings set aside or counted once.
* ``pre-normalised``: the raw magnitudes are constant to 0.05 % before any correction and the
  offset is within 1 % of the field: the readings have been calibrated or normalised already (a
  ROS ``/imu/mag`` topic, a driver's own calibration); refitting them changes nothing useful.
"""

from __future__ import annotations

import numpy as np

from ..units import ACCELERATION, KIND, MAGNETIC, factor, physical

NOT_ELLIPSOID_PERCENT = 15.0
CV_RATIO, CV_MARGIN_PERCENT, CV_PREDICTED_PERCENT, CV_ALONE_PERCENT = 2.5, 5.0, 5.0, 50.0
PREDICTED_PERCENT = 50.0
MAX_OUTLIER_SHARE = 0.5  # the screen's own limit (spherecal.fit.screen.MIN_KEPT)
MAG_RANGE_UT = (15.0, 80.0)
ACC_RANGE_G = (0.5, 2.0)
ACC_OFFSET_G = 0.5
ACC_GAIN_RANGE = (0.8, 1.25)
EARTH_FIELD_UT = (22.0, 67.0)  # WMM2025, everywhere on the Earth's surface
PRENORMALISED_PERCENT = 0.05
MAX_SATURATED = 0.2  # spherecal.fit.rails.MAX_SATURATED
MODEL_ERROR_PERCENT = 1.0
STEP_KINDS = ("offset", "gain", "offset and gain", "ellipsoid")


def raw_radius(matrix, field) -> float:
    """The radius of the fitted sphere of equal volume in the raw unit: field / det(matrix)^(1/3)."""
    return float(field) / abs(float(np.linalg.det(np.asarray(matrix, dtype=float)))) ** (1.0 / 3.0)


def _in_unit(value: float, units, target: str, nominal_gain=None, calibrated_units=None):
    """``value`` (raw unit) in ``target`` when the raw unit is physical, or counts with a nominal gain."""
    u = physical(units)
    if u is not None and KIND.get(u) == KIND[target]:
        return value * factor(u, target)
    cu = physical(calibrated_units)
    if nominal_gain and cu is not None and KIND.get(cu) == KIND[target]:
        return value * float(nominal_gain) * factor(cu, target)
    return None


def _nominal_gain(units, calibrated_units, nominal_gain):
    """The calibrated-per-raw gain a perfect sensor would need, or None when the units say nothing."""
    u, cu = physical(units), physical(calibrated_units or units)
    if u is not None and cu is not None and KIND.get(u) == KIND.get(cu):
        return factor(u, cu)
    if nominal_gain and cu is not None:
        return float(nominal_gain)
    return None


def outlier_share(q) -> float:
    """Share of the usable readings set aside (the screen's and the M-estimator's): exact in memory;
    for a streamed fit a lower bound (the M-estimator judged only its subsample)."""
    usable = usable_readings(q)
    return q.n_outliers / usable if usable > 0 else 0.0


def usable_readings(q) -> int:
    """Readings that were measurements: not NaN, not a stuck logger's repeats, not at a rail."""
    return q.n_samples - q.n_dropped - q.n_repeated - q.n_saturated


def refusals(*, quality, offset, matrix, field, sensor, units, calibrated_units=None, nominal_gain=None,
             outlier_share: float | None = None) -> list[str]:
    """The reasons (one sentence each, with the figure and the limit) why these numbers are not a calibration;
    ``outlier_share``: the share of the usable readings set aside when the count is not it (a streamed fit's
    estimate on a uniform sample), else :func:`outlier_share` of the quality figures."""
    q = quality
    out = []
    ins, cv = q.residual_rms_percent, q.residual_rms_cv_percent
    if np.isfinite(ins) and ins > NOT_ELLIPSOID_PERCENT:
        out.append(
            f"not-ellipsoid: the readings do not lie on an ellipsoid (residual {ins:.1f} % of the field, limit "
            f"{NOT_ELLIPSOID_PERCENT:g} %): their spread is at the level of their noise (a still device, or one "
            "that barely turned) or the columns are not one sensor's; rotate the device slowly through many "
            "orientations while recording"
        )
    usable = usable_readings(q)
    share = globals()["outlier_share"](q) if outlier_share is None else outlier_share
    if usable > 0 and share > MAX_OUTLIER_SHARE:
        out.append(
            f"mixed: {100 * share:.0f} % of the {usable} usable readings lie far from the fitted ellipsoid (limit "
            f"{100 * MAX_OUTLIER_SHARE:.0f} %): the calibration would describe a minority of them. A recording must be "
            "mostly one sensor's readings: check the columns (two sensors interleaved?), the units and the serial "
            "line (torn lines), and record again if the sensor was glitching"
        )
    pn = q.predicted_norm_error_percent
    cv_high = np.isfinite(cv) and np.isfinite(ins) and cv > CV_RATIO * ins and cv > ins + CV_MARGIN_PERCENT
    if np.isfinite(cv) and (cv > CV_ALONE_PERCENT or (cv_high and np.isfinite(pn) and pn > CV_PREDICTED_PERCENT)):
        out.append(
            f"undetermined: the cross-validated residual ({cv:.1f} %) is far above the in-sample one ({ins:.2f} %), "
            "so each part of the recording is explained only by itself; record every orientation more than once"
        )
    if np.isfinite(pn) and pn > PREDICTED_PERCENT or np.isinf(pn):
        where = "in the plane of the readings" if q.prediction_domain == "plane" else "over the whole sphere"
        out.append(
            f"undetermined: the parameters are not determined by these readings (predicted norm error "
            f"{pn:.3g} % RMS {where}, limit {PREDICTED_PERCENT:g} %); the readings cover only "
            f"{q.coverage_percent:.0f} % of the directions: rotate the device through many more orientations"
            + (f" ({q.advice})" if q.advice else "")
        )
    if q.changes:
        out.append(changed_reason(q))
    if q.n_samples and q.n_saturated > MAX_SATURATED * max(q.n_samples - q.n_dropped, 1):
        out.append(
            f"saturated: {100 * q.n_saturated / max(q.n_samples - q.n_dropped, 1):.0f} % of the readings are at the limit "
            f"of an axis ({rails_text(q.saturated)}; limit {100 * MAX_SATURATED:.0f} %): the sensor's range setting is too "
            "small for this field, or the device sat in a strong field; choose a larger range (a magnetometer's +-8 "
            "gauss, an accelerometer's +-4 g setting) and record again"
        )
    radius = raw_radius(matrix, field)
    if sensor == "magnetometer":
        r_ut = _in_unit(radius, units, "uT", nominal_gain, calibrated_units)
        lo, hi = MAG_RANGE_UT
        if r_ut is not None and not lo <= r_ut <= hi:
            out.append(
                f"magnitude: the readings give a field of {r_ut:.3g} uT, outside {lo:g}-{hi:g} uT (the Earth's field "
                "is 22-67 uT): the unit is wrong (gauss read as uT?), the readings are scaled or normalised, the "
                "device was next to a magnet, or it did not move"
            )
    elif sensor == "accelerometer":
        r_g = _in_unit(radius, units, "g", nominal_gain, calibrated_units)
        lo, hi = ACC_RANGE_G
        if r_g is not None and not lo <= r_g <= hi:
            out.append(
                f"magnitude: the readings give a gravity of {r_g:.3g} g, outside {lo:g}-{hi:g} g: the unit or the "
                "sensitivity is wrong, or the accelerometer barely turned"
            )
        o_g = _in_unit(float(np.linalg.norm(offset)), units, "g", nominal_gain, calibrated_units)
        gain = _nominal_gain(units, calibrated_units, nominal_gain)
        if gain is not None:
            sv = np.linalg.svd(np.asarray(matrix, dtype=float), compute_uv=False) / gain
            lo, hi = ACC_GAIN_RANGE
            if sv.min() < lo or sv.max() > hi:
                out.append(
                    f"magnitude: the correction scales some direction by {sv.min():.3g}..{sv.max():.3g} of the nominal "
                    f"gain, outside {lo:g}-{hi:g} (MEMS accelerometer sensitivities are within a few % of nominal): "
                    "the readings hold the vehicle's accelerations rather than still poses or slow turns, or they "
                    "cover too few orientations"
                )
        if o_g is not None and o_g > ACC_OFFSET_G:
            out.append(
                f"magnitude: the offset is {o_g:.3g} g, above {ACC_OFFSET_G:g} g (MEMS zero-g offsets are within about "
                "0.15 g): the log holds the vehicle's accelerations rather than still poses or slow turns, the "
                "unit is wrong, or the readings are not raw"
            )
    return out


def rails_text(saturated) -> str:
    """'X at 2047 (270 readings), Z at -4096 (12 readings)'."""
    return ", ".join(f"{r['axis']} at {r['value']:.6g} ({r['count']} readings)" for r in saturated)


def changed_reason(q) -> str:
    """The ``changed`` refusal: what moved, by how much, where, and what to do."""
    ch = q.changes
    told = "; ".join(c.describe() for c in ch[:3]) + (f"; and {len(ch) - 3} more" if len(ch) > 3 else "")
    kinds = {c.kind for c in ch}
    todo = []
    if kinds & set(STEP_KINDS):
        parts = ", ".join(f"{a}:{b}" for a, b, *_ in q.segments[:4]) + (", ..." if len(q.segments) > 4 else "")
        if q.basis.startswith("streamed"):  # a streamed fit's parts: by reading numbers
            todo.append(f"fit each part on its own (spherecal fit --range START:END, one of {parts})")
        else:
            todo.append("fit each part on its own (spherecal fit --segments auto fits every stationary part; "
                        f"--range START:END one of them: {parts})")
        if any(c.kind != "offset" and np.isfinite(c.gain_percent) and abs(c.gain_percent) >= 5 for c in ch):
            todo.append("a gain that jumps is a range or gain setting changed during the recording: keep one setting")
    if "drift" in kinds:
        todo.append("let the sensor warm up before recording, or record faster; a logged temperature or current "
                    "explains a drift (--covariates temperature)")
    if "switching" in kinds:
        todo.append("switch off what switches near the sensor (a motor, heater or relay) while recording, or give "
                    "its current (--covariates current); --segments auto fits each state on its own readings")
    if "states" in kinds:
        todo.append("the readings are in no time order, so the two states cannot be told apart in time: fit each "
                    "session's readings on their own (or keep the recording in the order it was made)")
    return (f"changed: the sensor's calibration changed during the recording, so one ellipsoid does not describe "
            f"it: {told}. What to do: " + "; or ".join(todo))


def unit_mismatch(*, matrix, field, sensor, units) -> str | None:
    """The physical unit in which readings stated in ``units`` would read a plausible field, when
    they do not in ``units`` (gauss stated as uT, g as m/s^2), or None."""
    u = physical(units)
    if u is None:
        return None
    radius = raw_radius(matrix, field)
    if sensor == "magnetometer" and KIND.get(u) == "magnetic":
        candidates, target, (lo, hi) = MAGNETIC, "uT", EARTH_FIELD_UT
        stated_ok = MAG_RANGE_UT[0] <= radius * factor(u, target) <= MAG_RANGE_UT[1]
    elif sensor == "accelerometer" and KIND.get(u) == "acceleration":
        candidates, target, (lo, hi) = ACCELERATION, "g", ACC_GAIN_RANGE
        stated_ok = ACC_RANGE_G[0] <= radius * factor(u, target) <= ACC_RANGE_G[1]
    else:
        return None
    if stated_ok:
        return None
    fits = [c for c in candidates if c != u and lo <= radius * factor(c, target) <= hi]
    return fits[0] if len(fits) == 1 else None


def notes(*, quality, offset, field) -> list[str]:
    """Warnings that do not refuse the calibration."""
    q = quality
    out = []
    me, sn = q.model_error_percent, q.short_term_noise_percent
    if np.isfinite(me) and np.isfinite(sn) and me > max(MODEL_ERROR_PERCENT, sn):
        out.append(
            f"the residual ({q.residual_rms_percent:.3g} %) is {q.residual_rms_percent / max(sn, 1e-12):.1f} x the noise of "
            f"consecutive readings ({sn:.3g} %): {me:.3g} % of the field is not noise but something the calibration does "
            "not describe (a field that varies along the path, motion, or a sensor that changed during the "
            "recording); the predicted errors include it"
        )
    if q.n_saturated and q.n_saturated <= MAX_SATURATED * max(q.n_samples - q.n_dropped, 1):
        out.append(
            f"{q.n_saturated} readings at the limit of an axis ({rails_text(q.saturated)}) were set aside: the sensor "
            "saturated; a larger range setting keeps them"
        )
    if q.n_repeated:
        out.append(
            f"{q.n_repeated} rows repeated the reading before them far beyond the sensor's own rate (a logger that "
            "kept writing its last value while the sensor was not read): each such run counts as one reading"
        )
    pre = prenormalised(q, offset, field)
    if pre:
        out.append(pre)
    return out


def prenormalised(q, offset, field) -> str | None:
    """The readings already have a constant magnitude around zero (calibrated or normalised
    before): what to record instead, or None. Said as a warning, and with a refusal's reasons."""
    before = q.residual_before_percent
    if np.isfinite(before) and before < PRENORMALISED_PERCENT and np.linalg.norm(offset) < 0.01 * field:
        return (f"the readings already have a constant magnitude (to {before:.3g} %) around zero: they look calibrated "
                "or normalised already (e.g. a ROS /imu/mag topic or a driver that applies its own calibration), so "
                "this fit can only confirm it; record the sensor's raw readings (the driver's raw topic, or with its "
                "calibration disabled) to calibrate it")
    return None
