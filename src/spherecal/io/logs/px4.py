r"""PX4 ULog: which topics are raw, and how the calibrated ones are undone.

Raw topics (PX4 1.11 and later)
    ``sensor_mag`` and ``sensor_accel`` hold the driver's readings, rotated only by the driver's
    fixed rotation (``src/lib/drivers/magnetometer/PX4Magnetometer.cpp``: ``x * _scale``). The
    calibration is applied later by the sensors module (``src/lib/sensor_calibration/
    Magnetometer.hpp``, ``Correct``):

    .. math:: h = R\,S\,\big((r + p\,c) - o\big),                                          \qquad (1)

    with :math:`o` = CAL_MAGn_{X,Y,Z}OFF, :math:`S` symmetric from CAL_MAGn_{X,Y,Z}SCALE (diagonal)
    and CAL_MAGn_{X,Y,Z}ODIAG (xy, xz, yz), :math:`c` = CAL_MAGn_{X,Y,Z}COMP, :math:`p` the power
    (``src/modules/sensors/vehicle_magnetometer/VehicleMagnetometer.cpp``, ``Run``: CAL_MAG_COMP_TYP 1
    the throttle ``actuator_controls_0.control[3]`` (0..1); 2 and 3 the current of battery 0 or 1 *in kA*,
    ``battery_status.current_a * 0.001``, CAL_MAGn_xCOMP being in gauss per kA; 0 while disarmed) and
    :math:`R` the rotation (CAL_MAGn_ROT for an external magnetometer, the board rotation SENS_BOARD_ROT
    for an internal one, both after the level trims SENS_BOARD_{X,Y,Z}_OFF).
    Accelerometer (``Accelerometer.hpp``): :math:`a = R\,((r - o) \odot s)` with CAL_ACCn_*OFF and
    *SCALE. The calibration slot ``n`` is the one whose CAL_MAGn_ID (CAL_ACCn_ID) equals the
    topic's ``device_id`` (``FindCalibrationIndex``, ``src/lib/sensor_calibration/Utilities.cpp``).
    These topics are raw when the log's parameters are those of the sensor_calibration library
    (CAL_MAGn_PRIO or CAL_MAGn_EN) and the topic has no ``x_raw`` field.

Calibrated in the driver (PX4 1.10 and older)
    ``sensor_mag`` / ``sensor_accel`` with ``x_raw`` fields hold
    :math:`x = (r\,k - o) \odot s` (the driver applied CAL_MAGn_*OFF and *SCALE,
    ``PX4Magnetometer::update``); undone as :math:`r = x \oslash s + o` with the slot matched by
    device id.

Calibrated topics that are not undone
    ``vehicle_magnetometer``, ``sensor_combined.magnetometer_ga`` and ``sensor_combined.
    accelerometer_m_s2`` hold calibrated, rotated readings of whichever sensor the voter selected
    (``src/modules/sensors``); spherecal refuses them for a fit (exit 2). The gyroscope and
    accelerometer of ``sensor_combined`` (vehicle frame) serve the mounting orientation, and
    ``vehicle_attitude`` the tilt compensation.
"""

from __future__ import annotations

import math

import numpy as np

from ...errors import InputError
from ... import rotations
from .common import LogContents, LogSeries, Motion, ParamTimeline, Source, VehicleCorrection, interp, need, rate_and_duration

MAG_SOURCE = "PX4 src/lib/sensor_calibration/Magnetometer.hpp (Correct)"
ACC_SOURCE = "PX4 src/lib/sensor_calibration/Accelerometer.hpp (Correct)"
DRIVER_SOURCE = "PX4 src/lib/drivers/magnetometer/PX4Magnetometer.cpp (PX4 1.10 and older: calibration in the driver)"
TOPICS = ["sensor_mag", "sensor_accel", "vehicle_magnetometer", "sensor_combined", "vehicle_attitude",
          "battery_status", "actuator_controls_0", "vehicle_status"]
CALIBRATED_HELP = ("log sensor_mag (raw) instead: the sensor-comparison logging profile (SDLOG_PROFILE bit 6) logs it "
                   "at 10 Hz, the default profile at 1 Hz")


def _names(kind: str, n: int) -> dict:
    p = f"CAL_{'MAG' if kind == 'magnetometer' else 'ACC'}{n}_"
    out = {f"{a}OFF": f"{p}{a}OFF" for a in "XYZ"}
    out.update({f"{a}SCALE": f"{p}{a}SCALE" for a in "XYZ"})
    if kind == "magnetometer":
        out.update({f"{a}ODIAG": f"{p}{a}ODIAG" for a in "XYZ"})
        out.update({f"{a}COMP": f"{p}{a}COMP" for a in "XYZ"})
        out["ROT"] = f"{p}ROT"
    out["ID"] = f"{p}ID"
    return out


def calibration_slot(params: ParamTimeline, kind: str, device_id) -> int | None:
    """The n of CAL_MAGn_ID (CAL_ACCn_ID) equal to ``device_id``, or None."""
    if device_id is None:
        return None
    for n in range(4):
        v = params.get(_names(kind, n)["ID"])
        if v is not None and int(v) == int(device_id) and int(device_id) != 0:
            return n
    return None


def board_rotation(params: ParamTimeline) -> np.ndarray | None:
    rot = params.get("SENS_BOARD_ROT", 0)
    try:
        R = rotations.preset("px4", int(rot))
    except KeyError:
        return None
    return level_trim(params) @ R


def level_trim(params: ParamTimeline) -> np.ndarray:
    return rotations.euler_matrix(params.get("SENS_BOARD_X_OFF", 0.0), params.get("SENS_BOARD_Y_OFF", 0.0),
                                  params.get("SENS_BOARD_Z_OFF", 0.0))


def _matrix(params, N, times, kind):
    s = np.column_stack([params.at(N[f"{a}SCALE"], times, 1.0) for a in "XYZ"])
    M = np.zeros((len(times), 3, 3))
    M[:, 0, 0], M[:, 1, 1], M[:, 2, 2] = s[:, 0], s[:, 1], s[:, 2]
    if kind == "magnetometer":
        o = np.column_stack([params.at(N[f"{a}ODIAG"], times, 0.0) for a in "XYZ"])
        M[:, 0, 1] = M[:, 1, 0] = o[:, 0]
        M[:, 0, 2] = M[:, 2, 0] = o[:, 1]
        M[:, 1, 2] = M[:, 2, 1] = o[:, 2]
    return M


class _Refused(Exception):
    pass


THERMAL_SOURCE = ("PX4 src/modules/temperature_compensation/TemperatureCompensation.cpp (calc_thermal_offsets_3D), "
                  "applied in calibration::Magnetometer::Correct")


def thermal_offsets(params: ParamTimeline, device_id, temperature, times) -> tuple[np.ndarray | None, str | None]:
    r"""PX4's magnetometer thermal offset at each reading, or (None, why not) - or (None, None) when the
    vehicle applies none.

    With TC_M_ENABLE = 1 and a block k whose TC_Mk_ID is the sensor's device id (PX4 1.14 and later),
    ``TemperatureCompensation::calc_thermal_offsets_3D`` gives, per axis i,

    .. math:: \tau_i = X0_i + X1_i\,\Delta T + X2_i\,\Delta T^2 + X3_i\,\Delta T^3, \quad
              \Delta T = \mathrm{clip}(T, \mathrm{TMIN}, \mathrm{TMAX}) - \mathrm{TREF}

    (TC_Mk_X{p}_{i}, TC_Mk_TREF/TMIN/TMAX, T = ``sensor_mag.temperature``), and
    ``Magnetometer::Correct`` subtracts it with the offset: ``R S ((raw + power COMP) - tau - OFF)``."""
    if int(params.get("TC_M_ENABLE", 0) or 0) != 1 or device_id is None:
        return None, None
    block = next((k for k in range(4) if params.get(f"TC_M{k}_ID") is not None
                  and int(params.get(f"TC_M{k}_ID")) == int(device_id)), None)
    if block is None:
        return None, None
    p = f"TC_M{block}_"
    X = np.array([[params.get(f"{p}X{order}_{i}", 0.0) or 0.0 for i in range(3)] for order in range(4)], float)
    if not np.any(X):
        return None, None
    if temperature is None:
        return None, (f"TC_M_ENABLE = 1 with {p}* for device {device_id}, but the log holds no sensor_mag temperature: "
                      "the vehicle's thermal offset is not undone (the fitted offset holds it at the log's "
                      "temperatures, and the vehicle will subtract it again)")
    T = np.asarray(temperature, float)
    tref = float(params.get(f"{p}TREF", 25.0))
    dT = np.clip(T, float(params.get(f"{p}TMIN", 0.0)), float(params.get(f"{p}TMAX", 100.0))) - tref
    if not np.all(np.isfinite(dT)):
        return None, (f"{p}*: the sensor_mag temperature is not finite at some readings: the vehicle's thermal offset "
                      "is not undone")
    tau = X[0] + np.outer(dT, X[1]) + np.outer(dT ** 2, X[2]) + np.outer(dT ** 3, X[3])
    return tau, None


def _series_of(kind, topic, mid, d, params, power, raw_topics, label_units):
    t = np.asarray(d.data["timestamp"], dtype=float) * 1e-6
    xyz = np.column_stack([np.asarray(d.data[a], dtype=float) for a in ("x", "y", "z")])
    dev = int(d.data["device_id"][0]) if "device_id" in d.data else None
    driver_cal = "x_raw" in d.data
    if not driver_cal and not raw_topics:
        raise _Refused(f"{topic} {mid}: this PX4 version is not known to spherecal: the log has neither the "
                       "parameters of PX4's sensor_calibration library (CAL_MAGn_PRIO / CAL_MAGn_EN) nor x_raw fields, "
                       "so whether the driver calibrated these readings cannot be told")
    slot = calibration_slot(params, kind, dev)
    notes = []
    if slot is None:
        if driver_cal:
            raise _Refused(f"{topic} {mid} was calibrated by the driver (PX4 1.10 and older, {DRIVER_SOURCE}) and no "
                           f"CAL_{'MAG' if kind == 'magnetometer' else 'ACC'}n_ID equals its device id {dev}: the "
                           "calibration cannot be undone")
        xyz_raw, vc, logged = xyz, None, "raw"
        how = f"{topic} {mid} is raw (sensor frame); no calibration slot holds its device id {dev}"
    else:
        N = _names(kind, slot)
        M = _matrix(params, N, t, kind)
        o = np.column_stack([params.at(N[f"{a}OFF"], t, 0.0) for a in "XYZ"])
        if kind == "magnetometer":
            ext = bool(d.data["is_external"][0]) if "is_external" in d.data else params.get(N["ROT"], -1) >= 0
            rot = params.get(N["ROT"], -1)
            if ext and rot is not None and rot >= 0:
                try:
                    R = level_trim(params) @ rotations.preset("px4", int(rot))
                except KeyError:
                    R = np.eye(3)
                    notes.append(f"{N['ROT']} = {int(rot)} is not a rotation spherecal knows: the rotation is ignored")
            else:
                R = board_rotation(params)
                if R is None:
                    R = np.eye(3)
        else:
            ext, rot = False, None
            R = board_rotation(params) if board_rotation(params) is not None else np.eye(3)
        comp, power_comp = None, False
        if kind == "magnetometer" and not driver_cal:
            c = np.column_stack([params.at(N[f"{a}COMP"], t, 0.0) for a in "XYZ"])
            typ = params.get("CAL_MAG_COMP_TYP", 0) or 0
            if typ and np.any(c != 0):
                if power is None or typ not in power:
                    raise _Refused(f"CAL_MAG_COMP_TYP = {int(typ)} with {N['XCOMP']} set, but the log holds no "
                                   "throttle or battery current to undo the power compensation with")
                pt, pv = power[typ]
                comp = c * interp(pt, pv, t)[:, None]
            power_comp = comp is not None
            tau, why = thermal_offsets(params, dev, d.data.get("temperature"), t)
            if why:
                notes.append(f"{topic} {mid}: {why}")
            if tau is not None:  # kept like the power compensation: the vehicle goes on subtracting it
                comp = (comp if comp is not None else 0.0) - tau
                notes.append(f"{topic} {mid}: the vehicle's thermal offset (TC_M_ENABLE, {THERMAL_SOURCE}; "
                             f"{float(np.abs(tau).max()):.4g} gauss at most over the log) is kept: taken off the raw "
                             "readings before the fit, as the vehicle does")
        offset = o - (comp if comp is not None else 0.0)
        if driver_cal:
            # x = (r k - o) .* s  ->  r k = x ./ s + o (the matrix is diagonal then)
            s = np.einsum("nii->ni", M)
            s[s == 0] = 1.0
            xyz_raw = xyz / s + o
            logged = "corrected"
            how = (f"{topic} {mid} was calibrated by the driver (PX4 1.10 and older); undone with "
                   f"CAL_{'MAG' if kind == 'magnetometer' else 'ACC'}{slot}_*OFF/SCALE (slot matched by device id {dev})")
            src = DRIVER_SOURCE
        else:
            xyz_raw = xyz
            logged = "raw"
            how = (f"{topic} {mid} is raw (sensor frame); the vehicle's calibration is "
                   f"CAL_{'MAG' if kind == 'magnetometer' else 'ACC'}{slot}_* (slot matched by device id {dev})")
            src = MAG_SOURCE if kind == "magnetometer" else ACC_SOURCE
        pn = {v: params.get(v) for k, v in N.items() if k != "ID" and k != "ROT" and params.get(v) is not None}
        if kind == "magnetometer" and params.get("CAL_MAG_COMP_TYP") is not None:
            pn["CAL_MAG_COMP_TYP"] = params.get("CAL_MAG_COMP_TYP")
        formula = ("h = R * S * ((raw + power * COMP) - OFF)" if kind == "magnetometer"
                   else "a = R * ((raw - OFF) .* SCALE)")
        vc = VehicleCorrection("px4", "compass" if kind == "magnetometer" else "accelerometer", slot, offset, M,
                               np.zeros_like(xyz), R, pn, formula, src,
                               orientation=None if rot is None or rot < 0 else int(rot), external=ext)
        changes = params.changes([v for k, v in N.items() if k not in ("ID", "ROT")])
        if changes:
            notes.append(f"{topic} {mid}: the calibration parameters change during the log ({len(changes)} changes): "
                         "each reading is undone with the values in effect at its time")
        series_comp = None
        if comp is not None:
            series_comp = comp
        if power_comp:
            notes.append(f"{topic} {mid}: the vehicle's power compensation (CAL_MAG_COMP_TYP, {N['XCOMP']}..) is kept: "
                         "it is applied to the raw readings before the fit")
        return LogSeries(kind, mid, topic, label_units, xyz_raw, t, logged, how, vehicle=vc, compensation=series_comp,
                         device_id=dev, frame="sensor frame", notes=tuple(notes), metadata={"slot": slot})
    return LogSeries(kind, mid, topic, label_units, xyz_raw, t, logged, how, device_id=dev, frame="sensor frame",
                     notes=tuple(notes))


def _quat_to_euler(q):
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.degrees(np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)))
    pitch = np.degrees(np.arcsin(np.clip(2 * (w * y - z * x), -1, 1)))
    yaw = np.degrees(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
    return roll, pitch, yaw


def load_ulog(path, params_file: ParamTimeline | None = None) -> LogContents:
    try:
        from pyulog import ULog
    except ImportError:
        need("pyulog")
    try:
        ulog = ULog(str(path), message_name_filter_list=TOPICS)
    except Exception as exc:  # pyulog raises plain exceptions on broken files
        raise InputError(f"{path}: not a readable PX4 ULog file ({exc})") from exc
    params = ParamTimeline(source="the log's parameters")
    for name, v in ulog.initial_parameters.items():
        params.add(name, -math.inf, v)
    for ts, name, v in ulog.changed_parameters:
        params.add(name, ts * 1e-6, v)
    if params_file is not None:
        params = params.merged_under(params_file) if len(params) else params_file
    info = ulog.msg_info_dict
    firmware = None
    rel = info.get("ver_sw_release")
    if isinstance(rel, int) and rel:
        firmware = f"PX4 v{(rel >> 24) & 0xFF}.{(rel >> 16) & 0xFF}.{(rel >> 8) & 0xFF}"
    elif info.get("ver_sw"):
        firmware = f"PX4 {str(info['ver_sw'])[:10]}"
    have = {}
    counts = {}
    for d in ulog.data_list:
        have.setdefault(d.name, {})[d.multi_id] = d
        counts[f"{d.name}[{d.multi_id}]"] = len(d.data["timestamp"])
    raw_topics = any(params.get(f"CAL_{k}0_{p}") is not None for k in ("MAG", "ACC") for p in ("PRIO", "EN"))
    # power for CAL_MAG_COMP_TYP: 1 throttle, 2 battery 0 current, 3 battery 1 current (only while armed)
    power = {}
    armed = None
    if "vehicle_status" in have and "arming_state" in have["vehicle_status"][0].data:
        vs = have["vehicle_status"][0].data
        armed = (np.asarray(vs["timestamp"], float) * 1e-6, (np.asarray(vs["arming_state"]) == 2).astype(float))

    def gated(t, v):
        if armed is None:
            return t, v
        return t, v * (interp(armed[0], armed[1], t) > 0.5)

    if "actuator_controls_0" in have and "control[3]" in have["actuator_controls_0"][0].data:
        a = have["actuator_controls_0"][0].data
        power[1] = gated(np.asarray(a["timestamp"], float) * 1e-6, np.asarray(a["control[3]"], float))
    current = throttle = None
    if 1 in power:
        throttle = power[1]
    for mid, typ in ((0, 2), (1, 3)):
        if "battery_status" in have and mid in have["battery_status"]:
            b = have["battery_status"][mid].data
            if "current_a" in b:  # the power of types 2 and 3 is the current in kA (VehicleMagnetometer::Run)
                power[typ] = gated(np.asarray(b["timestamp"], float) * 1e-6, np.asarray(b["current_a"], float) * 1e-3)
                if mid == 0:
                    current = (np.asarray(b["timestamp"], float) * 1e-6, np.asarray(b["current_a"], float))
    series, refused, sources, motion, notes = {}, {}, [], [], []
    for kind, topic, unit in (("magnetometer", "sensor_mag", "gauss"), ("accelerometer", "sensor_accel", "m/s^2")):
        for mid, d in sorted(have.get(topic, {}).items()):
            if not all(a in d.data for a in ("x", "y", "z")):
                continue
            key = (kind, mid)
            try:
                s = _series_of(kind, topic, mid, d, params, power, raw_topics, unit)
                series[key] = s
                status, usable, logged = s.how, True, s.logged
            except _Refused as exc:
                refused[key] = str(exc)
                status, usable, logged = f"cannot be undone: {exc}", False, "corrected"
            rate, dur = rate_and_duration(np.asarray(d.data["timestamp"], float) * 1e-6)
            dev = int(d.data["device_id"][0]) if "device_id" in d.data else None
            sources.append(Source(kind, mid, topic, len(d.data["timestamp"]), rate, dur, unit, logged, status, usable,
                                  dev))
    calibrated = [("magnetometer", "vehicle_magnetometer", ("magnetometer_ga[0]", "magnetometer_ga[1]",
                                                            "magnetometer_ga[2]"), "gauss"),
                  ("magnetometer", "sensor_combined", ("magnetometer_ga[0]", "magnetometer_ga[1]",
                                                       "magnetometer_ga[2]"), "gauss"),
                  ("accelerometer", "sensor_combined", ("accelerometer_m_s2[0]", "accelerometer_m_s2[1]",
                                                        "accelerometer_m_s2[2]"), "m/s^2")]
    for kind, topic, fields, unit in calibrated:
        for _mid, d in sorted(have.get(topic, {}).items()):
            if not all(f in d.data for f in fields):
                continue
            t = np.asarray(d.data["timestamp"], float) * 1e-6
            rate, dur = rate_and_duration(t)
            why = (f"{topic}.{fields[0][:-3]} holds calibrated readings in the vehicle frame (PX4 src/modules/sensors "
                   f"applies CAL_{'MAG' if kind == 'magnetometer' else 'ACC'}n_*, the rotation and the choice between "
                   "sensors); spherecal does not fit them because the calibration cannot be undone reliably; "
                   + (CALIBRATED_HELP if kind == "magnetometer" else "log sensor_accel (raw) instead"))
            sources.append(Source(kind, None, topic, len(t), rate, dur, unit, "corrected", why, False))
            # a calibrated topic stands in only when the log has no raw topic of that sensor
            if not any(k[0] == kind for k in list(series) + list(refused)):
                refused[(kind, 0)] = why
    if "sensor_combined" in have:
        sc = have["sensor_combined"][0].data
        if all(f"gyro_rad[{i}]" in sc for i in range(3)):
            t = np.asarray(sc["timestamp"], float) * 1e-6
            g = np.column_stack([sc[f"gyro_rad[{i}]"] for i in range(3)]).astype(float)
            acc = (np.column_stack([sc[f"accelerometer_m_s2[{i}]"] for i in range(3)]).astype(float)
                   if all(f"accelerometer_m_s2[{i}]" in sc for i in range(3)) else None)
            motion.append(Motion(0, t, g, acc, "sensor_combined"))
            rate, dur = rate_and_duration(t)
            sources.append(Source("gyroscope", 0, "sensor_combined", len(t), rate, dur, "rad/s", "corrected",
                                  "vehicle frame (used for the mounting orientation)"))
    attitude = None
    if "vehicle_attitude" in have:
        va = have["vehicle_attitude"][0].data
        if all(f"q[{i}]" in va for i in range(4)):
            t = np.asarray(va["timestamp"], float) * 1e-6
            q = np.column_stack([va[f"q[{i}]"] for i in range(4)]).astype(float)
            attitude = (t, *_quat_to_euler(q))
            rate, dur = rate_and_duration(t)
            sources.append(Source("attitude", None, "vehicle_attitude", len(t), rate, dur, "deg", "as logged",
                                  "used for tilt-compensated headings"))
    for label, ser, nm in (("current", current, "battery_status"), ("throttle", throttle, "actuator_controls_0")):
        if ser is not None:
            rate, dur = rate_and_duration(ser[0])
            sources.append(Source(label, None, nm, len(ser[0]), rate, dur, "A" if label == "current" else "0..1",
                                  "as logged", "used for power compensation and the compass comparison"))
    if not sources:
        raise InputError(f"{path}: no magnetometer or accelerometer topic (expected one of sensor_mag, sensor_accel, "
                         "vehicle_magnetometer, sensor_combined)")
    return LogContents(str(path), "ulog", "px4", firmware, tuple(sources), series, refused, tuple(motion), attitude,
                       current, throttle, params, tuple(notes), counts)
