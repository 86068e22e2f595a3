"""Readable text summary of a calibration, for the terminal."""

from __future__ import annotations

import numpy as np

from ..calibration import CONVENTION, Calibration
from ..quality import GOOD


def number(v, digits: int = 6) -> str:
    """``v`` with ``digits`` significant digits, or "n/a" when it is missing or not finite."""
    return f"{v:.{digits}g}" if v is not None and np.isfinite(v) else "n/a"


def _vec(v, digits=6):
    return "[" + ", ".join(f"{x:.{digits}g}" for x in v) + "]"


def time_lines(q) -> list[str]:
    """The noise, model error and changes along the recording (:mod:`spherecal.fit.changes`)."""
    sn, me = q.short_term_noise_percent, q.model_error_percent
    if q.readings_ordered is None and not q.changes:
        return []
    if sn is not None and np.isfinite(sn):
        noise = f"  noise       {number(sn, 3)} % of the field from consecutive readings"
        if me is not None and np.isfinite(me) and me > 0:
            noise += f"; model error {number(me, 3)} % (what the noise does not explain; in the predicted errors)"
        out = [noise]
    else:
        out = ["  noise       not measured: the readings are not a trajectory in time order"]
    if q.changes:
        out += [f"  changed     {c.describe()}" for c in q.changes]
    elif q.readings_ordered:
        out.append("  changes     none found along the recording")
    return out


def summary(cal: Calibration, source: str | None = None) -> str:
    """A multi-line summary: result, quality figures with thresholds, warnings."""
    q = cal.quality
    u = cal.units or "raw units"
    cu = cal.calibrated_units or cal.units or "raw units"
    lines = []
    title = f"spherecal calibration ({cal.sensor or 'sensor'}, model {cal.model}, method {cal.method})"
    lines.append(title)
    if source:
        lines.append(f"  input       {source}")
    lines.append(f"  convention  {CONVENTION}")
    lines.append(f"  offset      {_vec(cal.offset)} {u}")
    rows = [("  matrix      " if i == 0 else "              ") + _vec(r) for i, r in enumerate(cal.matrix)]
    lines += rows
    lines.append(f"  field       {number(cal.field)} {cu}")
    md = cal.metadata or {}
    fm = md.get("field_model")
    if fm:
        lines.append(f"  field model {fm['model']} at {fm['latitude']:.4f}, {fm['longitude']:.4f}, {fm['altitude_m']:.0f} m "
                     f"on {fm['date']}: intensity {fm['intensity_nT'] / 1000:.3f} uT, inclination "
                     f"{fm['inclination_deg']:.2f} deg, declination {fm['declination_deg']:+.2f} deg")
    acc = md.get("accelerometer")
    if acc:
        gd = acc.get("gravity", {})
        lines.append(f"  gravity     {gd.get('value_m_s2', float('nan')):.6f} m/s^2 ({gd.get('model', '')})")
        if acc.get("gyro_bias"):
            lines.append(f"  gyro bias   {_vec(acc['gyro_bias'], 4)} (mean over the still intervals, gyroscope units)")
        if acc.get("fs_assumed"):
            lines.append(f"  note        sampling rate unknown: {acc['fs_assumed']:g} Hz assumed for the still detector (--fs)")
    if cal.offset_terms:
        shares = ((md.get("covariates") or {}).get("terms")) or {}
        for name, k in cal.offset_terms.items():
            sh = shares.get(name) or {}
            extra = ""
            if sh:
                extra = (f"; |field| spread {number(sh['field_spread_without_percent'], 3)} % without it, "
                         f"{number(sh['field_spread_percent'], 3)} % with")
            lines.append(f"  offset/unit {_vec(k, 4)} {u} per unit of {name!r}{extra}")
        lines.append("              (offset above is at zero of every covariate)")
    if cal.gyro_bias is not None:
        gm = (md.get("fit") or {}).get("gyro") or {}
        unit = (md.get("gyroscope") or {}).get("units", "gyroscope units")
        lines.append(f"  gyro bias   {_vec(cal.gyro_bias, 4)} {unit} (gyro-aided fit)")
        if cal.mag_to_gyro is not None:
            rows = [("  mag->gyro   " if i == 0 else "              ") + _vec(r, 4) for i, r in enumerate(cal.mag_to_gyro)]
            lines += rows
            if np.linalg.det(cal.mag_to_gyro) < 0:
                lines.append("              (a mirror: the gyroscope's sign convention is left-handed)")
        if gm.get("chosen") == "plain":
            lines.append("  gyro-aided  not used: " + str(gm.get("reason", "")))
    al = md.get("alignment")
    if al:
        lines.append(f"  alignment   rotated {al['angle_deg']:.3f} deg into the accelerometer frame; dip "
                     f"{al['dip_deg']:.3f} +- {al['dip_std_deg']:.3f} deg")
    if q is None:
        return "\n".join(lines)
    if q.offset_std and np.all(np.isfinite(q.offset_std)):
        lines.append(f"  offset std  {_vec(q.offset_std, 3)} {u}")
    lines.append("")
    lines.append(f"  samples     {q.n_samples} read, {q.n_outliers} set aside as outliers"
                 + (f", {q.n_dropped} with NaN ignored" if q.n_dropped else "") + f" ({q.basis})")
    lines.append(f"  residual    {number(q.residual_before_percent, 3)} % before -> "
                 f"{number(q.residual_rms_percent, 3)} % after (RMS of |calibrated| - field), "
                 f"{number(q.residual_rms_cv_percent, 3)} % cross-validated")
    lines += time_lines(q)
    lines.append(f"  coverage    {q.coverage_percent:.0f} % of 100 equal-area cells")
    planar = getattr(q, "prediction_domain", "sphere") == "plane"
    where = "in the plane of the readings" if planar else "over the whole sphere"
    lines.append(f"  predicted   norm error {where} "
                 f"{number(q.predicted_norm_error_percent, 2)} % RMS (max {number(q.predicted_norm_error_max_percent, 2)} %), "
                 f"direction {number(q.predicted_direction_error_deg, 2)} deg"
                 + (f", heading {number(q.predicted_heading_error_deg, 2)} deg" if cal.sensor != "accelerometer" else "")
                 + ("; outside it: undetermined (planar cloud)" if planar else ""))
    figs = []
    for key, label in (("gaps_percent", "gaps"), ("variance_percent", "variance"),
                       ("wobble_percent", "wobble"), ("fit_error_percent", "fit error")):
        v = getattr(q, key)
        ok = "ok" if v is not None and np.isfinite(v) and v < GOOD[key] else "HIGH"
        figs.append(f"{label} {number(v, 3)} % (<{GOOD[key]:g} {ok})")
    lines.append("  motioncal   " + ", ".join(figs))
    if q.model_scores:
        scores = ", ".join(f"{k} {v:.1f}" for k, v in q.model_scores.items())
        lines.append(f"  models      BIC {scores} (lowest wins)")
    for h in q.held:
        lines.append(f"  held        {h}")
    if q.warnings:
        lines.append("")
        lines.append("warnings:")
        for w in q.warnings:
            lines.append(f"  - {w}")
    else:
        lines.append("")
        lines.append("no warnings: the calibration is well determined by these readings")
    return "\n".join(lines)


def vehicle_lines(v: dict) -> list[str]:
    """The comparison with the vehicle's current calibration (``metadata["vehicle"]`` of a fit of a
    flight log) as text lines."""
    c = v["comparison"]

    def pct(x):
        return "n/a" if x is None else f"{x:.2f} %"

    def deg(x):
        return "n/a" if x is None else f"{x:.2f} deg"

    lines = [f"vehicle's current calibration ({v['autopilot']}, parameter slot {v['slot']}) beside the new one",
             f"  |field| variation  current {pct(c['vehicle_variation_inliers_percent'])} (all readings "
             f"{pct(c['vehicle_variation_percent'])}); new {pct(c['new_variation_percent'])} in-sample, "
             f"{pct(c['new_variation_cv_percent'])} cross-validated"]
    if c["heading_rms_deg"] is not None:
        lines.append(f"  heading change     {deg(c['heading_rms_deg'])} RMS, {deg(c['heading_p95_deg'])} 95th percentile, "
                     f"{deg(c['heading_max_deg'])} max, mean {c['heading_mean_deg']:+.2f} deg "
                     f"(new - current, tilt from the {c['tilt']})")
    lines.append(f"  verdict            {c['summary']}")
    return lines
