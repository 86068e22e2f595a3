"""``spherecal inspect LOG``: what a flight or robot log holds, before fitting it.

Sensors and instances (counted from 0, as ``--instance`` takes them), samples, rates, durations,
units, whether the log holds raw or corrected readings and how spherecal reads them (or why it
cannot), the calibration parameters found and whether they change during the log.
"""

from __future__ import annotations

import re

from .. import io

CAL_PARAMS = (r"COMPASS_(OFS|DIA|ODI|MOT|SCALE|ORIENT|EXTERN|EXTERNAL|DEV_ID|PRIO|USE|MOTCT|CUS_|PMOT_EN).*",
              r"INS_ACC\d?(OFFS|SCAL)_.|INS_ACC\d?_ID|INS_TCAL\d_ENABLE|AHRS_ORIENTATION|CUST_ROT.*",
              r"CAL_(MAG|ACC|GYRO)\d_.*|CAL_MAG_COMP_TYP|CAL_(MAG|ACC|GYRO)_PRIME|SENS_BOARD_.*")


def add_parser(sub):
    p = sub.add_parser("inspect", help="list what a flight or robot log holds (sensors, instances, rates, raw or "
                                       "corrected, calibration parameters)",
                       description="List what a log holds before fitting it: every sensor instance (0-based, as "
                                   "--instance takes it), its samples, rate, duration and unit, whether the log holds "
                                   "raw or corrected readings and how spherecal reads them, and the calibration "
                                   "parameters found.")
    p.add_argument("file", help="DataFlash .bin, ULog .ulg, telemetry .tlog or ROS bag")
    p.add_argument("--format", choices=list(io.LOG_FORMATS), help="log format (default: found from the content)")
    p.add_argument("--params", help="the vehicle's parameter file, for a log without them")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)
    return p


def _calibration_params(params) -> dict:
    if params is None:
        return {}
    rx = re.compile("|".join(f"(?:{p})" for p in CAL_PARAMS))
    return {n: params.get(n) for n in params.names() if rx.fullmatch(n)}


def _fmt(v, unit=""):
    return "-" if v is None else f"{v:.3g}{unit}"


PRENORMALISED_CV = 0.005  # |reading| constant to 0.5 % around zero: calibrated or normalised already


def calibrated_already(contents) -> list[str]:
    """Notes for the series whose readings already have a constant magnitude around zero (a ROS
    /imu/mag topic, a driver's own calibration): a fit of them can only confirm it."""
    import numpy as np

    out = []
    for (sensor, inst), s in sorted(contents.series.items(), key=lambda kv: (kv[0][0], kv[0][1])):
        x = np.asarray(s.xyz, dtype=float)
        x = x[np.all(np.isfinite(x), axis=1)]
        if len(x) < 20:
            continue
        r = np.linalg.norm(x, axis=1)
        med = float(np.median(r))
        if med > 0 and np.std(r) / med < PRENORMALISED_CV and np.linalg.norm(np.mean(x, axis=0)) < 0.2 * med:
            out.append(f"{sensor} {inst} ({s.source}): its readings have a constant magnitude ({100 * np.std(r) / med:.2g} "
                       "% RMS) around zero: they look calibrated or normalised already, so a fit can only confirm "
                       "that; record the sensor's raw readings (the driver's raw topic, or with its calibration "
                       "disabled) to calibrate it")
    return out


def run(args) -> int:
    contents = io.load_log(args.file, format=args.format, params=args.params)
    already = calibrated_already(contents)
    cal = _calibration_params(contents.parameters)
    changes = contents.parameters.changes(list(cal)) if contents.parameters is not None else []
    if args.json:
        out = {"path": contents.path, "format": contents.format, "autopilot": contents.autopilot,
               "firmware": contents.firmware,
               "sources": [{"sensor": s.sensor, "instance": s.instance, "name": s.name, "count": s.count,
                            "rate_hz": s.rate_hz, "duration_s": s.duration_s, "units": s.units, "logged": s.logged,
                            "usable": s.usable, "status": s.status, "device_id": s.device_id}
                           for s in contents.sources],
               "calibration_parameters": cal,
               "parameter_changes": [{"time_s": t, "name": n, "old": a, "new": b} for t, n, a, b in changes],
               "parameters_from": contents.parameters.source if contents.parameters is not None and
               len(contents.parameters) else None, "notes": list(contents.notes) + already}
        from ..output import strict_json

        print(strict_json(out))
        return 0
    head = f"{contents.path}: {contents.format} log"
    if contents.autopilot:
        head += f" of {contents.autopilot}"
    if contents.firmware:
        head += f" ({contents.firmware})"
    print(head)
    print("\nsensors (instances count from 0, as --instance takes them)")
    for s in contents.sources:
        inst = "-" if s.instance is None else str(s.instance)
        dev = f", device id {s.device_id}" if s.device_id else ""
        print(f"  {s.sensor:13s} {inst:>2s}  {s.name:18s} {s.count:7d} samples  {_fmt(s.rate_hz, ' Hz'):>9s}  "
              f"{_fmt(s.duration_s, ' s'):>8s}  {s.units or '':6s} {s.logged}{dev}")
        print(f"      {'' if s.usable else 'NOT USABLE: '}{s.status}")
    if contents.parameters is not None and len(contents.parameters):
        print(f"\ncalibration parameters ({len(cal)} of {len(contents.parameters)} parameters, from "
              f"{contents.parameters.source})")
        for n, v in cal.items():
            print(f"  {n} = {v:.9g}")
        if changes:
            print(f"\nparameters that change during the log ({len(changes)})")
            for t, n, a, b in changes[:50]:
                print(f"  {t:9.2f} s  {n}: {a:.9g} -> {b:.9g}")
    elif contents.autopilot:
        print("\nno parameters in this log: the corrected readings cannot be undone (give --params FILE)")
    for n in list(contents.notes) + already:
        print(f"\nnote: {n}")
    usable = [s for s in contents.sources if s.sensor in ("magnetometer", "accelerometer") and s.usable]
    if usable:
        s = usable[0]
        print(f"\nnext: spherecal fit {args.file} --sensor {s.sensor} --instance {s.instance}"
              + ("   (or --all-instances for every compass)" if sum(x.sensor == "magnetometer" for x in usable) > 1
                 else ""))
    return 0
