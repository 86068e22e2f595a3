r"""MAVLink telemetry logs (``.tlog``: each packet preceded by its 8-byte big-endian time in µs, as
written by Mission Planner, QGroundControl and MAVProxy).

ArduPilot sends the *corrected* compass field (``GCS_MAVLINK::send_raw_imu`` and
``send_scaled_imu``, ``libraries/GCS_MAVLink/GCS_Common.cpp``):

=============  =====================================  ===========================================
message        fields                                 content
=============  =====================================  ===========================================
RAW_IMU        xmag, ymag, zmag (mGauss, int16)        compass 0 ``compass.get_field(0)``: corrected
SCALED_IMU2    xmag.. / SCALED_IMU3 xmag..             compass 1 / 2, corrected
RAW_IMU        xacc.. (milli-g), xgyro.. (mrad/s)      IMU 0, corrected, vehicle frame
SENSOR_OFFSETS mag_ofs_x.. (int16)                     COMPASS_OFS of compass 0 in use (a check)
PARAM_VALUE    param_id, param_value                   the parameters, when the ground station read them
=============  =====================================  ===========================================

The corrections are undone with the parameters of the ``PARAM_VALUE`` messages by the formulas of
:mod:`.ardupilot` (eqs. 1-3 there); a telemetry log without them is refused (exit 2) unless
``--params FILE`` gives them. The magnetometer fields of the ``int16`` messages are truncated
toward zero like the DataFlash ones. Motor compensation uses ``SYS_STATUS.current_battery``
(10 mA units) or ``VFR_HUD.throttle`` (%).

PX4 sends calibrated, rotated readings of the selected sensor (``HIGHRES_IMU``, ``SCALED_IMU*``):
they are refused, with the advice to record a ULog.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np

from ...errors import InputError
from .ardupilot import PrintCounter, CorrectionUnknown, accel_correction, compass_correction, compass_names, compass_slot, \
    motor_after_matrix, parse_version, undo, COMPASS_SOURCE
from .common import (LogContents, LogSeries, Motion, ParamTimeline, Source, detruncate, interp, looks_like_tlog, need,
                     rate_and_duration)

MAG_MESSAGES = {"RAW_IMU": 0, "SCALED_IMU2": 1, "SCALED_IMU3": 2}
_TYPES = ["HEARTBEAT", "RAW_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "HIGHRES_IMU", "SENSOR_OFFSETS",
          "PARAM_VALUE", "SYS_STATUS", "VFR_HUD", "ATTITUDE", "STATUSTEXT", "AUTOPILOT_VERSION"]
MAV_AUTOPILOT = {3: "ardupilot", 12: "px4"}


def load_tlog(path, params_file: ParamTimeline | None = None) -> LogContents:
    try:
        from pymavlink import mavutil
    except ImportError:
        need("pymavlink")
    with open(path, "rb") as fh:
        if not looks_like_tlog(fh.read(16)):
            raise InputError(f"{path}: not a MAVLink telemetry log (.tlog: an 8-byte time, then a MAVLink packet)")
    noise = PrintCounter()
    params = ParamTimeline(source="the log's PARAM_VALUE messages")
    rows: dict[str, list] = {}
    counts: dict[str, int] = {}
    autopilot = None
    firmware = None
    t0 = None
    with contextlib.redirect_stdout(noise):
        try:
            conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega", notimestamps=False)
        except Exception as exc:
            raise InputError(f"{path}: not a readable MAVLink telemetry log ({exc})") from exc
        while True:
            try:
                m = conn.recv_match(type=_TYPES)
            except Exception as exc:
                raise InputError(f"{path}: the telemetry log is broken ({exc})") from exc
            if m is None:
                break
            name = m.get_type()
            if name == "BAD_DATA":
                continue
            counts[name] = counts.get(name, 0) + 1
            t = float(getattr(m, "_timestamp", 0.0))
            if t0 is None:
                t0 = t
            t -= t0
            if name == "HEARTBEAT":
                if getattr(m, "type", None) == 6:  # a ground station's own heartbeat
                    continue
                ap = MAV_AUTOPILOT.get(getattr(m, "autopilot", None))
                if ap and autopilot is None:
                    autopilot = ap
            elif name == "PARAM_VALUE":
                pid = m.param_id.decode(errors="replace") if isinstance(m.param_id, bytes) else str(m.param_id)
                params.add(pid.rstrip("\x00"), t, m.param_value)
            elif name == "STATUSTEXT" and firmware is None:
                text = m.text.decode(errors="replace") if isinstance(m.text, bytes) else str(m.text)
                if parse_version(text) is not None and "V" in text:
                    firmware = text.rstrip("\x00").strip()
            else:
                rows.setdefault(name, []).append((t, m))
    if params_file is not None:
        params = params.merged_under(params_file) if len(params) else params_file
    notes = []
    if noise.lines:
        notes.append(f"{path}: pymavlink resynchronised {noise.lines} times on corrupt bytes")
    current = throttle = attitude = None
    if rows.get("SYS_STATUS"):
        cur = [(t, m.current_battery / 100.0) for t, m in rows["SYS_STATUS"] if m.current_battery >= 0]
        if cur:
            a = np.array(cur)
            current = (a[:, 0], a[:, 1])
    if rows.get("VFR_HUD"):
        a = np.array([(t, m.throttle / 100.0) for t, m in rows["VFR_HUD"]])
        throttle = (a[:, 0], a[:, 1])
    if rows.get("ATTITUDE"):
        a = np.array([(t, math.degrees(m.roll), math.degrees(m.pitch), math.degrees(m.yaw)) for t, m in rows["ATTITUDE"]])
        attitude = (a[:, 0], a[:, 1], a[:, 2], a[:, 3])
    series, refused, sources, motion = {}, {}, [], []
    if autopilot == "px4" or (autopilot is None and rows.get("HIGHRES_IMU") and not rows.get("RAW_IMU")):
        why = ("PX4 sends calibrated, rotated readings of the selected sensor over MAVLink (HIGHRES_IMU, "
               "SCALED_IMU*); they cannot be undone: record a ULog with sensor_mag (the sensor-comparison logging "
               "profile, SDLOG_PROFILE bit 6) instead")
        for name in ("HIGHRES_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "RAW_IMU"):
            if rows.get(name):
                ts = np.array([t for t, _ in rows[name]])
                rate, dur = rate_and_duration(ts)
                sources.append(Source("magnetometer", None, name, len(ts), rate, dur, "gauss", "corrected", why, False))
        refused[("magnetometer", 0)] = why
        refused[("accelerometer", 0)] = why
        return LogContents(str(path), "tlog", "px4", firmware, tuple(sources), series, refused, (), attitude, current,
                           throttle, params, tuple(notes), counts)
    version = parse_version(firmware)
    after, why_order = motor_after_matrix(version, params)
    offsets_msg = rows.get("SENSOR_OFFSETS", [])
    for name, inst in MAG_MESSAGES.items():
        r = rows.get(name)
        if not r:
            continue
        t = np.array([x[0] for x in r])
        f = np.array([(m.xmag, m.ymag, m.zmag) for _, m in r], dtype=float)
        if not np.any(f):
            continue  # the vehicle has no such compass (the fields are zero)
        key = ("magnetometer", inst)
        rate, dur = rate_and_duration(t)
        try:
            if not len(params):
                raise CorrectionUnknown("the log holds no PARAM_VALUE messages (the ground station did not read the parameters "
                               "while recording)")
            logged_ofs = None
            if inst == 0 and offsets_msg:
                ot = np.array([x[0] for x in offsets_msg])
                ov = np.array([(m.mag_ofs_x, m.mag_ofs_y, m.mag_ofs_z) for _, m in offsets_msg], dtype=float)
                idx = np.clip(np.searchsorted(ot, t, side="right") - 1, 0, None)
                logged_ofs = ov[idx]
            slot, slot_how = compass_slot(params, inst, logged_ofs, t)
            motct = params.at("COMPASS_MOTCT", t, 0.0)
            x = None
            if np.any(motct == 2) and current is not None:
                x = interp(current[0], current[1], t)
            elif np.any(motct == 1) and throttle is not None:
                x = interp(throttle[0], throttle[1], t)
            vc, vnotes = compass_correction(params, slot, t, x, motor_after=after, logged_ofs=logged_ofs, label=name)
            raw = undo(vc, detruncate(f))
            comp = None
            if np.any(vc.added != 0):
                comp = np.linalg.solve(vc.matrix, vc.added[:, :, None])[:, :, 0]
            N = compass_names(slot)
            series[key] = LogSeries("magnetometer", inst, name, "mG", raw, t, "corrected",
                                    f"{name}.xmag is the corrected field ({COMPASS_SOURCE}); undone with "
                                    f"{N['OFS_X'][:-2]}/DIA/ODI from PARAM_VALUE (eq. {'1' if after else '2'}: "
                                    f"{why_order}; slot from {slot_how})", vehicle=vc, compensation=comp,
                                    device_id=None if params.get(N["DEV_ID"]) is None else int(params.get(N["DEV_ID"])),
                                    frame="vehicle frame (COMPASS_ORIENT/AHRS_ORIENTATION applied)",
                                    notes=tuple(vnotes), metadata={"slot": slot, "motor_after_matrix": after})
            status = series[key].how
        except CorrectionUnknown as exc:
            refused[key] = (f"{name} holds the compass field after the autopilot's own correction ({COMPASS_SOURCE}) "
                            f"and {exc}; give the vehicle's parameters with --params FILE (a .param file of the time "
                            "of the flight)")
            status = f"corrected by the autopilot; cannot be undone: {exc}"
        sources.append(Source("magnetometer", inst, name, len(t), rate, dur, "mG", "corrected", status, key in series))
    for name, inst in MAG_MESSAGES.items():
        r = rows.get(name)
        if not r:
            continue
        t = np.array([x[0] for x in r])
        acc = np.array([(m.xacc, m.yacc, m.zacc) for _, m in r], dtype=float) * 9.80665 / 1000.0
        gyr = np.array([(m.xgyro, m.ygyro, m.zgyro) for _, m in r], dtype=float) / 1000.0
        if not np.any(acc):
            continue
        motion.append(Motion(inst, t, gyr, acc, name))
        key = ("accelerometer", inst)
        rate, dur = rate_and_duration(t)
        try:
            if not len(params):
                raise CorrectionUnknown("the log holds no PARAM_VALUE messages")
            vc, vnotes = accel_correction(params, inst, t, label=name)
            # int16 milli-g, truncated toward zero
            raw = undo(vc, detruncate(acc * 1000.0 / 9.80665) * 9.80665 / 1000.0)
            series[key] = LogSeries("accelerometer", inst, name, "m/s^2", raw, t, "corrected",
                                    f"{name}.xacc is corrected; undone with INS_ACC*OFFS/SCAL and AHRS_ORIENTATION",
                                    vehicle=vc, frame="sensor frame (before AHRS_ORIENTATION)", notes=tuple(vnotes))
            status = series[key].how
        except CorrectionUnknown as exc:
            refused[key] = f"{name} holds the corrected acceleration and {exc}; give the parameters with --params FILE"
            status = f"corrected by the autopilot; cannot be undone: {exc}"
        sources.append(Source("accelerometer", inst, name, len(t), rate, dur, "m/s^2", "corrected", status,
                              key in series))
        sources.append(Source("gyroscope", inst, name, len(t), rate, dur, "rad/s", "corrected", "vehicle frame"))
    for label, ser, nm, unit in (("attitude", attitude, "ATTITUDE", "deg"), ("current", current, "SYS_STATUS", "A"),
                                 ("throttle", throttle, "VFR_HUD", "0..1")):
        if ser is not None:
            rate, dur = rate_and_duration(ser[0])
            sources.append(Source(label, None, nm, len(ser[0]), rate, dur, unit, "as logged", "used by the analyses"))
    if not any(s.sensor in ("magnetometer", "accelerometer") for s in sources):
        raise InputError(f"{path}: no RAW_IMU, SCALED_IMU2/3 or HIGHRES_IMU messages in this telemetry log")
    if not len(params):
        notes.append(f"{path}: the log holds no PARAM_VALUE messages: the vehicle's parameters are unknown")
    return LogContents(str(path), "tlog", autopilot or "ardupilot", firmware, tuple(sources), series, refused,
                       tuple(motion), attitude, current, throttle, params, tuple(notes), counts)
