"""Writers of real log formats for tests, from each format's definition, and a synthetic vehicle.

* DataFlash (ArduPilot ``.bin``): FMT records describing every message, then the messages, byte
  for byte as ``AP_Logger`` writes them (header A3 95, type id, packed fields).
* ULog (PX4 ``.ulg``): the file header, F/I/P/A messages of the definitions section and D (and
  changed P) messages of the data section, as in the ULog file format documentation.
* MAVLink telemetry (``.tlog``): pymavlink's own packer, each packet preceded by its big-endian
  8-byte time in microseconds.
* ROS bags: rosbags' writers (see the tests).

The vehicle: a smooth random rotation (sum of sinusoids in each body rate), integrated exactly as
:func:`spherecal.sensors.orientation.integrate_gyro` does, the Earth's field and gravity in the
world frame, and sensors with a known distortion.
"""

from __future__ import annotations

import struct

import numpy as np

from spherecal.sensors.orientation import integrate_gyro

FIELD_W = np.array([0.22, 0.02, -0.52])  # gauss, world NED (southern hemisphere-like: field up)
FIELD_W = FIELD_W / np.linalg.norm(FIELD_W) * 0.55
GRAVITY = 9.80665


def vehicle(seconds=150.0, fs=100.0, seed=0, amplitude=1.2):
    """(t, body rates rad/s, R body->world) of a vehicle turned through every attitude."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds, 1.0 / fs)
    w = np.zeros((len(t), 3))
    for j in range(3):
        for _ in range(5):
            f = rng.uniform(0.02, 0.3)
            w[:, j] += rng.uniform(0.3, 1.0) * amplitude * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    return t, w, integrate_gyro(t, w)


def body_field(R, field_w=FIELD_W):
    """The world field in the body frame at each attitude."""
    return np.einsum("nji,j->ni", R, field_w)


def body_specific_force(R):
    """What a still accelerometer reads (NED, z down: -g along z when level)."""
    return np.einsum("nji,j->ni", R, np.array([0.0, 0.0, -GRAVITY]))


# ---------------------------------------------------------------- DataFlash
_DF = {"B": "B", "b": "b", "h": "h", "H": "H", "i": "i", "I": "I", "f": "f", "d": "d", "Q": "Q", "q": "q",
       "n": "4s", "N": "16s", "Z": "64s", "M": "B", "c": "h", "C": "H", "e": "i", "E": "I", "L": "i"}


class DataFlash:
    """A DataFlash log by the format's definition."""

    def __init__(self):
        self.out = bytearray()
        self.types = {}
        self._define("FMT", 0x80, "BBnNZ", "Type,Length,Name,Format,Columns")

    def _define(self, name, tid, fmt, cols):
        length = 3 + struct.calcsize("<" + "".join(_DF[c] for c in fmt))
        self.types[name] = (tid, "<" + "".join(_DF[c] for c in fmt))
        self.out += b"\xa3\x95\x80" + struct.pack("<BB4s16s64s", tid, length, name.encode(), fmt.encode(), cols.encode())

    def define(self, name, fmt, cols):
        self._define(name, 0x81 + len(self.types) - 1, fmt, cols)

    def write(self, name, *values):
        tid, st = self.types[name]
        vals = [v.encode() if isinstance(v, str) else v for v in values]
        self.out += b"\xa3\x95" + bytes([tid]) + struct.pack(st, *vals)

    def save(self, path):
        path.write_bytes(bytes(self.out))
        return path


def ap_matrix(dia, odi):
    return np.array([[dia[0], odi[0], odi[1]], [odi[0], dia[1], odi[2]], [odi[1], odi[2], dia[2]]])


def trunc16(v):
    return np.trunc(np.asarray(v, dtype=float)).astype(int)


# ---------------------------------------------------------------- ULog
_UL = {"uint64_t": "Q", "int64_t": "q", "uint32_t": "I", "int32_t": "i", "uint16_t": "H", "int16_t": "h",
       "uint8_t": "B", "int8_t": "b", "float": "f", "double": "d", "bool": "?"}


class ULog:
    """A ULog file by the format's definition (version 1, no appended data)."""

    def __init__(self, t0_us=1_000_000):
        self.head = bytearray(b"ULog\x01\x12\x35\x01" + struct.pack("<Q", t0_us))
        self.defs = bytearray()
        self.data = bytearray()
        self.formats = {}
        self.subs = {}

    @staticmethod
    def _msg(kind, payload):
        return struct.pack("<HB", len(payload), ord(kind)) + payload

    def info(self, key, value):
        if isinstance(value, str):
            k = f"char[{len(value)}] {key}".encode()
            v = value.encode()
        else:
            k = f"uint32_t {key}".encode()
            v = struct.pack("<I", int(value))
        self.defs += self._msg("I", bytes([len(k)]) + k + v)

    def _param_bytes(self, name, value):
        if isinstance(value, int) and not isinstance(value, bool):
            k = f"int32_t {name}".encode()
            v = struct.pack("<i", value)
        else:
            k = f"float {name}".encode()
            v = struct.pack("<f", float(value))
        return bytes([len(k)]) + k + v

    def param(self, name, value):
        self.defs += self._msg("P", self._param_bytes(name, value))

    def change_param(self, name, value):
        """A parameter changed during the log (a P message in the data section)."""
        self.data += self._msg("P", self._param_bytes(name, value))

    def topic(self, name, fields):
        """fields: list of (type, name)."""
        self.formats[name] = fields
        text = f"{name}:" + "".join(f"{t} {n};" for t, n in fields)
        self.defs += self._msg("F", text.encode())

    def subscribe(self, name, multi_id=0):
        msg_id = len(self.subs)
        self.subs[(name, multi_id)] = msg_id
        self.data += self._msg("A", struct.pack("<BH", multi_id, msg_id) + name.encode())
        return msg_id

    def write(self, name, multi_id, values: dict):
        msg_id = self.subs[(name, multi_id)]
        fmt = "<" + "".join(_UL[t.split("[")[0]] * (int(t.split("[")[1][:-1]) if "[" in t else 1)
                            for t, _ in self.formats[name])
        vals = []
        for t, n in self.formats[name]:
            v = values[n]
            if "[" in t:
                vals.extend(v)
            else:
                vals.append(v)
        self.data += self._msg("D", struct.pack("<H", msg_id) + struct.pack(fmt, *vals))

    def save(self, path):
        path.write_bytes(bytes(self.head + self.defs + self.data))
        return path


# ---------------------------------------------------------------- MAVLink telemetry
class TLog:
    def __init__(self):
        from pymavlink.dialects.v20 import ardupilotmega as mav

        self.mav = mav
        self.link = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        self.out = bytearray()

    def write(self, t_s, msg):
        self.out += struct.pack(">Q", int(1.7e15 + t_s * 1e6)) + msg.pack(self.link)

    def save(self, path):
        path.write_bytes(bytes(self.out))
        return path


def attitude(R):
    """(roll, pitch, yaw) in degrees of body -> NED rotations."""
    roll = np.degrees(np.arctan2(R[:, 2, 1], R[:, 2, 2]))
    pitch = np.degrees(-np.arcsin(np.clip(R[:, 2, 0], -1, 1)))
    yaw = np.degrees(np.arctan2(R[:, 1, 0], R[:, 0, 0])) % 360
    return roll, pitch, yaw


def compass_params(slot, ofs, dia=(1, 1, 1), odi=(0, 0, 0), mot=(0, 0, 0), scale=None, orient=0, external=1,
                   dev_id=None):
    n = "" if slot == 0 else str(slot + 1)
    p = {}
    for a, v in zip("XYZ", ofs):
        p[f"COMPASS_OFS{n}_{a}"] = float(v)
    for a, v in zip("XYZ", dia):
        p[f"COMPASS_DIA{n}_{a}"] = float(v)
    for a, v in zip("XYZ", odi):
        p[f"COMPASS_ODI{n}_{a}"] = float(v)
    for a, v in zip("XYZ", mot):
        p[f"COMPASS_MOT{n}_{a}"] = float(v)
    if scale is not None:
        p[f"COMPASS_SCALE{n}"] = float(scale)
    p[f"COMPASS_ORIENT{n}"] = float(orient)
    p["COMPASS_EXTERNAL" if slot == 0 else f"COMPASS_EXTERN{n}"] = float(external)
    p[f"COMPASS_DEV_ID{n}"] = float(dev_id if dev_id is not None else 1000 + slot)
    return p


def ardupilot_log(path, *, style="4", seconds=150.0, mag_hz=20, imu_hz=100, seed=0, compasses=None, params=None,
                  param_changes=(), current=None, motct=0, parm=True, noise_mG=0.7, write_imu=True, still=False,
                  throttle=None, heater=False):
    """A synthetic ArduPilot DataFlash log and its truth.

    compasses: list of dicts with
      'hard' (3,) true hard iron in mG (native frame), 'soft' (3, 3) true soft iron S (native h = S^-1 ...),
      'mount' (3, 3) native -> body rotation, 'mot_true' (3,) interference in mG/A (native frame),
      'params' the vehicle's COMPASS_* for that slot (compass_params), 'prio_slot' which slot it is.
    param_changes: (time_s, name, value) applied from that time on (written as PARM with TimeUS; style 4).
    throttle: a function of time giving the throttle 0..1, logged as CTUN.ThO (style 4, float) or as
      Copter 3.3's CTUN.ThrOut (int16 0..1000, ``ArduCopter/Log.pde`` log_Control_Tuning); with motct=1
      'mot_true' is the interference per unit of throttle.
    Returns (path, truth) with truth['raw'][i] the raw readings in ArduPilot's sense at the MAG times.
    """
    rng = np.random.default_rng(seed)
    t, w, R = vehicle(seconds, imu_hz, seed)
    if still:
        w[:] = 0.0
        R[:] = np.eye(3)
    hb = body_field(R) * 1000.0  # mG
    fb = body_specific_force(R)
    step = int(round(imu_hz / mag_hz))
    mi = np.arange(0, len(t), step)
    tm = t[mi] + 0.5  # the log starts half a second after boot
    ti = t + 0.5
    amps = np.zeros(len(tm)) if current is None else np.asarray(current(tm), dtype=float)
    thr = np.zeros(len(tm)) if throttle is None else np.asarray(throttle(tm), dtype=float)
    driver = thr if motct == 1 else amps  # what the interference follows
    allp = {"AHRS_ORIENTATION": 0.0, "COMPASS_MOTCT": float(motct), "INS_ACCOFFS_X": 0.1, "INS_ACCOFFS_Y": -0.2,
            "INS_ACCOFFS_Z": 0.3, "INS_ACCSCAL_X": 1.01, "INS_ACCSCAL_Y": 0.99, "INS_ACCSCAL_Z": 1.0}
    for c in compasses:
        allp.update(c["params"])
    allp.update(params or {})
    changes = sorted(param_changes)

    def value(name, times):
        v = np.full(len(times), allp.get(name, 0.0), dtype=float)
        for tc, n, val in changes:
            if n == name:
                v[times >= tc] = val
        return v

    df = DataFlash()
    new = style == "4"
    if new:
        df.define("PARM", "QNff", "TimeUS,Name,Value,Default")
        df.define("MAG", "QBhhhhhhhhhBI", "TimeUS,I,MagX,MagY,MagZ,OfsX,OfsY,OfsZ,MOX,MOY,MOZ,Health,S")
        df.define("IMU", "QBffffff", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ")
        df.define("BAT", "QBfff", "TimeUS,Inst,Volt,VoltR,Curr")
        df.define("ATT", "Qfff", "TimeUS,Roll,Pitch,Yaw")
        df.define("MSG", "QZ", "TimeUS,Message")
        df.define("CTUN", "Qfff", "TimeUS,ThI,ABst,ThO")
        df.write("MSG", 0, "ArduCopter V4.5.7 (2a3dc4b7)")
        if heater:  # IMU_heater.cpp logs the board heater at 1 Hz
            df.define("HEAT", "Qfffff", "TimeUS,Temp,Targ,P,I,Out")
            df.write("HEAT", 1000, 45.0, 45.0, 1.0, 0.5, 35.0)
    else:
        df.define("PARM", "Nf", "Name,Value")
        for k in range(len(compasses)):
            df.define("MAG" if k == 0 else f"MAG{k + 1}", "IhhhhhhhhhB",
                      "TimeMS,MagX,MagY,MagZ,OfsX,OfsY,OfsZ,MOfsX,MOfsY,MOfsZ,Health")
        df.define("IMU", "IffffffIIf", "TimeMS,GyrX,GyrY,GyrZ,AccX,AccY,AccZ,ErrG,ErrA,Temp")
        df.define("CURR", "IhhhHfh", "TimeMS,Throttle,Volt,Curr,Vcc,CurrTot,Volt2")
        df.define("ATT", "IccccCCCC", "TimeMS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw")
        df.define("MSG", "Z", "Message")
        df.define("CTUN", "Ihhhffecchh", "TimeMS,ThrIn,AngBst,ThrOut,DAlt,Alt,BarAlt,DSAlt,SAlt,DCRt,CRt")
        df.write("MSG", "APM:Copter V3.3-dev (ae3192b8)")
    if parm:
        for name, v in sorted(allp.items()):
            if new:
                df.write("PARM", 100, name, v, v)
            else:
                df.write("PARM", name, v)
    truth = {"raw": [], "time": tm, "R": R[mi], "t_imu": ti, "gyro": w, "field": [], "logged": []}
    logged = []
    from spherecal import rotations

    for k, c in enumerate(compasses):
        slot = c.get("prio_slot", k)
        n = "" if slot == 0 else str(slot + 1)
        native = (hb[mi] @ c.get("mount", np.eye(3))) @ np.linalg.inv(c.get("soft", np.eye(3))).T
        native = native + np.asarray(c.get("hard", np.zeros(3))) + np.outer(driver, c.get("mot_true", np.zeros(3)))
        native = native + rng.normal(0, noise_mG, native.shape)
        orient = value(f"COMPASS_ORIENT{n}", tm)
        Ro = np.stack([rotations.preset("ardupilot", int(o)) for o in orient])
        raw = np.einsum("nij,nj->ni", Ro, native)
        ofs = np.column_stack([value(f"COMPASS_OFS{n}_{a}", tm) for a in "XYZ"])
        dia = np.column_stack([value(f"COMPASS_DIA{n}_{a}", tm) for a in "XYZ"])
        odi = np.column_stack([value(f"COMPASS_ODI{n}_{a}", tm) for a in "XYZ"])
        mot = np.column_stack([value(f"COMPASS_MOT{n}_{a}", tm) for a in "XYZ"])
        scale = value(f"COMPASS_SCALE{n}", tm)
        scale = np.where((scale >= 1 / 1.5) & (scale <= 1.5), scale, 1.0) if new else np.ones(len(tm))
        x = amps if motct == 2 else (np.round(thr * 1000) / 1000 if not new else thr) if motct == 1 else np.zeros(len(tm))
        motor = mot * x[:, None] * (value("COMPASS_MOTCT", tm) > 0)[:, None]
        f = np.empty_like(raw)
        for i in range(len(tm)):
            M = ap_matrix(dia[i], odi[i])
            f[i] = (M @ (scale[i] * (raw[i] + ofs[i])) + motor[i]) if new else (M @ (raw[i] + ofs[i] + motor[i]))
        truth["raw"].append(raw)
        truth["field"].append(f)
        logged.append((trunc16(f), trunc16(ofs), trunc16(motor)))
    truth["logged"] = [row[0] for row in logged]
    # interleave the records in time, as the logger does
    events = []
    for i, tt in enumerate(tm):
        for k in range(len(compasses)):
            events.append((tt, 1, k, i))
        events.append((tt, 2, 0, i))
    if write_imu:
        for j in range(len(ti)):
            events.append((ti[j], 0, 0, j))
    for tc, name, val in changes:
        events.append((tc + 0.5 - 0.5, -1, name, val))  # the change is recorded when it happens
    events.sort(key=lambda e: (e[0], e[1]))
    acc_true = fb / np.array([1.01, 0.99, 1.0]) + np.array([0.1, -0.2, 0.3])  # sensor's raw, INS perfect
    roll, pitch, yaw = attitude(R[mi])
    for tt, kind, a, b in events:
        us = int(round(tt * 1e6))
        if kind == -1:
            df.write("PARM", us, a, b, b) if new else df.write("PARM", a, b)
        elif kind == 0:
            acc = (acc_true[b] - np.array([0.1, -0.2, 0.3])) * np.array([1.01, 0.99, 1.0])
            if new:
                df.write("IMU", us, 0, *w[b], *acc)
            else:
                df.write("IMU", us // 1000, *w[b], *acc, 0, 0, 25.0)
        elif kind == 1:
            fl, of, mo = logged[a]
            if new:
                df.write("MAG", us, a, *fl[b], *of[b], *mo[b], 1, us)
            else:
                df.write("MAG" if a == 0 else f"MAG{a + 1}", us // 1000, *fl[b], *of[b], *mo[b], 1)
        else:
            if new:
                df.write("BAT", us, 0, 16.0, 16.0, float(amps[b]))
                if throttle is not None:
                    df.write("CTUN", us, float(thr[b]), 0.0, float(thr[b]))
                df.write("ATT", us, roll[b], pitch[b], yaw[b])
            else:
                df.write("CURR", us // 1000, int(round(thr[b] * 1000)), 1600, int(round(amps[b] * 100)), 5000, 0.0, 0)
                if throttle is not None:
                    df.write("CTUN", us // 1000, 0, 0, int(round(thr[b] * 1000)), 0.0, 0.0, 0, 0, 0, 0, 0)
                df.write("ATT", us // 1000, 0, int(round(roll[b] * 100)), 0, int(round(pitch[b] * 100)),
                         int(round(yaw[b] * 100)), int(round(yaw[b] * 100)), 0, 0)
    truth["acc_raw"] = acc_true
    return df.save(path), truth
