r"""ArduPilot: DataFlash ``.bin`` logs, and the correction formulas the telemetry reader shares.

What the firmware logs (``libraries/AP_Compass/AP_Compass_Backend.cpp``)
    Each compass reading is rotated into the vehicle frame (``rotate_field``: the driver's fixed
    rotation, then COMPASS_ORIENTn for an external compass or AHRS_ORIENTATION for an internal one),
    then corrected (``correct_field``) and stored; ``MAG.MagX`` (``Compass::Write_Compass_instance``,
    ``AP_Compass_logging.cpp``) is that *corrected* field cast to ``int16_t`` (truncated toward
    zero), with the offsets (``OfsX``) and the motor offsets (``MOfsX``/``MOX``) in use beside it.
    With :math:`o` = COMPASS_OFSn, :math:`D` the symmetric matrix of COMPASS_DIAn (diagonal) and
    COMPASS_ODIn (xy, xz, yz; DIA all zero means 1, 1, 1), :math:`s` = COMPASS_SCALEn (applied when
    it lies in [1/1.5, 1.5], ``Compass::have_scale_factor``), :math:`m` = COMPASS_MOTn and :math:`x`
    the throttle (0..1, COMPASS_MOTCT = 1) or the battery current in A (COMPASS_MOTCT = 2):

    .. math:: f = D\,s\,(r + o) + m\,x          \quad\text{(firmware 3.6 and later)}    \qquad (1)
    .. math:: f = D\,(r + o + m\,x)              \quad\text{(3.5 and older, no scale)}   \qquad (2)

    (the firmware moved the motor term after the matrix when per-motor compensation arrived; the
    version comes from the log's ``MSG``/``VER`` messages, else from the presence of
    COMPASS_PMOT_* parameters). The raw reading, in the vehicle frame, is therefore

    .. math:: r = (D s)^{-1} (f - m x) - o \quad\text{or}\quad r = D^{-1} f - o - m x. \qquad (3)

    In spherecal's convention ``corrected = matrix (raw - offset) + added``: matrix :math:`Ds`
    (or :math:`D`), offset :math:`-o`, added :math:`m x` (or :math:`D m x`).

    The logged ``OfsX`` and ``MOfsX`` check the parameters: where they differ from COMPASS_OFS or
    from :math:`m x` (in-flight offset learning, per-motor compensation, parameters set without a
    ``PARM`` record) the logged values are used for those readings and a note says so.

Compass numbering
    ``MAG`` is compass 0, ``MAG2`` 1, ``MAG3`` 2 (firmware 4.x: ``MAG`` with ``I`` = 0, 1, 2). Since
    4.1 the logged instance is the compass's *priority* (``Compass::_get_state_id``): its parameters
    are those of the slot whose COMPASS_DEV_IDn equals COMPASS_PRIOn_ID, which is how the slot is
    found here (and confirmed by the logged offsets).

Accelerometer (``libraries/AP_InertialSensor/AP_InertialSensor_Backend.cpp``,
``_rotate_and_correct_accel``)
    ``IMU.AccX`` is :math:`a = R_b\,((r - o_a) \odot s_a)` with :math:`o_a` = INS_ACCnOFFS,
    :math:`s_a` = INS_ACCnSCAL and :math:`R_b` the AHRS_ORIENTATION rotation, so the raw reading in
    the sensor frame is :math:`r = (R_b^\top a) \oslash s_a + o_a`. The temperature correction
    (INS_TCALn_ENABLE) is not undone: such logs are refused for the accelerometer.
"""

from __future__ import annotations

import contextlib
import math
import re
from dataclasses import replace

import numpy as np

from ...errors import InputError
from ... import rotations
from .common import (LogContents, LogSeries, Motion, ParamTimeline, Source, VehicleCorrection, detruncate, interp,
                     need, rate_and_duration)

COMPASS_SOURCE = "ArduPilot libraries/AP_Compass/AP_Compass_Backend.cpp (rotate_field, correct_field)"
ACCEL_SOURCE = "ArduPilot libraries/AP_InertialSensor/AP_InertialSensor_Backend.cpp (_rotate_and_correct_accel)"
SCALE_RANGE = (1 / 1.5, 1.5)  # Compass::have_scale_factor (COMPASS_MIN/MAX_SCALE_FACTOR)


# ---------------------------------------------------------------- parameter names
def compass_names(slot: int) -> dict:
    """The parameters of compass slot 0, 1, 2 (COMPASS_OFS, OFS2, OFS3 ...)."""
    s = "" if slot == 0 else str(slot + 1)
    n = {f"OFS_{a}": f"COMPASS_OFS{s}_{a}" for a in "XYZ"}
    n.update({f"DIA_{a}": f"COMPASS_DIA{s}_{a}" for a in "XYZ"})
    n.update({f"ODI_{a}": f"COMPASS_ODI{s}_{a}" for a in "XYZ"})
    n.update({f"MOT_{a}": f"COMPASS_MOT{s}_{a}" for a in "XYZ"})
    n["SCALE"] = f"COMPASS_SCALE{s}"
    n["ORIENT"] = f"COMPASS_ORIENT{s}"
    n["EXTERNAL"] = "COMPASS_EXTERNAL" if slot == 0 else f"COMPASS_EXTERN{s}"
    n["DEV_ID"] = f"COMPASS_DEV_ID{s}"
    n["USE"] = f"COMPASS_USE{s}"
    return n


def accel_names(slot: int) -> dict:
    s = "" if slot == 0 else str(slot + 1)
    n = {f"OFFS_{a}": f"INS_ACC{s}OFFS_{a}" for a in "XYZ"}
    n.update({f"SCAL_{a}": f"INS_ACC{s}SCAL_{a}" for a in "XYZ"})
    n["ID"] = f"INS_ACC{s}_ID" if s else "INS_ACC_ID"
    n["TCAL"] = f"INS_TCAL{slot + 1}_ENABLE"
    return n


def parse_version(text: str | None) -> tuple[int, int] | None:
    """(major, minor) from a firmware string such as 'APM:Copter V3.3-dev' or 'ArduCopter V4.5.1'."""
    if not text:
        return None
    m = re.search(r"V(\d+)\.(\d+)", str(text))
    return (int(m.group(1)), int(m.group(2))) if m else None


def motor_after_matrix(version, params: ParamTimeline) -> tuple[bool, str]:
    """Which of eqs. (1)/(2) the firmware used, and why."""
    if version is not None:
        return version >= (3, 6), f"firmware {version[0]}.{version[1]}"
    if any(n.startswith("COMPASS_PMOT") for n in params.names()) or "COMPASS_SCALE" in params:
        return True, "COMPASS_PMOT/SCALE parameters (firmware 3.6 or later)"
    return False, "no firmware version and no COMPASS_PMOT parameters (taken as firmware 3.5 or older)"


def ctun_throttle_scale(version, field_type: str | None, values) -> tuple[float, str]:
    """The factor that brings ``CTUN.ThO`` (``ThrOut`` up to Copter 3.3) to the 0..1 throttle the
    compass's motor compensation takes (``Compass::set_throttle``), and why.

    Copter 3.3 and older logged ``throttle_out = g.rc_3.servo_out`` as an ``int16_t`` in 0..1000
    (``ArduCopter/Log.pde``, ``log_Control_Tuning``, FMT ``"Ihhhffecchh"``, field ``ThrOut``); 3.4 and
    later a ``float`` in 0..1
    (``motors.get_throttle()``). The log's own FMT type of the field decides; then the firmware
    version; then the values (a largest value above 1.5 cannot be a 0..1 throttle)."""
    if field_type is not None:
        if field_type in "bBhHiI":
            return 1e-3, f"the log's FMT stores it as an integer ({field_type!r})"
        return 1.0, f"the log's FMT stores it as a float ({field_type!r})"
    if version is not None:
        return (1e-3, f"firmware {version[0]}.{version[1]}") if version <= (3, 3) else (1.0, "")
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if len(v) and float(np.abs(v).max()) > 1.5:
        return 1e-3, f"its largest value is {float(np.abs(v).max()):.4g}"
    return 1.0, ""


def _field_type(log, message: str, field: str) -> str | None:
    """The FMT type character of ``message.field`` in a pymavlink DataFlash reader, or None."""
    for fmt in getattr(log, "formats", {}).values():
        if getattr(fmt, "name", None) == message and field in getattr(fmt, "columns", []):
            try:
                return str(fmt.format[fmt.columns.index(field)])
            except (IndexError, TypeError):
                return None
    return None


def board_rotation(params: ParamTimeline, times) -> tuple[np.ndarray | None, str | None]:
    """Per-reading AHRS_ORIENTATION matrices, or (None, reason)."""
    return _orientation_matrices(params, "AHRS_ORIENTATION", times, custom=("AHRS_CUSTOM_ROLL", "AHRS_CUSTOM_PIT",
                                                                             "AHRS_CUSTOM_YAW"))


def _orientation_matrices(params, name, times, custom):
    vals = params.at(name, times, default=0.0)
    out = np.empty((len(vals), 3, 3))
    for v in np.unique(vals):
        k = int(v)
        if k in (100, 101, 102):
            angles = [params.get(c) for c in custom]
            if k == 100 and all(a is not None for a in angles):
                M = rotations.euler_matrix(*angles)
            else:
                return None, f"{name} = {k} (a custom rotation) whose angles the log does not hold"
        else:
            try:
                M = rotations.preset("ardupilot", k)
            except KeyError:
                return None, f"{name} = {k} is not a rotation spherecal knows"
        out[vals == v] = M
    return out, None


def compass_rotation(params: ParamTimeline, slot: int, times):
    """Per-reading rotation that took the compass's own frame to the vehicle frame (COMPASS_ORIENTn
    for an external compass, AHRS_ORIENTATION for an internal one), or (None, reason)."""
    names = compass_names(slot)
    ext = params.at(names["EXTERNAL"], times, default=0.0) > 0
    rot_ext, why_e = _orientation_matrices(params, names["ORIENT"], times,
                                           custom=("COMPASS_CUS_ROLL", "COMPASS_CUS_PIT", "COMPASS_CUS_YAW"))
    rot_int, why_i = board_rotation(params, times)
    if (ext.any() and rot_ext is None) or ((~ext).any() and rot_int is None):
        return None, why_e or why_i
    out = np.where(ext[:, None, None], rot_ext if rot_ext is not None else 0.0, rot_int if rot_int is not None else 0.0)
    return out, None


# ---------------------------------------------------------------- the compass correction
def compass_correction(params: ParamTimeline, slot: int, times, x=None, *, motor_after: bool,
                       logged_ofs=None, logged_mot=None, label="compass"):
    """(VehicleCorrection, notes) of compass slot ``slot`` at each reading time, eqs. (1)-(2)."""
    times = np.asarray(times, dtype=float)
    n = len(times)
    N = compass_names(slot)
    notes = []
    if N["OFS_X"] not in params:
        raise CorrectionUnknown(f"the parameters hold no {N['OFS_X']}")
    ofs = np.column_stack([params.at(N[f"OFS_{a}"], times, 0.0) for a in "XYZ"])
    dia = np.column_stack([params.at(N[f"DIA_{a}"], times, 1.0) for a in "XYZ"])
    odi = np.column_stack([params.at(N[f"ODI_{a}"], times, 0.0) for a in "XYZ"])
    if not any(N[f"DIA_{a}"] in params for a in "XYZ"):
        notes.append(f"{label}: the parameters hold no {N['DIA_X']} (firmware without the soft-iron matrix): "
                     "the matrix is taken as the identity")
    zero = np.all(dia == 0, axis=1)
    dia[zero] = 1.0  # correct_field: DIA all zero means 1, 1, 1
    D = np.zeros((n, 3, 3))
    D[:, 0, 0], D[:, 1, 1], D[:, 2, 2] = dia[:, 0], dia[:, 1], dia[:, 2]
    D[:, 0, 1] = D[:, 1, 0] = odi[:, 0]
    D[:, 0, 2] = D[:, 2, 0] = odi[:, 1]
    D[:, 1, 2] = D[:, 2, 1] = odi[:, 2]
    scale = np.ones(n)
    if motor_after and N["SCALE"] in params:
        s = params.at(N["SCALE"], times, 0.0)
        use = (s >= SCALE_RANGE[0]) & (s <= SCALE_RANGE[1])
        scale = np.where(use, s, 1.0)
    mot = np.column_stack([params.at(N[f"MOT_{a}"], times, 0.0) for a in "XYZ"])
    motct = params.at("COMPASS_MOTCT", times, 0.0)
    xx = np.zeros(n) if x is None else np.nan_to_num(np.asarray(x, dtype=float))
    active = (motct > 0) & np.any(mot != 0, axis=1)
    if active.any() and x is None:
        kind = "throttle" if np.any(motct == 1) else "battery current"
        raise CorrectionUnknown(f"COMPASS_MOTCT = {int(motct.max())} with COMPASS_MOT{'' if slot == 0 else slot + 1}_* set, "
                       f"but the log holds no {kind} to undo the motor compensation with")
    motor = np.where(active[:, None], mot * xx[:, None], 0.0)
    checks = {}
    if logged_ofs is not None:
        lo = np.asarray(logged_ofs, dtype=float)
        diff = np.abs(np.trunc(ofs) - lo).max(axis=1)
        bad = diff > 1.5
        checks["logged_offsets_max_diff"] = float(diff.max()) if n else 0.0
        if bad.any():
            ofs = np.where(bad[:, None], detruncate(lo), ofs)
            notes.append(f"{label}: the offsets in use (logged OfsX/Y/Z) differ from the COMPASS_OFS parameters at "
                         f"{int(bad.sum())} of {n} readings (in-flight offset learning, or parameters set without a "
                         "PARM record): the logged offsets were used there (to within 0.5 mGauss)")
    if logged_mot is not None and n:
        lm = np.asarray(logged_mot, dtype=float)
        diff = np.abs(np.trunc(motor) - lm).max(axis=1)
        bad = diff > 1.5
        checks["logged_motor_offsets_max_diff"] = float(diff.max())
        if bad.any():
            motor = np.where(bad[:, None], detruncate(lm), motor)
            notes.append(f"{label}: the motor offsets in use (logged MOfsX/MOX) differ from COMPASS_MOT x "
                         f"{'throttle' if np.any(motct == 1) else 'current'} at {int(bad.sum())} of {n} readings "
                         "(per-motor compensation, or a current the log samples too slowly): the logged motor "
                         "offsets were used there")
    if motor_after:
        matrix = D * scale[:, None, None]
        added = motor
        formula = "MagX = (DIA/ODI matrix) * COMPASS_SCALE * (raw + COMPASS_OFS) + COMPASS_MOT * x"
    else:
        matrix = D
        added = np.einsum("nij,nj->ni", D, motor)
        formula = "MagX = (DIA/ODI matrix) * (raw + COMPASS_OFS + COMPASS_MOT * x)"
    last = {k: params.get(v) for k, v in N.items() if params.get(v) is not None}
    pnames = {N[k]: v for k, v in last.items() if k.split("_")[0] in ("OFS", "DIA", "ODI", "MOT", "SCALE")}
    if "COMPASS_MOTCT" in params:
        pnames["COMPASS_MOTCT"] = params.get("COMPASS_MOTCT")
    orient = params.get(N["ORIENT"])
    vc = VehicleCorrection("ardupilot", "compass", slot, -ofs, matrix, added, np.eye(3), pnames, formula,
                           COMPASS_SOURCE, orientation=None if orient is None else int(orient),
                           external=bool(params.get(N["EXTERNAL"], 0)), checks=checks)
    return vc, notes


def accel_correction(params: ParamTimeline, slot: int, times, label="accelerometer"):
    times = np.asarray(times, dtype=float)
    N = accel_names(slot)
    if N["OFFS_X"] not in params:
        raise CorrectionUnknown(f"the parameters hold no {N['OFFS_X']}")
    if params.get(N["TCAL"], 0):
        raise CorrectionUnknown(f"{N['TCAL']} = 1: the firmware corrects this accelerometer for temperature, which spherecal "
                       "does not undo")
    Rb, why = board_rotation(params, times)
    if Rb is None:
        raise CorrectionUnknown(why)
    o = np.column_stack([params.at(N[f"OFFS_{a}"], times, 0.0) for a in "XYZ"])
    s = np.column_stack([params.at(N[f"SCAL_{a}"], times, 1.0) for a in "XYZ"])
    s[s == 0] = 1.0
    if len(np.unique(Rb.reshape(len(Rb), -1), axis=0)) > 1:
        raise CorrectionUnknown("AHRS_ORIENTATION changes during the log: the accelerometer's sensor frame cannot be "
                       "recovered for one fit; split the log where it changes")
    R = Rb[-1] if len(Rb) else np.eye(3)
    matrix = np.einsum("ij,nj->nij", np.eye(3), s)  # diag(s)
    pnames = {N[k]: params.get(N[k]) for k in N if k[:4] in ("OFFS", "SCAL") and params.get(N[k]) is not None}
    vc = VehicleCorrection("ardupilot", "accelerometer", slot, o, matrix, np.zeros((len(times), 3)), R, pnames,
                           "AccX = AHRS_ORIENTATION rotation * ((raw - INS_ACCOFFS) * INS_ACCSCAL)", ACCEL_SOURCE)
    return vc, []


class CorrectionUnknown(Exception):
    """The log lacks what undoing the correction needs (becomes a refusal with exit 2)."""


def undo(vc: VehicleCorrection, logged) -> np.ndarray:
    """Raw readings from the vehicle's corrected ones, eq. (3) (and the accelerometer's inverse),
    in the sensor frame of ``vc`` (its ``rotation`` undone first)."""
    f = np.asarray(logged, dtype=float) @ vc.rotation  # R^T f, row-wise
    return np.linalg.solve(vc.matrix, (f - vc.added)[:, :, None])[:, :, 0] + vc.offset


# ---------------------------------------------------------------- DataFlash
_TYPES = ["MAG", "MAG2", "MAG3", "IMU", "IMU2", "IMU3", "PARM", "CURR", "BAT", "CTUN", "ATT", "MSG", "VER", "HEAT"]
HEATER_NOTE = ("the board's heater offset for internal compasses (HAL_HEATER_MAG_OFFSET of the board's hwdef, added in "
               "AP_Compass_Backend::rotate_field in proportion to the heater duty cycle logged as HEAT.Out) is part of "
               "these readings as it is of ArduPilot's own calibration samples: it is kept, not undone, and the vehicle "
               "goes on adding it (its size is a board constant the log does not hold)")


class PrintCounter:
    """A stand-in for stdout that counts the lines pymavlink prints about corrupt bytes."""

    def __init__(self):
        self.lines = 0

    def write(self, s):
        self.lines += s.count("\n")
        return len(s)

    def flush(self):
        pass


def _time(d):
    if "TimeUS" in d:
        return d["TimeUS"] * 1e-6
    if "TimeMS" in d:
        return d["TimeMS"] * 1e-3
    return None


def _instance(name, d):
    if name[-1].isdigit():
        return name[:-1], int(name[-1]) - 1
    return name, int(d.get("I", d.get("Instance", 0)) or 0)


def load_dataflash(path, params_file: ParamTimeline | None = None) -> LogContents:
    try:
        from pymavlink import DFReader
    except ImportError:
        need("pymavlink")
    with open(path, "rb") as fh:
        if fh.read(2) != b"\xa3\x95":
            raise InputError(f"{path}: not an ArduPilot DataFlash log (it does not start with the bytes A3 95)")
    noise = PrintCounter()  # pymavlink prints one line per corrupt byte to stdout: count them instead
    params = ParamTimeline(source="the log's PARM messages")
    mags, imus, curr, bat, ctun, att = {}, {}, [], [], [], []
    counts: dict[str, int] = {}
    firmware = None
    ctun_field = "ThO"
    t_last = -math.inf
    with contextlib.redirect_stdout(noise):
        try:
            log = DFReader.DFReader_binary(str(path), zero_time_base=True)
        except Exception as exc:
            raise InputError(f"{path}: not a readable ArduPilot DataFlash log ({exc})") from exc
        while True:
            try:
                m = log.recv_match(type=_TYPES)
            except Exception as exc:
                raise InputError(f"{path}: the DataFlash log is broken near byte {log.offset} ({exc})") from exc
            if m is None:
                break
            name = m.get_type()
            counts[name] = counts.get(name, 0) + 1
            d = m.to_dict()
            t = _time(d)
            if t is not None:
                t_last = max(t_last, t) if math.isfinite(t_last) else t
            if name == "PARM":
                params.add(d.get("Name", ""), t if t is not None else t_last, d.get("Value"))
            elif name.startswith("MAG"):
                base, inst = _instance(name, d)
                if all(k in d for k in ("MagX", "MagY", "MagZ")) and t is not None:
                    mo = [d.get(k, d.get(k2, 0)) for k, k2 in (("MOfsX", "MOX"), ("MOfsY", "MOY"), ("MOfsZ", "MOZ"))]
                    has_ofs = "OfsX" in d
                    has_mot = ("MOfsX" in d) or ("MOX" in d)
                    mags.setdefault(inst, []).append((t, d["MagX"], d["MagY"], d["MagZ"], d.get("OfsX", 0),
                                                      d.get("OfsY", 0), d.get("OfsZ", 0), *mo, has_ofs, has_mot))
            elif name.startswith("IMU"):
                base, inst = _instance(name, d)
                if all(k in d for k in ("AccX", "AccY", "AccZ")) and t is not None:
                    imus.setdefault(inst, []).append((t, d.get("GyrX", np.nan), d.get("GyrY", np.nan),
                                                      d.get("GyrZ", np.nan), d["AccX"], d["AccY"], d["AccZ"]))
            elif name == "CURR" and t is not None and "Curr" in d:  # firmware 3.x: centi-amps, throttle 0..1000
                curr.append((t, d["Curr"] / 100.0, d.get("Throttle", np.nan) / 1000.0))
            elif name == "BAT" and t is not None and "Curr" in d:  # firmware 4.x: amps, Inst 0 is the primary
                if int(d.get("Inst", d.get("Instance", 0)) or 0) == 0:
                    bat.append((t, d["Curr"]))
            elif name == "CTUN" and t is not None and ("ThO" in d or "ThrOut" in d):  # ThrOut: Copter 3.3 and older
                ctun.append((t, d.get("ThO", d.get("ThrOut"))))
                ctun_field = "ThO" if "ThO" in d else "ThrOut"
            elif name == "ATT" and t is not None:
                att.append((t, d.get("Roll", np.nan), d.get("Pitch", np.nan), d.get("Yaw", np.nan)))
            elif name == "MSG" and firmware is None:
                msg = str(d.get("Message", ""))
                if re.search(r"V\d+\.\d+", msg) and re.search(r"(?i)copter|plane|rover|sub|tracker|blimp|apm|ardu", msg):
                    firmware = msg.strip()
            elif name == "VER":
                fws = d.get("FWS") or (f"V{d.get('Maj')}.{d.get('Min')}" if "Maj" in d else None)
                if fws:
                    firmware = str(fws)
    notes = []
    if noise.lines:
        notes.append(f"{path}: the log holds corrupt stretches (pymavlink resynchronised {noise.lines} times); "
                     "the readings around them may be missing")
    have_parm = len(params) > 0
    if params_file is not None:
        if have_parm:
            notes.append(f"the log's own PARM messages are used; {params_file.source} fills in only the names the "
                         "log lacks")
        params = params.merged_under(params_file) if have_parm else params_file
    current = None
    if bat:
        a = np.array(bat, dtype=float)
        current = (a[:, 0], a[:, 1])
    elif curr:
        a = np.array(curr, dtype=float)
        current = (a[:, 0], a[:, 1])
    throttle, thr_logged = None, "as logged"
    if ctun:
        a = np.array(ctun, dtype=float)
        per, why_thr = ctun_throttle_scale(parse_version(firmware), _field_type(log, "CTUN", ctun_field), a[:, 1])
        throttle = (a[:, 0], a[:, 1] * per)
        thr_logged = f"CTUN.{ctun_field} in 0..1000 ({why_thr}), divided by 1000" if per != 1.0 else "as logged"
    elif curr:
        a = np.array(curr, dtype=float)
        if np.isfinite(a[:, 2]).any():
            throttle, thr_logged = (a[:, 0], a[:, 2]), "0..1000, divided by 1000"
    attitude = None
    if att:
        a = np.array(att, dtype=float)
        attitude = (a[:, 0], a[:, 1], a[:, 2], a[:, 3])
    version = parse_version(firmware)
    after, why_order = motor_after_matrix(version, params)
    series, refused, sources, motion = {}, {}, [], []
    for inst in sorted(mags):
        a = np.array(mags[inst], dtype=float)
        name = "MAG" if inst == 0 or not (counts.get("MAG2") or counts.get("MAG3")) else f"MAG{inst + 1}"
        key = ("magnetometer", inst)
        try:
            s = _compass_series(a, inst, name, params, have_parm or params_file is not None, current, throttle, after,
                                why_order, path)
            if counts.get("HEAT") and s.vehicle is not None and s.vehicle.external is False:
                s = replace(s, notes=tuple(s.notes) + (f"{name}: {HEATER_NOTE}",))
            series[key] = s
            status = s.how
        except CorrectionUnknown as exc:
            refused[key] = (f"{name} holds the compass readings after the autopilot's own correction (offsets, "
                            f"soft-iron matrix, motor compensation; {COMPASS_SOURCE}) and {exc}; spherecal cannot "
                            "recover the raw readings. Give the vehicle's parameters of the time of the flight with "
                            "--params FILE (a .param file saved from the ground station), or log with the "
                            "parameters (every DataFlash log starts with PARM messages unless they were cut off)")
            status = f"corrected by the autopilot; cannot be undone: {exc}"
        rate, dur = rate_and_duration(a[:, 0])
        sources.append(Source("magnetometer", inst, name, len(a), rate, dur, "mG", "corrected", status, key in series,
                              _dev_id(params, inst)))
    for inst in sorted(imus):
        a = np.array(imus[inst], dtype=float)
        name = "IMU" if inst == 0 or not (counts.get("IMU2") or counts.get("IMU3")) else f"IMU{inst + 1}"
        if np.isfinite(a[:, 1:4]).all():
            motion.append(Motion(inst, a[:, 0], a[:, 1:4], a[:, 4:7], name))
        key = ("accelerometer", inst)
        try:
            if not (have_parm or params_file is not None):
                raise CorrectionUnknown("the log holds no PARM messages")
            vc, vnotes = accel_correction(params, inst, a[:, 0], label=name)
            raw = undo(vc, a[:, 4:7])
            series[key] = LogSeries("accelerometer", inst, name, "m/s^2", raw, a[:, 0], "corrected",
                                    f"{name}.AccX is corrected; undone with INS_ACC{'' if inst == 0 else inst + 1}OFFS/"
                                    "SCAL and AHRS_ORIENTATION (raw readings in the sensor frame)", vehicle=vc,
                                    frame="sensor frame (before AHRS_ORIENTATION)", notes=vnotes,
                                    device_id=_int(params.get(accel_names(inst)["ID"])))
            status = series[key].how
        except CorrectionUnknown as exc:
            refused[key] = (f"{name} holds the accelerometer readings after the autopilot's own correction "
                            f"({ACCEL_SOURCE}) and {exc}; spherecal cannot recover the raw readings (give the vehicle's "
                            "parameters with --params FILE)")
            status = f"corrected by the autopilot; cannot be undone: {exc}"
        rate, dur = rate_and_duration(a[:, 0])
        sources.append(Source("accelerometer", inst, name, len(a), rate, dur, "m/s^2", "corrected", status,
                              key in series))
        if np.isfinite(a[:, 1:4]).all():
            sources.append(Source("gyroscope", inst, name, len(a), rate, dur, "rad/s", "corrected",
                                  "vehicle frame, bias removed by the autopilot (used for the mounting orientation)"))
    for label, ser, unit in (("attitude", attitude, "deg"), ("current", current, "A"), ("throttle", throttle, "0..1")):
        if ser is not None:
            rate, dur = rate_and_duration(ser[0])
            nm = {"attitude": "ATT", "current": "BAT" if bat else "CURR", "throttle": "CTUN" if ctun else "CURR"}[label]
            sources.append(Source(label, None, nm, len(ser[0]), rate, dur, unit,
                                  thr_logged if label == "throttle" else "as logged", "used for "
                                  + {"attitude": "tilt-compensated headings", "current": "motor compensation and the "
                                     "compass comparison", "throttle": "motor compensation"}[label]))
    if not mags and not imus:
        raise InputError(f"{path}: no MAG, IMU or ACC messages in this DataFlash log")
    if not have_parm and params_file is None:
        notes.append(f"{path}: the log holds no PARM messages: the vehicle's parameters are unknown")
    return LogContents(str(path), "dataflash", "ardupilot", firmware, tuple(sources), series, refused, tuple(motion),
                       attitude, current, throttle, params, tuple(notes), counts)


def _int(v):
    return None if v is None else int(v)


def _dev_id(params, slot):
    return _int(params.get(compass_names(slot)["DEV_ID"])) if slot < 3 else None


def compass_slot(params: ParamTimeline, inst: int, logged_ofs=None, times=None) -> tuple[int, str]:
    """The parameter slot of logged compass ``inst`` (priority order since 4.1), and how it was found."""
    prio = params.get(f"COMPASS_PRIO{inst + 1}_ID")
    slot, how = inst, "the logged instance"
    if prio:
        for s in range(3):
            if params.get(compass_names(s)["DEV_ID"]) == prio:
                slot, how = s, f"COMPASS_PRIO{inst + 1}_ID = {int(prio)} = {compass_names(s)['DEV_ID']}"
                break
    if logged_ofs is not None and times is not None and len(times):
        def mismatch(s):
            N = compass_names(s)
            if N["OFS_X"] not in params:
                return np.inf
            o = np.column_stack([params.at(N[f"OFS_{a}"], times, 0.0) for a in "XYZ"])
            return float(np.median(np.abs(np.trunc(o) - logged_ofs).max(axis=1)))
        if mismatch(slot) > 1.5:
            best = min(range(3), key=mismatch)
            if mismatch(best) <= 1.5:
                slot, how = best, f"the logged offsets match {compass_names(best)['OFS_X'][:-2]}"
    return slot, how


def _compass_series(a, inst, name, params, have_params, current, throttle, after, why_order, path):
    t = a[:, 0]
    field = a[:, 1:4]
    has_ofs = bool(a[0, 10]) if len(a) else False
    has_mot = bool(a[0, 11]) if len(a) else False
    if not have_params:
        raise CorrectionUnknown("the log holds no PARM messages")
    if inst >= 3:
        raise CorrectionUnknown(f"compass {inst} has no calibration parameters (ArduPilot keeps three)")
    logged_ofs = a[:, 4:7] if has_ofs else None
    slot, slot_how = compass_slot(params, inst, logged_ofs, t)
    N = compass_names(slot)
    dev = params.at(N["DEV_ID"], t, default=0.0)
    if len(np.unique(dev)) > 1:
        raise CorrectionUnknown(f"{N['DEV_ID']} changes during the log (another compass took this slot); split the log where "
                       "it changes")
    motct = params.at("COMPASS_MOTCT", t, 0.0)
    x = None
    if np.any(motct == 2) and current is not None:
        x = interp(current[0], current[1], t)
    elif np.any(motct == 1) and throttle is not None:
        x = interp(throttle[0], throttle[1], t)
    vc, notes = compass_correction(params, slot, t, x, motor_after=after, logged_ofs=logged_ofs,
                                   logged_mot=a[:, 7:10] if has_mot else None, label=name)
    f = detruncate(field)
    raw = undo(vc, f)
    rot, why = compass_rotation(params, slot, t)
    if rot is not None and len(np.unique(np.round(rot.reshape(len(rot), -1), 9), axis=0)) > 1:
        # the orientation changed during the log: bring every raw reading into the last frame
        Q = np.einsum("ij,njk->nik", rot[-1], np.transpose(rot, (0, 2, 1)))
        raw = np.einsum("nij,nj->ni", Q, raw)
        vc = VehicleCorrection(vc.autopilot, vc.kind, vc.slot, np.einsum("nij,nj->ni", Q, vc.offset),
                               np.einsum("nij,nkj->nik", vc.matrix, Q), vc.added, vc.rotation, vc.parameters,
                               vc.formula, vc.source_file, vc.orientation, vc.external, vc.checks)
        notes.append(f"{name}: the compass orientation (COMPASS_ORIENT/EXTERNAL or AHRS_ORIENTATION) changes during "
                     "the log: every raw reading is expressed in the orientation in effect at the end")
    changes = params.changes([v for k, v in N.items() if k[:3] in ("OFS", "DIA", "ODI", "MOT", "SCA")])
    if changes:
        first = changes[0]
        notes.append(f"{name}: the calibration parameters change during the log ({len(changes)} changes, the first "
                     f"{first[1]} {first[2]:g} -> {first[3]:g} at {first[0]:.1f} s): each reading is undone with the "
                     "values in effect at its time; the comparison uses the values at the end of the log (the "
                     "vehicle's current calibration)")
    comp = None
    if np.any(vc.added != 0):
        comp = np.linalg.solve(vc.matrix, vc.added[:, :, None])[:, :, 0]
        notes.append(f"{name}: the vehicle's motor compensation (COMPASS_MOT, COMPASS_MOTCT = "
                     f"{int(params.get('COMPASS_MOTCT', 0))}) is kept: it is applied to the raw readings before the fit "
                     + ("and the exported COMPASS_MOT is the same compensation through the new matrix (firmware 3.6+ "
                        "adds it after DIA/ODI)" if after else
                        "and the exported parameters leave COMPASS_MOT as it is (added before DIA/ODI)"))
    how = (f"{name}.MagX is the corrected field; undone with {N['OFS_X'][:-2]}/DIA/ODI"
           + ("/SCALE" if after else "") + (", MOT" if comp is not None else "")
           + f" (eq. {'1' if after else '2'}: {why_order}; slot from {slot_how})")
    meta = {"slot": slot, "slot_from": slot_how, "motor_after_matrix": after, "external": vc.external,
            "orientation": vc.orientation}
    return LogSeries("magnetometer", inst, name, "mG", raw, t, "corrected", how, vehicle=vc, compensation=comp,
                     device_id=_dev_id(params, slot), frame="vehicle frame (COMPASS_ORIENT/AHRS_ORIENTATION applied)",
                     notes=tuple(notes), metadata=meta)
