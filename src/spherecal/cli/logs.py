"""``spherecal fit LOG``: a flight or robot log, its raw readings, the vehicle's current calibration
beside the new one, the mounting orientation, and every compass at once (``--all-instances``).

The estimator and the analyses see arrays only (:mod:`spherecal.sensors.compass`,
:mod:`spherecal.sensors.orientation`); this module reads the log once, calls them, and prints.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from .. import io, rotations
from ..errors import InputError, InsufficientDataError, SpherecalError
from ..io.logs.common import interp
from . import common

MOVED_FRACTION = 0.02  # a compass whose readings span less than this share of their magnitude never turned


def add_fit_options(p) -> None:
    g = p.add_argument_group("flight and robot logs")
    g.add_argument("--all-instances", action="store_true",
                   help="calibrate every compass of the log and report how they agree, which to prefer and which to "
                        "disable")
    g.add_argument("--no-orientation", dest="orientation", action="store_false",
                   help="skip the mounting orientation estimate (magnetometer against the log's gyroscope)")
    g.add_argument("--force", action="store_true",
                   help="write autopilot parameters (.param, .params) even when the comparison with the vehicle's "
                        "current calibration says to keep it, or the autopilot's own calibrator or pre-arm checks "
                        "would refuse them (the file says which)")
    g.add_argument("--gyro-aided", action="store_true",
                   help="magnetometer: gyro-aided fit with the log's gyroscope (the IMU of the same instance, else the "
                        "first; spherecal.fit.gyro); with --covariates current and/or throttle, the log's CURR/BAT and "
                        "CTUN/RCOU")


def is_log(args) -> bool:
    if getattr(args, "all_instances", False):
        return True
    try:
        fmt = args.format or io.detect_format(args.file)
    except InputError:
        return False
    return fmt in io.LOG_FORMATS


def _static_flag(v):
    return {"auto": "auto", "yes": True, "no": False}[v]


def check_moved(series, label=None) -> None:
    """A compass (or accelerometer) that never turned cannot be calibrated: say so plainly."""
    x = np.asarray(series.xyz, dtype=float)
    x = x[np.all(np.isfinite(x), axis=1)]
    if len(x) < 2:
        raise InsufficientDataError(f"{label or series.label}: fewer than two readings")
    span = float(np.max(np.ptp(x, axis=0)))
    size = float(np.median(np.linalg.norm(x, axis=1)))
    if size > 0 and span < MOVED_FRACTION * size:
        raise InsufficientDataError(
            f"{label or series.label} never moved: over {len(x)} readings each axis varies by at most {span:.3g} "
            f"{series.units} ({100 * span / size:.2f} % of the field); a calibration needs the {series.sensor} "
            "turned through many orientations: record the vehicle being rotated (or flown with turns, climbs and "
            "rolls)")


def fit_series(args, series, contents):
    """Fit one series with the command's options; the calibration records the log and the vehicle."""
    from .. import axes as axes_mod
    from ..sensors import fit_accelerometer, fit_magnetometer
    from ..units import canonical

    canonical(args.units)
    check_moved(series)
    xyz = series.for_fit()
    common.check_readings(xyz, f"{args.file} [{series.label}]")
    if args.axes:
        xyz = axes_mod.remap(xyz, args.axes)
    units = args.units or series.units
    meta = {"source": {"path": str(args.file), "name": Path(args.file).name, "format": contents.format,
                       "sha256": io.sha256(args.file), "rows": int(len(xyz)), "message": series.source,
                       "instance": int(series.instance)},
            "log": _log_record(series, contents, args.file)}
    kw = dict(model=args.model, method=args.method, prior=args.prior, checks=args.checks, metadata=meta,
              time=series.time)
    if series.sensor == "accelerometer":
        motion = _motion_for(contents, series.instance)
        rate = series.metadata.get("rate") or _rate(series.time)
        cal = fit_accelerometer(xyz, units=units, lsb_per_g=args.lsb_per_g, gravity=args.gravity, location=args.location,
                                static=_static_flag(args.static), fs=args.fs or rate,
                                gyro=(interp(motion.time, motion.gyro, series.time) if motion is not None else None),
                                init_time=args.init_time, **kw)
    elif getattr(args, "gyro_aided", False) or getattr(args, "covariates", None):
        cal = _fit_log_extended(args, series, contents, xyz, units, kw)
    else:
        cal = fit_magnetometer(xyz, units=units, location=args.location, date=args.date, field=args.field, **kw)
    return axes_mod.fold(cal, args.axes)


LOG_COVARIATES = ("current", "throttle")


def calibrated(cal, series, contents) -> np.ndarray:
    """The series calibrated by ``cal``, with the offset that moves with the log's current / throttle
    when the calibration has one."""
    cov = log_covariates(contents, list(cal.offset_terms), series.time, contents.path) if cal.offset_terms else None
    return cal.apply(series.for_fit(), covariates=cov)


def log_covariates(contents, names, times, path) -> dict:
    """The log's current and / or throttle at ``times`` (``--covariates current,throttle``)."""
    cov = {}
    for name in names:
        if name not in LOG_COVARIATES:
            raise InputError(f"--covariates: a log offers {' and '.join(LOG_COVARIATES)}, found {name!r}")
        series_c = getattr(contents, name)
        if series_c is None:
            raise InputError(f"--covariates: {path} holds no {name} (ArduPilot CURR/BAT for current, CTUN/RCOU for "
                             "throttle; PX4 battery_status)")
        cov[name] = interp(series_c[0], series_c[1], times)
    return cov


def _fit_log_extended(args, series, contents, xyz, units, kw):
    """``--gyro-aided`` and / or ``--covariates current,throttle`` on a log's magnetometer."""
    from ..fit.covariates import fit_covariates
    from ..fit.gyro import fit_gyro
    from ..fit.options import FitOptions

    names = [n.strip() for n in (getattr(args, "covariates", None) or "").split(",") if n.strip()]
    cov = log_covariates(contents, names, series.time, args.file)
    opts = FitOptions(model=kw["model"], method=kw["method"], prior=kw["prior"], checks=kw["checks"],
                      sensor="magnetometer", units=units, field=args.field)
    if getattr(args, "gyro_aided", False):
        motion = _motion_for(contents, series.instance)
        if motion is None:
            raise InputError(f"--gyro-aided: {args.file} holds no gyroscope spherecal reads (ArduPilot IMU)")
        meta = {**kw["metadata"], "gyroscope": {"source": motion.source, "frame": motion.frame, "units": "rad/s"}}
        return fit_gyro(xyz, motion.gyro, series.time, opts, gyro_time=motion.time, covariates=cov or None,
                        metadata=meta)
    return fit_covariates(xyz, cov, opts, metadata=kw["metadata"], time=series.time)


def _rate(t):
    from ..io.logs.common import rate_and_duration

    return rate_and_duration(t)[0]


def _log_record(series, contents, path) -> dict:
    rec = {"format": contents.format, "name": Path(path).name, "autopilot": contents.autopilot,
           "firmware": contents.firmware, "source": series.source, "instance": int(series.instance),
           "sensor": series.sensor, "logged": series.logged, "raw_from": series.how, "frame": series.frame}
    if series.device_id is not None:
        rec["device_id"] = int(series.device_id)
    return rec


def _motion_for(contents, instance=0):
    if not contents.motion:
        return None
    for m in contents.motion:
        if m.instance == instance:
            return m
    return contents.motion[0]


def _down(contents, times):
    """(down direction in the vehicle frame at ``times``, how) or (None, 'none')."""
    if contents.attitude is not None:
        t, roll, pitch, _ = contents.attitude
        ok = np.isfinite(roll) & np.isfinite(pitch)
        if ok.sum() > 2:
            from ..sensors.compass import down_from_attitude

            return down_from_attitude(np.interp(times, t[ok], roll[ok]), np.interp(times, t[ok], pitch[ok])), "attitude"
    m = _motion_for(contents)
    if m is not None and m.accel is not None:
        a = interp(m.time, m.accel, times)
        return -a / np.linalg.norm(a, axis=1, keepdims=True), "accelerometer"
    return None, "none"


def vehicle_comparison(series, cal, contents):
    """The vehicle's current calibration beside the new one (metadata dict), or None."""
    from ..sensors.compass import compare

    vc = series.vehicle
    if vc is None:
        return None
    raw = np.asarray(series.xyz, float)
    ofs, mat = vc.current()
    # the vehicle's current calibration on every reading (the values at the end of the log)
    cur = (raw - ofs) @ mat.T + vc.added
    new = calibrated(cal, series, contents)
    R = vc.rotation
    cur_v, new_v = cur @ R.T, new @ R.T
    q = cal.quality
    mask = np.ones(len(raw), bool)
    if q is not None and getattr(q, "outliers", None):
        idx = np.asarray(q.outliers, dtype=int)
        mask[idx[(idx >= 0) & (idx < len(mask))]] = False
    down, tilt = (None, "none")
    if series.sensor == "magnetometer":
        down, tilt = _down(contents, series.time)
    cv = getattr(q, "residual_rms_cv_percent", float("nan")) if q is not None else float("nan")
    if cal.offset_terms:  # the quality's cross-validated figure is the plain fit's: take the held-out one of this model
        held = ((cal.metadata.get("covariates") or {}).get("heldout") or {}).get("covariates_rms_percent")
        cv = float(held) if held is not None else float("nan")
    cmp = compare(cur_v, new_v, inliers=mask, new_cv_percent=cv,
                  down=down, tilt=tilt,
                  predicted_error_percent=(getattr(q, "predicted_norm_error_percent", float("nan"))
                                           if q is not None and getattr(q, "prediction_domain", "sphere") != "plane"
                                           else float("inf")))
    return {"autopilot": vc.autopilot, "slot": int(vc.slot), "parameters": {k: float(v) for k, v in vc.parameters.items()},
            "formula": vc.formula, "source_file": vc.source_file,
            "current_calibration": {"offset": [float(v) for v in ofs], "matrix": np.asarray(mat).tolist(),
                                    "units": series.units},
            "compensation_kept": bool(series.compensation is not None), "orientation": vc.orientation,
            "motor_after_matrix": series.metadata.get("motor_after_matrix"), "firmware": contents.firmware,
            "firmware_version": _version(contents), "limits": _limits(contents),
            "external": vc.external, "comparison": cmp.to_dict()}


LIMIT_PARAMETERS = {"ardupilot": ("COMPASS_OFFS_MAX", "COMPASS_CAL_FIT"), "px4": ()}


def _limits(contents) -> dict:
    """The vehicle's own values of the parameters that set its acceptance limits (None: not in the log)."""
    out = {}
    for name in LIMIT_PARAMETERS.get(contents.autopilot, ()):
        v = contents.parameters.get(name)
        out[name] = float(v) if v is not None and np.isfinite(v) else None
    return out


def _version(contents):
    from ..io.logs.ardupilot import parse_version

    v = parse_version(contents.firmware) if contents.autopilot == "ardupilot" else None
    return list(v) if v else None


def not_better(vehicle: dict | None) -> str | None:
    """Why the new calibration must not replace the vehicle's (None when it may): it holds |field|
    clearly less steady, cross-validated, than the vehicle's current one (by a quarter and 0.25 points),
    or neither holds it (interference)."""
    if vehicle is None:
        return None
    c = vehicle["comparison"]
    verdict = c.get("verdict")
    new = c.get("new_variation_cv_percent")
    new = c.get("new_variation_percent") if new is None else new  # no cross-validated figure: the in-sample one
    cur = c.get("vehicle_variation_inliers_percent")
    worse = new is not None and cur is not None and new > 1.25 * cur + 0.25  # clearly worse, not a tie
    if verdict == "neither" or worse:
        return f"the new calibration holds |field| no steadier than the vehicle's current one ({verdict}: {c.get('summary')})"
    return None


KEEP_VERDICTS = ("fine", "this-flight-only")  # the comparison's verdicts that say: keep the vehicle's calibration
PARAMETER_FORMATS = ("ardupilot", "px4")


def keep_current(vehicle: dict | None, fmt: str | None = None, neither: bool = False) -> str | None:
    """The comparison's advice to keep the vehicle's current calibration (its summary), or None; with
    ``fmt``, only for parameters of the vehicle's own autopilot (an export to another one replaces
    nothing on this vehicle); ``neither``: the verdict that neither calibration holds the field counts
    too (``export``, where no ``--no-checks`` refusal came first)."""
    if not isinstance(vehicle, dict) or (fmt is not None and vehicle.get("autopilot") != fmt):
        return None
    c = vehicle.get("comparison") if isinstance(vehicle.get("comparison"), dict) else {}
    verdicts = KEEP_VERDICTS + (("neither",) if neither else ())
    return str(c.get("summary")) if c.get("verdict") in verdicts else None


def calibrate_series(args, series, contents):
    """One series fitted (:func:`fit_series`) with the comparison with the vehicle's current
    calibration and the mounting orientation in its metadata (``vehicle``, ``orientation``)."""
    cal = fit_series(args, series, contents)
    extra = {}
    v = vehicle_comparison(series, cal, contents)
    if v is not None:
        extra["vehicle"] = v
    if series.sensor == "magnetometer" and getattr(args, "orientation", True):
        o = orientation_report(series, cal, contents)
        if o is not None:
            extra["orientation"] = o
    return cal.replace(metadata={**cal.metadata, **extra}) if extra else cal


def log_calibration(args):
    """(the series, its calibration) of ``args.file`` as ``spherecal fit`` makes it for a log
    (``report`` and ``plot`` of a log use it, so that they show the vehicle comparison)."""
    contents = io.load_log(args.file, format=getattr(args, "format", None), params=getattr(args, "params", None))
    series = contents.select(args.sensor, getattr(args, "instance", None), getattr(args, "topic", None))
    return series, calibrate_series(args, series, contents)


def orientation_report(series, cal, contents):
    """The mounting orientation (metadata dict) or a dict with the reason it is undetermined."""
    from ..export.autopilot import orientation_advice
    from ..io.logs.ardupilot import parse_version
    from ..sensors.orientation import estimate

    motion = _motion_for(contents)
    if motion is None:
        return None
    h = calibrated(cal, series, contents)
    try:
        o = estimate(series.time, h, motion.time, motion.gyro, motion.accel)
    except InsufficientDataError as exc:
        return {"undetermined": str(exc), "imu": motion.source}
    out = o.to_dict()
    out["imu"] = motion.source
    vc = series.vehicle
    lines = [f"the {series.label} frame is {o.angle_deg:.2f} deg from the {motion.source} frame "
             f"(+- {o.std_deg:.2f} deg; {o.pairs} reading pairs, {o.method}; residual {o.residual_deg:.2f} deg RMS; "
             f"its readings were taken {abs(o.time_offset_s) * 1000:.0f} ms "
             f"{'after' if o.time_offset_s >= 0 else 'before'} their time stamps)"]
    und = o.undetermined_axes()
    if und:
        lines.append(f"the rotation about the IMU {', '.join(und)} ax{'es' if len(und) > 1 else 'is'} is undetermined "
                     f"(+- {max(o.std_axes_deg):.1f} deg): the vehicle turned too little about the other axes; roll, "
                     "pitch and yaw it while logging")
    params = {}
    if contents.autopilot in ("ardupilot", "px4") and vc is not None:
        if contents.autopilot == "ardupilot":
            from ..io.logs.ardupilot import board_rotation, compass_rotation

            if vc.external:
                Rc, why = compass_rotation(contents.parameters, vc.slot, series.time[-1:])
            else:
                Rc, why = board_rotation(contents.parameters, series.time[-1:])
            R_sensor = o.rotation @ (Rc[-1] if Rc is not None else np.eye(3))
        else:
            R_sensor = o.rotation  # sensor_mag frame -> the vehicle frame of sensor_combined
        version = parse_version(contents.firmware) if contents.autopilot == "ardupilot" else None
        params, adv = orientation_advice(contents.autopilot, R_sensor, slot=vc.slot, external=vc.external,
                                         current=vc.orientation, version=version,
                                         std_deg=o.std_deg if not und else float("inf"))
        if und:
            adv = [a + " (undetermined about some axes: do not change the setting on this evidence)" for a in adv]
            params = {}
        lines += adv
        out["sensor_rotation"] = np.asarray(R_sensor).tolist()
    else:
        best = min(rotations.axis_permutations(), key=lambda P: rotations.angle_between(P, o.rotation))
        res = rotations.angle_between(best, o.rotation)
        r, p, y = rotations.euler_angles(o.rotation)
        lines.append(f"as Euler angles roll {r:.1f}, pitch {p:.1f}, yaw {y:.1f} deg; nearest axis remap "
                     f"--axes {rotations.axes_text(best)} at {res:.1f} deg")
    out["advice"] = lines
    out["parameters"] = params
    return out


def _write_exports(cal_list, outputs, stderr_lines, limits="refuse"):
    from ..export import export, format_for
    from ..export.autopilot import parameter_changes

    texts = []
    for out in outputs or []:
        fmt = format_for(out)
        if len(cal_list) > 1 and fmt not in ("ardupilot", "px4") and "{instance}" not in out:
            raise InputError(f"-o {out}: --all-instances writes one file per compass for {fmt}: put {{instance}} in the "
                             "name (e.g. cal-{instance}.json), or write a .param / .params file that holds them all")
        if len(cal_list) > 1 and fmt in ("ardupilot", "px4"):
            parts, warns, changes = [], [], []
            for c in cal_list:
                t, w = export(c, fmt, limits=limits)
                parts.append(t)
                warns += w
                changes += parameter_changes(c, t, fmt)
            texts.append((out, fmt, "".join(parts), warns, changes))
        else:
            for c in cal_list:
                path = out.replace("{instance}", str((c.metadata.get("log") or {}).get("instance", 0)))
                t, w = export(c, fmt, limits=limits)
                texts.append((path, fmt, t, w, parameter_changes(c, t, fmt) if fmt in ("ardupilot", "px4") else []))
    common.write_outputs([(path, text) for path, _fmt, text, _w, _c in texts])  # all or none
    for path, fmt, _text, warns, changes in texts:
        stderr_lines.append(f"wrote {path} ({fmt})" + "".join(f"\n  warning: {w}" for w in warns))
        stderr_lines += [f"  {change_text(n, old, new)}" for n, old, new in changes]


def change_text(name: str, old: float | None, new: float) -> str:
    """One line of an export's parameter change (old -> new, or new)."""
    if old is None:
        return f"{name}: new value {new:.6g} (the vehicle's is not in the log)"
    return f"{name}: {old:.6g} -> {new:.6g} (change {new - old:+.6g})"


def cmd_fit_log(args) -> int:
    from ..export import format_for
    from ..report.text import summary, vehicle_lines

    common.check_outputs(*[(o.replace("{instance}", "0"), "-o", format_for) for o in args.output or []],
                         inputs=[args.file])
    contents = io.load_log(args.file, format=args.format, params=getattr(args, "params", None))
    for n in contents.notes:
        common.note(n)
    if args.all_instances:
        return _all_instances(args, contents)
    series = contents.select(args.sensor, args.instance, args.topic)
    rec = io.recording_of(series, args.file, contents.format, contents, args.instance)
    for n in rec.notes[len(contents.notes):]:
        common.note(n)
    cal = calibrate_series(args, series, contents)
    v = cal.metadata.get("vehicle")
    extra = {k: cal.metadata[k] for k in ("vehicle", "orientation") if k in cal.metadata}
    why = not_better(v) if args.output and getattr(args, "checks", True) else None
    if why:
        raise InsufficientDataError(f"{args.file}: {why}; nothing written. Keep the current calibration, or write the "
                                    "new one anyway with --no-checks")
    params_out = [o for o in args.output or [] if keep_current(v, format_for(o))]
    keep = keep_current(v)
    if keep and params_out and not getattr(args, "force", False):
        raise InsufficientDataError(f"{args.file}: the comparison with the vehicle's current calibration says to keep "
                                    f"it ({keep}); {', '.join(params_out)} not written, nor any other output. Keep the "
                                    "vehicle's parameters, or write the new ones anyway with --force",
                                    reasons=("keep",))
    notes = []
    _write_exports([cal], args.output, notes, common.export_limits(args))
    if args.json:
        print(json.dumps(cal.to_dict(), allow_nan=False))
        for n in notes:
            print(n, file=sys.stderr)
        return 0
    print(summary(cal, source=f"{args.file} [{series.label}]"))
    print(f"\nraw readings: {series.how}")
    if "vehicle" in extra:
        print()
        print("\n".join(vehicle_lines(extra["vehicle"])))
    if "orientation" in extra:
        o = extra["orientation"]
        print("\nmounting orientation (magnetometer against the log's gyroscope and accelerometer)")
        if "undetermined" in o:
            print(f"  not determined: {o['undetermined']}")
        else:
            for ln in o["advice"]:
                print(f"  {ln}")
    if notes:
        print("\n" + "\n".join(notes))
    return 0


def _all_instances(args, contents) -> int:
    from ..report.text import summary, vehicle_lines
    from ..sensors.compass import agreement

    if args.sensor == "accelerometer":
        raise InputError("--all-instances compares the compasses of a log; drop --sensor accelerometer")
    keys = contents.keys("magnetometer")
    if not keys:
        raise InputError(f"{args.file}: no magnetometer readings in this log ({contents.listing()})")
    cals, reports, fields, times, kinds = [], [], {}, None, {}
    from ..export import format_for

    params_out = [o for o in args.output or [] if format_for(o) in PARAMETER_FORMATS]  # held back below per compass
    for key in keys:
        inst = key[1]
        label = f"compass {inst}"
        if key in contents.refused:
            reports.append({"instance": inst, "label": label, "error": contents.refused[key], "exit": 2})
            continue
        s = contents.series[key]
        label = f"compass {inst} ({s.source})"
        entry = {"instance": inst, "label": label, "source": s.source, "device_id": s.device_id}
        cal = None
        try:
            cal = calibrate_series(args, s, contents)
            v = cal.metadata.get("vehicle")
            why = not_better(v) if getattr(args, "checks", True) else None
            keep = next((keep_current(v, format_for(o)) for o in params_out if keep_current(v, format_for(o))), None)
            if why:
                entry["not_written"] = why
            elif keep and params_out and not getattr(args, "force", False):
                entry["not_written"] = (f"the comparison with the vehicle's current calibration says to keep it ({keep}): "
                                        "--force writes it")
            else:
                cals.append(cal)
            entry["calibration"] = cal
        except SpherecalError as exc:
            entry["error"] = str(exc)
            entry["exit"] = exc.exit_code
        reports.append(entry)
        # the calibrated vectors in the vehicle frame: the new calibration, else the vehicle's own
        R = s.vehicle.rotation if s.vehicle is not None else np.eye(3)
        if cal is not None:
            h = calibrated(cal, s, contents) @ R.T
            kinds[label] = "new"
        elif s.vehicle is not None:
            ofs, mat = s.vehicle.current()
            h = ((np.asarray(s.xyz) - ofs) @ mat.T + s.vehicle.added) @ R.T
            kinds[label] = "current"
        else:
            continue
        if times is None:
            times = s.time
        fields[label] = interp(s.time, h, times)
    agree = None
    if len(fields) >= 2:
        cur = interp(contents.current[0], contents.current[1], times) if contents.current is not None else None
        agree = agreement(fields, cur, kinds)
    notes = []
    if cals:
        _write_exports(cals, args.output, notes, common.export_limits(args))
    if args.json:
        out = {"compasses": [], "agreement": agree.to_dict() if agree else None}
        for r in reports:
            d = {k: v for k, v in r.items() if k != "calibration"}
            if "calibration" in r:
                d["calibration"] = r["calibration"].to_dict()
            out["compasses"].append(d)
        from ..output import strict_json

        print(strict_json(out))
    else:
        for r in reports:
            print(f"==== {r['label']}")
            if "calibration" in r:
                c = r["calibration"]
                print(summary(c, source=f"{args.file} [{r['label']}]"))
                if "vehicle" in c.metadata:
                    print()
                    print("\n".join(vehicle_lines(c.metadata["vehicle"])))
                o = c.metadata.get("orientation")
                if o:
                    print("\nmounting orientation")
                    print("  " + ("not determined: " + o["undetermined"] if "undetermined" in o
                                  else "\n  ".join(o["advice"])))
            else:
                print(f"  not calibrated (exit {r['exit']}): {r['error']}")
            if "not_written" in r and args.output:
                print(f"  not written: {r['not_written']}")
            print()
        if agree is not None:
            print("==== how the compasses agree" + (" (with the vehicle's own calibration where no new one could be "
                                                    "fitted)" if "current" in kinds.values() else ""))
            for c in agree.compasses:
                sens = ("" if not np.isfinite(c.current_sensitivity_percent) else
                        f", {c.current_slope:+.2f} {_unit(contents)}/A ({c.current_sensitivity_percent:.1f} % over the "
                        f"current range, correlation {c.current_correlation:+.2f})")
                print(f"  {c.label}: |field| varies {c.variation_percent:.2f} % RMS ({c.calibration} calibration){sens}")
            for p in agree.pairs:
                hi = ("" if not np.isfinite(p.angle_high_current_deg) else
                      f"; at high current {p.angle_high_current_deg:.1f} deg, at low current {p.angle_low_current_deg:.1f} deg")
                rel = ("" if not np.isfinite(p.relative_current_slope) else
                       f"; their difference moves {p.relative_current_slope:.2f} {_unit(contents)} per A of current")
                print(f"  {p.a} vs {p.b}: angle {p.angle_median_deg:.1f} deg median, {p.angle_p95_deg:.1f} deg 95th "
                      f"percentile, {p.angle_max_deg:.1f} deg max; magnitude ratio {p.ratio_median:.3f} "
                      f"(+- {p.ratio_spread_percent:.1f} %){hi}{rel}")
            print(f"  prefer {agree.preferred}" + (f"; disable {', '.join(agree.disable)}" if agree.disable else
                                                   "; every compass agrees with it"))
            for e in agree.evidence:
                print(f"  - {e}")
            print(f"  ({_use_hint(contents, agree, reports)})")
        elif len(reports) == 1:
            print("only one compass could be compared: the log holds no other")
        if notes:
            print("\n".join(notes))
    if not cals:
        held = [r for r in reports if "not_written" in r]
        if held and args.output:
            print(f"spherecal fit: error: {args.file}: no compass calibrated is written, as the comparisons advise: "
                  + "; ".join(f"{r['label']}: {r['not_written']}" for r in held), file=sys.stderr)
            return 3
        worst = max((r.get("exit", 3) for r in reports), default=3)
        print(f"spherecal fit: error: no compass of {args.file} could be calibrated", file=sys.stderr)
        return worst
    return 0


def _unit(contents):
    return {"dataflash": "mG", "tlog": "mG", "ulog": "gauss", "rosbag": "T"}.get(contents.format, "")


def _use_hint(contents, agree, reports) -> str:
    labels = {r["label"]: r["instance"] for r in reports}
    if contents.autopilot == "ardupilot":
        names = [f"COMPASS_USE{'' if labels[d] == 0 else labels[d] + 1} = 0" for d in agree.disable if d in labels]
        pref = labels.get(agree.preferred)
        hint = f"ArduPilot: {', '.join(names)}" if names else "ArduPilot: keep every COMPASS_USEn"
        if pref is not None and pref != 0:
            hint += f"; make compass {pref} the first (COMPASS_PRIMARY / COMPASS_PRIO1_ID)"
        return hint
    if contents.autopilot == "px4":
        return "PX4: disable a magnetometer with CAL_MAGn_PRIO = 0 (n: its calibration slot)"
    return "disable a compass in the consumer of these readings"
