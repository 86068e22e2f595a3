"""Autopilot parameter files: ArduPilot (.param) and PX4 (QGroundControl .params).

ArduPilot (``AP_Compass_Backend::correct_field``): ``mag += offsets; mag *= scale_factor;
mag = MAT * mag`` with MAT symmetric from COMPASS_DIA_X/Y/Z (diagonal) and COMPASS_ODI_X/Y/Z
(xy, xz, yz), in milligauss. Accelerometer (``AP_InertialSensor``): ``accel -= INS_ACCOFFS;
accel *= INS_ACCSCAL`` per axis, in m/s^2.

PX4 (``sensor_calibration::Magnetometer::Correct``): ``S * (raw - offset)`` with S from
CAL_MAGn_XSCALE/YSCALE/ZSCALE and CAL_MAGn_XODIAG/YODIAG/ZODIAG (xy, xz, yz), in gauss.
Accelerometer: ``(raw - CAL_ACCn_*OFF) .* CAL_ACCn_*SCALE``, in m/s^2.

With spherecal's ``M (raw - o)``, raw unit u and calibrated unit c, and k = size of u in the
target's unit, kc the same for c: the target's matrix is ``(kc/k) M`` and its offset ``k o``
(ArduPilot: ``-k o``, as it adds it). A matrix holding a rotation (after a joint alignment) is
replaced by its symmetric polar factor, with a warning naming the rotation left out.

Offsets that move with current or throttle (``Calibration.offset_terms``, :mod:`spherecal.fit.covariates`):
ArduPilot ``mag += COMPASS_MOT * thr_or_curr`` after the matrix (COMPASS_MOTCT 1: throttle 0..1,
2: current in A; COMPASS_MOT in milligauss per unit), so ``COMPASS_MOT = -kc M k_j``; PX4
``S ((raw + CAL_MAGn_xCOMP * power) - offset)`` (CAL_MAG_COMP_TYP 1: throttle 0..1 with xCOMP in
gauss, 2: battery current in kA with xCOMP in gauss per kA), so ``xCOMP = -k k_j`` (x 1000 per kA).
The covariate is told by its name (``curr`` or ``thr`` in it); a throttle logged in percent (largest
value above 1.5) is rescaled to 0..1. Terms the autopilot cannot hold (temperature, a second
covariate) are folded into the offset at their mean over the fit, with a warning.

Sensor instances count from 0 everywhere, as the logs number them (``--instance 1`` is ``MAG2``,
the ULog ``multi_id`` 1): ArduPilot instance 0, 1, 2 writes COMPASS_OFS, COMPASS_OFS2,
COMPASS_OFS3 (INS_ACCOFFS, INS_ACC2OFFS, INS_ACC3OFFS); PX4 instance n writes CAL_MAGn (CAL_ACCn).
A calibration fitted on a flight log records its instance and the vehicle's parameter slot - found
by device id (PX4 CAL_MAGn_ID, ArduPilot COMPASS_PRIOn_ID / COMPASS_DEV_IDn) - and the export
writes that slot; an ``instance`` that disagrees with the recorded one is refused. When the log
held the vehicle's parameters, the file states the change of each one, and the motor / power
compensation (COMPASS_MOT*, CAL_MAGn_*COMP) the fit kept is left as it is.
"""

from __future__ import annotations

import re

import numpy as np

from ..calibration import Calibration
from ..errors import InputError
from ..units import G0, MAGNETIC, factor, physical
from . import limits as autopilot_limits
from .common import build, check_float32, describe, num, safe, symmetric_part

# sensor instances each target has parameters for, counted from 0 like the logs: ArduPilot
# COMPASS_OFS, _OFS2, _OFS3 and INS_ACC, INS_ACC2, INS_ACC3 (0-2); PX4 CAL_MAG0..3 and CAL_ACC0..3 (0-3)
INSTANCES = {"ardupilot": range(0, 3), "px4": range(0, 4)}


def check_instance(fmt: str, instance: int | None) -> None:
    """The one check of an autopilot sensor instance.

    Parameters
    ----------
    fmt : str
        The export format.
    instance : int or None
        From 0 (:data:`INSTANCES` gives each target's range); None: the target's default.

    Raises
    ------
    InputError
        An instance for a target without instances, or out of its range.
    """
    if instance is None:
        return
    if fmt not in INSTANCES:
        raise InputError(f"instance: only the ardupilot and px4 targets have sensor instances, not {fmt}")
    r = INSTANCES[fmt]
    if isinstance(instance, bool) or not isinstance(instance, (int, np.integer)) or int(instance) not in r:
        raise InputError(f"instance: {fmt} has sensor instances {r.start} to {r.stop - 1}, found {instance!r}")


def _need(P: dict, key: str, what: str) -> float:
    if key not in P:
        raise InputError(f"convert: the {what} file has no {key} (cut short, or only part of the parameters?); "
                         "export the whole calibration again")
    return P[key]


def _scales(cal: Calibration, target_unit: str):
    u, cu = physical(cal.units), physical(cal.calibrated_units or cal.units)
    ok = u is not None and cu is not None
    if ok and (u in MAGNETIC) != (target_unit in MAGNETIC):
        ok = False
    if not ok:
        return 1.0, 1.0, [f"the raw unit ({cal.units or 'unknown'}) is not a physical unit the autopilot reads "
                          f"({target_unit}): the numbers are written in the raw unit; check the autopilot's scaling"]
    return factor(u, target_unit), factor(cu, target_unit), []


def _matrix(cal, warnings):
    M = np.asarray(cal.matrix)
    if np.allclose(M, M.T, atol=1e-12 * np.abs(M).max()):
        return M
    S, angle = symmetric_part(M)
    warnings.append(f"the matrix holds a rotation of {angle:.3f} deg (joint alignment or axis remap) that this "
                    "target cannot store: only the symmetric part was written; set the board orientation "
                    "parameter for the rotation")
    return S


def _is_acc(cal):
    return cal.sensor == "accelerometer" or physical(cal.units) in ("g", "m/s^2")


def _bad(key: str, expected: str, found) -> InputError:
    shown = repr(found)
    return InputError(f"metadata.{key}: expected {expected}, found {shown if len(shown) <= 60 else shown[:57] + '...'}: "
                      "the calibration file was edited or is not spherecal's; fit the log again (or remove the entry)")


def _number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_)) \
        and bool(np.isfinite(v))


def check_metadata(cal: Calibration) -> None:
    """The metadata an autopilot export reads (``log``, ``vehicle``, ``covariates``,
    ``orientation``), checked for type before anything is written.

    Raises
    ------
    InputError
        An entry of the wrong type or shape, naming it (exit 2).
    """
    md = cal.metadata or {}
    for key in ("log", "vehicle", "covariates", "orientation"):
        if md.get(key) is not None and not isinstance(md[key], dict):
            raise _bad(key, "an object", md[key])
    log = md.get("log") or {}
    for key in ("instance", "device_id"):
        if log.get(key) is not None and (isinstance(log[key], bool) or not isinstance(log[key], int)):
            raise _bad(f"log.{key}", "a whole number", log[key])
    cov = md.get("covariates") or {}
    if cov.get("terms") is not None:
        if not isinstance(cov["terms"], dict) or not all(isinstance(v, dict) for v in cov["terms"].values()):
            raise _bad("covariates.terms", "an object of objects", cov["terms"])
        for name, st in cov["terms"].items():
            for k in ("mean", "largest_value"):
                if k in st and not _number(st[k]):
                    raise _bad(f"covariates.terms.{name}.{k}", "a finite number", st[k])
    adv = (md.get("orientation") or {}).get("advice")
    if adv is not None and not (isinstance(adv, list) and all(isinstance(a, str) for a in adv)):
        raise _bad("orientation.advice", "a list of text lines", adv)
    veh = md.get("vehicle")
    if not veh:
        return
    if veh.get("autopilot") not in ("ardupilot", "px4"):
        raise _bad("vehicle.autopilot", "'ardupilot' or 'px4'", veh.get("autopilot"))
    if isinstance(veh.get("slot"), bool) or not isinstance(veh.get("slot"), int):
        raise _bad("vehicle.slot", "a whole number", veh.get("slot"))
    for key in ("external", "motor_after_matrix"):
        if veh.get(key) is not None and not isinstance(veh[key], bool):
            raise _bad(f"vehicle.{key}", "true, false or null", veh[key])
    for key in ("parameters", "limits"):
        p = veh.get(key)
        if p is None:
            continue
        if not isinstance(p, dict):
            raise _bad(f"vehicle.{key}", "an object of parameter values", p)
        for name, v in p.items():
            if v is not None and not _number(v):
                raise _bad(f"vehicle.{key}.{name}", "a finite number", v)
    if veh.get("comparison") is not None:
        c = veh["comparison"]
        if not isinstance(c, dict) or not isinstance(c.get("verdict", ""), str) or not isinstance(c.get("summary", ""), str):
            raise _bad("vehicle.comparison", "an object with a text verdict and summary", c)
    cur = veh.get("current_calibration")
    if cur is not None:
        m = cur.get("matrix") if isinstance(cur, dict) else None
        try:
            M = np.asarray(m, dtype=float)
            ok = M.shape == (3, 3) and bool(np.all(np.isfinite(M))) and abs(np.linalg.det(M)) > 1e-12
        except (TypeError, ValueError, np.linalg.LinAlgError):
            ok = False
        if not ok:
            raise _bad("vehicle.current_calibration.matrix", "an invertible 3 x 3 matrix", m)


def resolve_slot(cal: Calibration, fmt: str, instance=None) -> tuple[int, dict | None, int | None]:
    """(parameter slot, the vehicle's record or None, device id or None) for an export.

    The slot is the one the log's vehicle used for this sensor (matched by device id) when the
    calibration was fitted on a log of the same autopilot; else the instance itself."""
    check_instance(fmt, instance)
    check_metadata(cal)
    md = cal.metadata or {}
    log = md.get("log") if isinstance(md.get("log"), dict) else {}
    veh = md.get("vehicle") if isinstance(md.get("vehicle"), dict) else None
    recorded = log.get("instance")
    if instance is not None and isinstance(recorded, int) and int(instance) != recorded:
        raise InputError(f"instance: this calibration is of {log.get('source', 'sensor')} instance {recorded} of "
                         f"{log.get('name', 'the log')} (fit --instance {recorded}); writing it as instance {instance} "
                         "would put one sensor's calibration on another: drop --instance, or fit instance "
                         f"{instance} of the log")
    if veh is not None and veh.get("autopilot") == fmt and isinstance(veh.get("slot"), int):
        slot = int(veh["slot"])
        if slot not in INSTANCES[fmt]:
            raise InputError(f"instance: the vehicle's parameter slot {slot} is outside {fmt}'s "
                             f"{INSTANCES[fmt].start} to {INSTANCES[fmt].stop - 1}")
        dev = log.get("device_id")
        return slot, veh, (int(dev) if isinstance(dev, int) else None)
    if instance is not None:
        return int(instance), None, None
    if isinstance(recorded, int) and recorded in INSTANCES[fmt]:
        return recorded, None, None
    return 0, None, None


def _orientation_lines(cal: Calibration, fmt: str) -> list[str]:
    """The mounting orientation advice of a log fit, for an export to the log's own autopilot (the
    advice names that autopilot's parameters) or when the log had no autopilot."""
    md = cal.metadata or {}
    veh = md.get("vehicle") or {}
    if veh and veh.get("autopilot") != fmt:
        return []
    return [f"# {safe(ln)}" for ln in (md.get("orientation") or {}).get("advice", [])]


def verdict_lines(veh) -> list[str]:
    """Comment lines of the comparison with the vehicle's current calibration (spherecal fit of a log)."""
    c = (veh or {}).get("comparison") or {}
    if not c.get("summary"):
        return []
    parts = str(c["summary"]).split("; ")
    out = [f"# verdict of the comparison with the vehicle's current calibration: {safe(c.get('verdict'))}"]
    out += [f"#   {safe(p)}" for p in parts]
    if c.get("verdict") in ("fine", "this-flight-only", "neither"):
        out.append("# this file was written against that verdict (--force or --no-checks): the vehicle's current "
                   "calibration was judged the one to keep")
    return out


def _change_lines(rows, veh) -> list[str]:
    """'# NAME: vehicle V -> W (change D)' for the parameters the vehicle had."""
    if not veh:
        return []
    old = veh.get("parameters") or {}
    out = []
    for name, value in rows:
        if name in old and old[name] is not None:
            d = float(value) - float(old[name])
            out.append(f"# {name}: vehicle {num(old[name])} -> {num(value)} (change {d:+.6g})")
        else:
            out.append(f"# {name}: new (the log did not hold it)")
    return out


def parameter_changes(cal: Calibration, text: str, fmt: str | None = None) -> list[tuple[str, float | None, float]]:
    """(name, the vehicle's value or None, new value) of every parameter an export writes, when the
    calibration records the parameters of a vehicle of that autopilot (``fmt``)."""
    check_metadata(cal)
    veh = (cal.metadata or {}).get("vehicle")
    old = veh.get("parameters") if isinstance(veh, dict) else None
    if not old or (fmt is not None and veh.get("autopilot") != fmt):
        return []
    out = []
    for name, value in _params(text).items():
        if name.endswith("_ID"):
            continue
        out.append((name, old.get(name), value))
    return out


MOT_LIMIT_MG = 1000.0  # COMPASS_MOT_X/Y/Z range, milligauss per unit (ArduPilot's parameter documentation)


def motor_term(cal: Calibration, warnings: list) -> tuple[str | None, np.ndarray | None, np.ndarray]:
    """The covariate an autopilot compensates and its offset per unit (throttle 0..1 or amperes), and
    the calibration's offset with the other terms folded in at their mean.

    Parameters
    ----------
    cal : Calibration
        With or without ``offset_terms``.
    warnings : list
        Appended to: the terms left out, a throttle rescaled from percent.

    Returns
    -------
    (str or None, numpy.ndarray or None, numpy.ndarray)
        ``"current"``, ``"throttle"`` or None; the raw-unit offset per A (per full throttle); the offset.
    """
    offset = np.asarray(cal.offset, dtype=float)
    terms = cal.offset_terms or {}
    info = ((cal.metadata or {}).get("covariates") or {}).get("terms") or {}
    kind = per = None
    for name, k in terms.items():
        low = name.lower()
        which = "current" if "curr" in low else "throttle" if "thr" in low else None
        stats = info.get(name) or {}
        if which is not None and kind is None:
            kind, per = which, np.asarray(k, dtype=float)
            if which == "throttle" and float(stats.get("largest_value", 1.0)) > 1.5:
                per = per * 100.0
                warnings.append(f"the throttle {name!r} runs above 1.5 (largest {stats['largest_value']:.4g}): read as "
                                "percent and written per full throttle (0..1)")
            continue
        mean = float(stats.get("mean", 0.0))
        offset = offset + np.asarray(k, dtype=float) * mean
        warnings.append(f"the autopilot compensates one of current or throttle only: the term of {name!r} is folded "
                        f"into the offset at its mean {mean:.4g}")
    return kind, per, offset


def _check_rows(fmt: str, rows) -> None:
    """Every written number within the target's 32-bit float, compared within its kind."""
    def kind(name):
        for key, words in (("offset", ("OFS", "OFF")), ("matrix", ("DIA", "ODI", "SCAL")), ("motor", ("MOT", "COMP"))):
            if any(w in name for w in words):
                return key
        return name
    groups: dict = {}
    for name, v in rows:
        groups.setdefault(kind(name), []).append((name, v))
    check_float32(fmt, groups.items())


def field_known(cal: Calibration) -> bool:
    """The fit was told the local field (``--field``, ``--location``): its matrix carries the gain to
    it, rather than to the cloud's own radius."""
    md = cal.metadata or {}
    return "field_model" in md or (md.get("fit") or {}).get("gain_prior") is not None


def _fitness(cal: Calibration, kc: float) -> float | None:
    """The fit's RMS residual in the target's calibrated unit (ArduPilot's calibrator's fitness)."""
    q = cal.quality
    r = getattr(q, "residual_rms_percent", None) if q is not None else None
    return None if r is None or not np.isfinite(r) else float(r) / 100.0 * float(cal.field) * kc


def write_ardupilot(cal: Calibration, instance=None, limits: str = "refuse", **_):
    slot, veh, _dev = resolve_slot(cal, "ardupilot", instance)
    warn = []
    findings = []
    n = "" if slot == 0 else str(slot + 1)
    head = [f"# {ln}" for ln in describe(cal)]
    vparams = (veh or {}).get("parameters") or {}
    if _is_acc(cal):
        k, kc, w = _scales(cal, "m/s^2")
        warn += w
        M = np.asarray(cal.matrix)
        off = M - np.diag(np.diag(M))
        if np.abs(off).max() > 0:
            worst = float(np.abs(off).max() / np.abs(np.diag(M)).mean())
            warn.append(f"ArduPilot's accelerometer calibration has no cross-axis terms: they were dropped "
                        f"(largest {100 * worst:.3f} % of the diagonal); spherecal.export.represented() shows "
                        "the error that remains")
        p = f"INS_ACC{n}" if n else "INS_ACC"
        head.append(f"# accelerometer instance {slot} (0-based): corrected = (raw - {p}OFFS) * {p}SCAL per axis, m/s^2")
        rows = [(f"{p}OFFS_{a}", cal.offset[i] * k) for i, a in enumerate("XYZ")]
        rows += [(f"{p}SCAL_{a}", M[i, i] * kc / k) for i, a in enumerate("XYZ")]
        if not w:  # in the autopilot's unit: its limits apply
            findings += autopilot_limits.ardupilot_accel([v for _, v in rows[:3]], [v for _, v in rows[3:]], prefix=p)
    else:
        k, kc, w = _scales(cal, "mG")
        warn += w
        S = _matrix(cal, warn) * (kc / k)
        kind, per, offset = motor_term(cal, warn)
        after = (veh or {}).get("motor_after_matrix") if (veh or {}).get("autopilot") == "ardupilot" else None
        old_fw = after is False  # the log's firmware is 3.5 or older (eq. 2 of spherecal.io.logs.ardupilot)
        fw = (veh or {}).get("firmware") or "the log's firmware"
        if old_fw:
            head.append(f"# compass instance {slot} (0-based, COMPASS_OFS{n}), firmware 3.5 and older ({fw}): "
                        f"corrected = MAT * (raw + COMPASS_OFS{n} + COMPASS_MOT{n} * x), MAT from DIA{n} (diagonal) and "
                        f"ODI{n} (xy, xz, yz), milligauss; no COMPASS_SCALE{n}")
        else:
            head.append(f"# compass instance {slot} (0-based, COMPASS_OFS{n}), firmware 3.6 and later: corrected = MAT * "
                        f"(COMPASS_SCALE{n} * (raw + COMPASS_OFS{n})) + COMPASS_MOT{n} * x, MAT from DIA{n} (diagonal) "
                        f"and ODI{n} (xy, xz, yz), milligauss")
        # COMPASS_SCALE (firmware 4.0 and later): ArduPilot's calibrator keeps DIA/ODI as fitted to the cloud's
        # own radius and puts the gain to the expected field in the scale (CompassCalibrator::fix_radius); spherecal
        # does the same when the fit knew the local field, else the scale is 1 and the gain stays in DIA/ODI
        has_scale = (f"COMPASS_SCALE{n}" in vparams) if vparams else not old_fw
        scale = 1.0
        if has_scale and field_known(cal):
            g = float(np.cbrt(np.linalg.det(S)))
            if autopilot_limits.AP_SCALE_RANGE[0] <= g <= autopilot_limits.AP_SCALE_RANGE[1]:
                scale = g
            else:
                warn.append(f"the gain to the local field ({g:.4g}) is outside COMPASS_SCALE's {1 / 1.5:.3f}..1.5 "
                            "(ArduPilot's calibrator would say 'bad radius'): it stays in DIA/ODI with COMPASS_SCALE 1")
        MAT = S / scale
        rows = [(f"COMPASS_OFS{n}_{a}", -offset[i] * k) for i, a in enumerate("XYZ")]
        rows += [(f"COMPASS_DIA{n}_{a}", MAT[i, i]) for i, a in enumerate("XYZ")]
        rows += [(f"COMPASS_ODI{n}_X", MAT[0, 1]), (f"COMPASS_ODI{n}_Y", MAT[0, 2]), (f"COMPASS_ODI{n}_Z", MAT[1, 2])]
        if has_scale:
            rows.append((f"COMPASS_SCALE{n}", scale))
            head.append(f"# COMPASS_SCALE{n} = {num(scale)}: " + (
                "the gain from the cloud's radius to the local field the fit was given, as ArduPilot's calibrator "
                "sets it (CompassCalibrator::fix_radius)" if scale != 1.0 else
                "the fit was not told the local field (--field, --location), so DIA/ODI carry the whole gain to the "
                "fitted field, as ArduPilot's calibrator leaves it without a GPS fix"))
            if scale != 1.0 and not veh:
                head.append(f"# firmware before 4.0 has no COMPASS_SCALE{n}: there write DIA{n}_X/Y/Z = "
                            + ", ".join(num(S[i, i]) for i in range(3)) + f" and ODI{n}_X/Y/Z = "
                            + ", ".join(num(v) for v in (S[0, 1], S[0, 2], S[1, 2])) + " (the gain folded in)")
        log = (cal.metadata or {}).get("log") or {}
        first_external = None if not veh else bool(veh.get("external")) and log.get("instance", slot) == 0
        if not w:  # in milligauss: ArduPilot's limits apply
            findings += autopilot_limits.ardupilot_compass(
                [v for _, v in rows[:3]], MAT, scale, cal.field * kc, _fitness(cal, kc),
                (veh.get("limits") or {}) if veh else None, n, first_external,
                tuple(veh["firmware_version"]) if veh and veh.get("firmware_version") else None)
        kept = [vparams.get(f"COMPASS_MOT{n}_{a}") for a in "XYZ"]
        kept_raw = None  # the vehicle's motor compensation the fit kept, in raw mG per unit of its covariate
        if all(v is not None for v in kept) and any(kept) and vparams.get("COMPASS_MOTCT"):
            kept_raw = (np.asarray(kept, float) if not after else
                        np.linalg.solve(np.asarray(veh["current_calibration"]["matrix"], float), np.asarray(kept, float)))
        if kind is not None:
            fitted = -(per * k)  # the fitted motor term in raw mG per A (per full throttle)
            if kept_raw is not None:
                vkind = {1: "throttle", 2: "current"}.get(int(vparams["COMPASS_MOTCT"]))
                if vkind != kind:
                    raise InputError(f"to ardupilot: the vehicle compensates its {vkind or 'COMPASS_MOTCT'} "
                                     f"(COMPASS_MOTCT = {int(vparams['COMPASS_MOTCT'])}) and the fit found a {kind} "
                                     "term: ArduPilot holds one; fit with --covariates "
                                     f"{vkind or 'current'} (or set COMPASS_MOTCT = 0 and log again)")
                fitted = fitted + kept_raw  # the fit saw the readings with the vehicle's compensation applied
                head.append(f"# COMPASS_MOT{n}: the vehicle's motor compensation plus the term the fit found on top of it")
            # 3.5 and older add it before MAT, 3.6+ after
            mot = fitted if old_fw else S @ fitted
            unit = "A" if kind == "current" else "unit of throttle (0..1)"
            head.append(f"# motor compensation: COMPASS_MOT{n} * {kind} (COMPASS_MOTCT {2 if kind == 'current' else 1}) "
                        f"added {'before' if old_fw else 'after'} MAT, milligauss per {unit}")
            rows.append(("COMPASS_MOTCT", 2 if kind == "current" else 1))
            rows += [(f"COMPASS_MOT{n}_{a}", mot[i]) for i, a in enumerate("XYZ")]
            if after is None:
                alt = fitted
                head.append(f"# firmware 3.5 and older add the motor term before MAT (and have no COMPASS_SCALE{n}): "
                            "there COMPASS_MOT" + n + "_X/Y/Z = " + ", ".join(num(v) for v in alt))
            if np.abs(mot).max() > MOT_LIMIT_MG:
                warn.append(f"the motor compensation ({np.abs(mot).max():.4g} mG per {unit}) exceeds what ArduPilot holds "
                            f"(COMPASS_MOT range +-{MOT_LIMIT_MG:g}): move the compass away from the power wiring")
        elif kept_raw is not None:
            if after:
                # 3.6+ adds COMPASS_MOT after MAT: the compensation the fit kept, MAT_old^-1 MOT in raw units, needs
                # MOT' = MAT_new MAT_old^-1 MOT with the new matrix (AP_Compass_Backend::correct_field)
                mot = S @ kept_raw
                rows += [(f"COMPASS_MOT{n}_{a}", mot[i]) for i, a in enumerate("XYZ")]
                head.append(f"# COMPASS_MOT{n}_* rewritten for the new matrix: firmware 3.6+ adds it after MAT, so the "
                            "motor compensation the fit kept is MAT_new * MAT_vehicle^-1 * COMPASS_MOT (COMPASS_MOTCT "
                            "left as it is)")
            else:
                head.append(f"# COMPASS_MOT{n}_* and COMPASS_MOTCT are left as they are (the fit kept the vehicle's "
                            "motor compensation, which firmware 3.5 and older add before MAT)")
    _check_rows("ardupilot", rows)
    if w:
        warn.append("ArduPilot's acceptance limits (spherecal.export.limits) were not checked: the numbers are not in "
                    "its unit")
    warn += autopilot_limits.settle(findings, "ardupilot", limits, sensor="accelerometer" if _is_acc(cal) else
                                    "magnetometer")
    head += verdict_lines(veh)
    head += _change_lines(rows, veh)
    head += _orientation_lines(cal, "ardupilot")
    head += [f"# warning: {w}" for w in warn]
    body = [f"{name},{num(v)}" for name, v in rows]
    return "\n".join(head + body) + "\n", warn


def _params(text: str) -> dict:
    out = {}
    for ln in text.splitlines():
        ln = ln.strip()
        if not ln or ln.startswith("#"):
            continue
        parts = [p for p in re.split(r"[,\s]+", ln) if p]
        for i, p in enumerate(parts):
            if re.match(r"^[A-Z][A-Z0-9_]+$", p) and i + 1 < len(parts):
                try:
                    out[p] = float(parts[i + 1])
                except ValueError:
                    pass
                break
    return out


def _back(template, kind):
    if template is None:
        return 1.0, 1.0
    k, kc, w = _scales(template, kind)
    return k, kc


def read_ardupilot(text: str, template=None):
    P = _params(text)
    acc = next((k for k in P if k.startswith("INS_ACC") and "OFFS_X" in k), None)
    if acc:
        p = acc[: -len("OFFS_X")]
        k, kc = _back(template, "m/s^2")
        off = np.array([_need(P, f"{p}OFFS_{a}", "ArduPilot") for a in "XYZ"]) / k
        M = np.diag([_need(P, f"{p}SCAL_{a}", "ArduPilot") for a in "XYZ"]) * (k / kc)
        return build(off, M, template.field if template else G0, template)
    ofs = next((k for k in P if k.startswith("COMPASS_OFS") and k.endswith("_X")), None)
    if not ofs:
        raise InputError("convert: no COMPASS_OFS* or INS_ACCOFFS* parameters in this file")
    n = ofs[len("COMPASS_OFS"):-2]
    k, kc = _back(template, "mG")
    scale = P.get(f"COMPASS_SCALE{n}", 1.0) or 1.0
    d = [_need(P, f"COMPASS_DIA{n}_{a}", "ArduPilot") for a in "XYZ"]
    o = [_need(P, f"COMPASS_ODI{n}_{a}", "ArduPilot") for a in "XYZ"]
    MAT = np.array([[d[0], o[0], o[1]], [o[0], d[1], o[2]], [o[1], o[2], d[2]]]) * scale
    off = -np.array([_need(P, f"COMPASS_OFS{n}_{a}", "ArduPilot") for a in "XYZ"]) / k
    return build(off, MAT * (k / kc), template.field if template else 500.0, template)


def write_px4(cal: Calibration, instance=None, limits: str = "refuse", **_):
    slot, veh, dev = resolve_slot(cal, "px4", instance)
    warn = []
    findings = []
    head = ["# Onboard parameters (QGroundControl format: vehicle, component, name, value, type)"]
    head += [f"# {ln}" for ln in describe(cal)]
    rows = []
    if _is_acc(cal):
        k, kc, w = _scales(cal, "m/s^2")
        warn += w
        M = np.asarray(cal.matrix)
        if np.abs(M - np.diag(np.diag(M))).max() > 0:
            warn.append("PX4's accelerometer calibration has no cross-axis terms: they were dropped")
        p = f"CAL_ACC{slot}_"
        head.append(f"# accelerometer slot {slot}: corrected = (raw - OFF) .* SCALE per axis, m/s^2")
        rows += [(f"{p}{a}OFF", cal.offset[i] * k) for i, a in enumerate("XYZ")]
        rows += [(f"{p}{a}SCALE", M[i, i] * kc / k) for i, a in enumerate("XYZ")]
    else:
        k, kc, w = _scales(cal, "gauss")
        warn += w
        S = _matrix(cal, warn) * (kc / k)
        kind, per, offset = motor_term(cal, warn)
        p = f"CAL_MAG{slot}_"
        head.append(f"# magnetometer slot {slot}: corrected = S * (raw - OFF), S from SCALE (diagonal) and ODIAG "
                    "(X: xy, Y: xz, Z: yz), gauss")
        rows += [(f"{p}{a}OFF", offset[i] * k) for i, a in enumerate("XYZ")]
        rows += [(f"{p}{a}SCALE", S[i, i]) for i, a in enumerate("XYZ")]
        rows += [(f"{p}XODIAG", S[0, 1]), (f"{p}YODIAG", S[0, 2]), (f"{p}ZODIAG", S[1, 2])]
        if not w:  # in gauss: PX4's limits apply
            findings += autopilot_limits.px4_mag([v for _, v in rows[:3]], S, cal.field * kc, prefix=p)
        vpar = (veh or {}).get("parameters") or {}
        kept = [vpar.get(f"{p}{a}COMP") for a in "XYZ"]
        vtyp = int(vpar.get("CAL_MAG_COMP_TYP") or 0)
        if kind is not None:
            comp = -per * k * (1000.0 if kind == "current" else 1.0)
            if vtyp and all(v is not None for v in kept) and any(kept):
                if vtyp != (2 if kind == "current" else 1):
                    raise InputError(f"to px4: the vehicle compensates with CAL_MAG_COMP_TYP = {vtyp} ("
                                     + {1: "throttle", 2: "battery 0 current", 3: "battery 1 current"}.get(vtyp, "?")
                                     + f") and the fit found a {kind} term: PX4 holds one; fit with --covariates "
                                     + ("throttle" if vtyp == 1 else "current (battery 0)") + " or set "
                                     "CAL_MAG_COMP_TYP = 0 and log again")
                comp = comp + np.asarray(kept, float)  # the fit saw the readings with the vehicle's COMP applied
                head.append(f"# {p}xCOMP: the vehicle's power compensation plus the term the fit found on top of it")
            head.append(f"# power compensation: corrected = S * ((raw + COMP * power) - OFF), CAL_MAG_COMP_TYP "
                        f"{2 if kind == 'current' else 1}: power = "
                        + ("battery current in kA, COMP in gauss per kA" if kind == "current" else
                           "throttle 0..1, COMP in gauss"))
            rows.append(("CAL_MAG_COMP_TYP", 2 if kind == "current" else 1))
            rows += [(f"{p}{a}COMP", comp[i]) for i, a in enumerate("XYZ")]
        elif any(k_.endswith("COMP") and v for k_, v in ((veh or {}).get("parameters") or {}).items()):
            head.append(f"# {p}XCOMP/YCOMP/ZCOMP are left as they are (the fit kept the vehicle's power compensation)")
    _check_rows("px4", rows)
    if w:
        warn.append("PX4's acceptance limits (spherecal.export.limits) were not checked: the numbers are not in its unit")
    warn += autopilot_limits.settle(findings, "px4", limits, sensor="accelerometer" if _is_acc(cal) else "magnetometer")
    head += verdict_lines(veh)
    head += _change_lines(rows, veh)
    if dev is not None:
        head.append(f"# slot {slot} is the one whose {p}ID equals the sensor's device id {dev}")
        rows.insert(0, (f"{p}ID", dev))
    head += _orientation_lines(cal, "px4")
    head += [f"# warning: {w}" for w in warn]
    ints = [name.endswith("_ID") or name == "CAL_MAG_COMP_TYP" for name, _ in rows]
    body = [f"1\t1\t{name}\t{int(v) if i else num(v)}\t{6 if i else 9}" for (name, v), i in zip(rows, ints)]
    return "\n".join(head + body) + "\n", warn


def read_px4(text: str, template=None):
    P = _params(text)
    mag = next((k for k in P if re.match(r"CAL_MAG\d_XOFF", k)), None)
    acc = next((k for k in P if re.match(r"CAL_ACC\d_XOFF", k)), None)
    if mag:
        p = mag[:-4]
        k, kc = _back(template, "gauss")
        s = [_need(P, f"{p}{a}SCALE", "PX4") for a in "XYZ"]
        o = [P.get(f"{p}{a}ODIAG", 0.0) for a in "XYZ"]
        S = np.array([[s[0], o[0], o[1]], [o[0], s[1], o[2]], [o[1], o[2], s[2]]])
        off = np.array([_need(P, f"{p}{a}OFF", "PX4") for a in "XYZ"]) / k
        return build(off, S * (k / kc), template.field if template else 0.5, template)
    if acc:
        p = acc[:-4]
        k, kc = _back(template, "m/s^2")
        off = np.array([_need(P, f"{p}{a}OFF", "PX4") for a in "XYZ"]) / k
        M = np.diag([_need(P, f"{p}{a}SCALE", "PX4") for a in "XYZ"]) * (k / kc)
        return build(off, M, template.field if template else G0, template)
    raise InputError("convert: no CAL_MAGn_* or CAL_ACCn_* parameters in this file")


# ---------------------------------------------------------------- mounting orientation
def orientation_advice(autopilot: str, R_sensor, *, slot: int = 0, external: bool | None = True, current=None,
                       version=None, std_deg: float | None = None, tolerance_deg: float = 5.0) -> tuple[dict, list[str]]:
    """(parameters, lines) for the rotation ``R_sensor`` of a magnetometer's own frame into the
    vehicle frame: the nearest preset (COMPASS_ORIENTn / CAL_MAGn_ROT) with its residual angle, or,
    when none is within ``tolerance_deg``, the rotation as ArduPilot custom angles (COMPASS_CUS_ROLL/
    PIT/YAW with COMPASS_ORIENT 100 up to firmware 4.2, CUST_ROT1_ROLL/PITCH/YAW with 101 after)."""
    from ..rotations import euler_angles, nearest_preset, preset_name

    number, name, residual = nearest_preset(autopilot, R_sensor)
    roll, pitch, yaw = euler_angles(R_sensor)
    unc = f" (+- {std_deg:.1f} deg)" if std_deg is not None and np.isfinite(std_deg) else ""
    lines, params = [], {}
    if autopilot == "ardupilot":
        n = "" if slot == 0 else str(slot + 1)
        if external is False:
            lines.append(f"orientation: an internal compass follows AHRS_ORIENTATION (COMPASS_ORIENT{n} is ignored for it, "
                         f"AP_Compass_Backend::rotate_field); its frame is {residual:.1f} deg{unc} from the nearest preset "
                         f"{number} {name}")
            return params, lines
        if residual <= tolerance_deg:
            params[f"COMPASS_ORIENT{n}"] = number
            keep = current is not None and int(current) == number
            lines.append(f"orientation: nearest COMPASS_ORIENT{n} preset {number} {name}, residual {residual:.1f} deg{unc}"
                         + (" - the vehicle's setting is right" if keep else
                            f" - set COMPASS_ORIENT{n} = {number}" + (f" (now {int(current)} "
                                                                      f"{preset_name('ardupilot', int(current))})"
                                                                      if current is not None else "")))
        else:
            new_style = version is not None and tuple(version) >= (4, 3)
            if new_style:
                params.update({f"COMPASS_ORIENT{n}": 101, "CUST_ROT_ENABLE": 1, "CUST_ROT1_ROLL": round(roll, 1),
                               "CUST_ROT1_PITCH": round(pitch, 1), "CUST_ROT1_YAW": round(yaw, 1)})
            else:
                params.update({f"COMPASS_ORIENT{n}": 100, "COMPASS_CUS_ROLL": round(roll, 1),
                               "COMPASS_CUS_PIT": round(pitch, 1), "COMPASS_CUS_YAW": round(yaw, 1)})
            lines.append(f"orientation: no COMPASS_ORIENT{n} preset within {tolerance_deg:g} deg (nearest {number} {name} "
                         f"at {residual:.1f} deg){unc}: the mount is rotated roll {roll:.1f}, pitch {pitch:.1f}, yaw "
                         f"{yaw:.1f} deg")
            lines.append(f"orientation: firmware 4.2 and older: COMPASS_ORIENT{n} = 100 with COMPASS_CUS_ROLL/PIT/YAW = "
                         f"{roll:.1f}, {pitch:.1f}, {yaw:.1f}; firmware 4.3 and later: COMPASS_ORIENT{n} = 101, "
                         f"CUST_ROT_ENABLE = 1 and CUST_ROT1_ROLL/PITCH/YAW = {roll:.1f}, {pitch:.1f}, {yaw:.1f}")
    elif autopilot == "px4":
        if external is False:
            lines.append(f"orientation: an internal magnetometer follows SENS_BOARD_ROT; its frame is {residual:.1f} deg{unc} "
                         f"from the nearest preset {number} {name}")
            return params, lines
        if residual <= tolerance_deg:
            params[f"CAL_MAG{slot}_ROT"] = number
            keep = current is not None and int(current) == number
            lines.append(f"orientation: nearest CAL_MAG{slot}_ROT preset {number} {name}, residual {residual:.1f} deg{unc}"
                         + (" - the vehicle's setting is right" if keep else f" - set CAL_MAG{slot}_ROT = {number}"))
        else:
            lines.append(f"orientation: no CAL_MAG{slot}_ROT preset within {tolerance_deg:g} deg (nearest {number} {name} at "
                         f"{residual:.1f} deg){unc}: the mount is rotated roll {roll:.1f}, pitch {pitch:.1f}, yaw "
                         f"{yaw:.1f} deg, which PX4 cannot express for a magnetometer: remount it on a preset")
    return params, lines
