"""What every log reader returns: raw readings (as the autopilot calls raw), the vehicle's own
correction of them, and the other streams of the log that the analyses need.

The readers (:mod:`.ardupilot`, :mod:`.px4`, :mod:`.tlog`, :mod:`.ros`) each build one
:class:`LogContents` from one pass over the file. Its :meth:`LogContents.select` gives one
:class:`LogSeries` - or an :class:`~spherecal.errors.InputError` (exit 2) saying why the raw readings
cannot be had (the log holds only corrected readings and not the parameters to undo them).

The vehicle's correction (:class:`VehicleCorrection`) is stated per reading:

    corrected_i = matrix_i @ (raw_i - offset_i) + added_i,    then  vehicle_i = rotation @ corrected_i

with ``matrix_i`` and ``offset_i`` from the parameters in effect at that time (they may change
during the log) and ``added_i`` the motor / power compensation. ``rotation`` takes the sensor frame
of the raw readings to the vehicle frame (identity for ArduPilot compasses, whose raw readings are
already rotated by COMPASS_ORIENT / AHRS_ORIENTATION).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...errors import InputError

SENSORS = ("magnetometer", "accelerometer")


def _frozen(a, dtype=float):
    if a is None:
        return None
    arr = np.array(a, dtype=dtype)
    arr.setflags(write=False)
    return arr


def need(pkg: str, extra: str = "logs"):
    raise InputError(f"reading this file needs the {pkg} package: pip install 'spherecal[{extra}]'")


# ---------------------------------------------------------------- parameters over time
class ParamTimeline:
    """Parameter values and the time (s) from which each holds. Values recorded before any
    timestamp (the parameters written at the start of a log) hold from the start."""

    def __init__(self, records: dict | None = None, source: str = "log"):
        self._rec: dict[str, list[tuple[float, float]]] = {}
        self.source = source
        for name, items in (records or {}).items():
            for t, v in items:
                self.add(name, t, v)

    def add(self, name: str, t: float, value: float) -> None:
        try:
            v = float(value)
        except (TypeError, ValueError):
            return
        if not math.isfinite(v):
            return
        items = self._rec.setdefault(str(name), [])
        if items and items[-1][1] == v:
            return  # the same value written again (every log start, every GCS refresh)
        items.append((float(t), v))

    def __contains__(self, name) -> bool:
        return name in self._rec

    def __len__(self) -> int:
        return len(self._rec)

    def names(self) -> list[str]:
        return sorted(self._rec)

    def get(self, name: str, default=None):
        """The value at the end of the log (the vehicle's current value)."""
        items = self._rec.get(name)
        return items[-1][1] if items else default

    def first(self, name: str, default=None):
        items = self._rec.get(name)
        return items[0][1] if items else default

    def at(self, name: str, times, default=np.nan) -> np.ndarray:
        """The value in effect at each time (the first value before its first record)."""
        t = np.asarray(times, dtype=float)
        items = self._rec.get(name)
        if not items:
            return np.full(t.shape, default, dtype=float)
        ts = np.array([i[0] for i in items])
        vs = np.array([i[1] for i in items])
        idx = np.searchsorted(ts, t, side="right") - 1
        return vs[np.clip(idx, 0, None)]

    def changes(self, names) -> list[tuple[float, str, float, float]]:
        """(time, name, old, new) of every change after the first value, in time order."""
        out = []
        for n in names:
            items = self._rec.get(n, [])
            for (_t0, v0), (t1, v1) in zip(items, items[1:]):
                out.append((t1, n, v0, v1))
        return sorted(out)

    def matching(self, pattern: str) -> dict:
        rx = re.compile(pattern)
        return {n: self.get(n) for n in self.names() if rx.fullmatch(n)}

    def snapshot(self) -> dict:
        return {n: self.get(n) for n in self.names()}

    def merged_under(self, other: "ParamTimeline") -> "ParamTimeline":
        """These parameters, with ``other``'s filling in the names this one lacks."""
        out = ParamTimeline(source=self.source)
        out._rec = {k: list(v) for k, v in other._rec.items()}
        out._rec.update({k: list(v) for k, v in self._rec.items()})
        return out

    @classmethod
    def from_file(cls, path) -> "ParamTimeline":
        """A parameter file (ArduPilot ``.param``/``.parm`` 'NAME,VALUE' or 'NAME VALUE' lines,
        QGroundControl ``.params`` 'vehicle component NAME VALUE type' lines) as values holding over
        the whole log."""
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8", errors="replace")
        except OSError as exc:
            raise InputError(f"--params {p}: cannot read ({exc.strerror})") from exc
        tl = cls(source=f"the parameter file {p.name}")
        for ln in text.splitlines():
            ln = ln.split("#", 1)[0].strip()
            if not ln:
                continue
            parts = [x for x in re.split(r"[,\s]+", ln) if x]
            for i, x in enumerate(parts):
                if re.fullmatch(r"[A-Z][A-Z0-9_]{1,15}", x) and i + 1 < len(parts):
                    tl.add(x, -math.inf, parts[i + 1])
                    break
        if not len(tl):
            raise InputError(f"--params {p}: no parameters found; expected lines such as 'COMPASS_OFS_X,-97.8' "
                             "(ArduPilot .param) or '1 1 CAL_MAG0_XOFF 0.02 9' (QGroundControl .params)")
        return tl


# ---------------------------------------------------------------- what a reader returns
@dataclass(frozen=True)
class VehicleCorrection:
    """The autopilot's own correction of the raw readings (see the module docstring)."""

    autopilot: str  # "ardupilot" | "px4"
    kind: str  # "compass" | "accelerometer"
    slot: int  # parameter slot (0-based): ArduPilot COMPASS_OFS / OFS2 / OFS3, PX4 CAL_MAGn
    offset: np.ndarray  # (n, 3) in the raw unit
    matrix: np.ndarray  # (n, 3, 3)
    added: np.ndarray  # (n, 3) in the corrected unit (motor / power compensation)
    rotation: np.ndarray  # (3, 3) sensor frame of the raw readings -> vehicle frame
    parameters: dict  # the slot's calibration parameters at the end of the log: name -> value
    formula: str
    source_file: str  # the autopilot source that defines the correction
    orientation: int | None = None  # the orientation preset in effect at the end of the log
    external: bool | None = None
    checks: dict = field(default_factory=dict)

    def __post_init__(self):
        for name in ("offset", "matrix", "added", "rotation"):
            object.__setattr__(self, name, _frozen(getattr(self, name)))
        object.__setattr__(self, "parameters", dict(self.parameters))
        object.__setattr__(self, "checks", dict(self.checks))

    def corrected(self, raw) -> np.ndarray:
        """The readings as the vehicle corrected them (before ``rotation``)."""
        r = np.asarray(raw, dtype=float)
        return np.einsum("nij,nj->ni", self.matrix, r - self.offset) + self.added

    def current(self) -> tuple[np.ndarray, np.ndarray]:
        """(offset, matrix) in effect at the end of the log, in spherecal's convention."""
        return np.array(self.offset[-1]), np.array(self.matrix[-1])


@dataclass(frozen=True)
class LogSeries:
    """Raw readings of one sensor instance of a log, and how they were obtained."""

    sensor: str
    instance: int  # 0-based, as the log numbers it (MAG = 0, MAG2 = 1; ULog multi_id; RAW_IMU = 0)
    source: str  # message or topic
    units: str
    xyz: np.ndarray  # raw readings
    time: np.ndarray  # seconds
    logged: str  # what the log held: "raw", "corrected" or "as published"
    how: str  # one line: how the raw readings were obtained
    vehicle: VehicleCorrection | None = None
    compensation: np.ndarray | None = None  # (n, 3) the vehicle's motor/power compensation in raw units
    device_id: int | None = None
    frame: str = "sensor frame"
    notes: tuple = ()
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "xyz", _frozen(self.xyz))
        object.__setattr__(self, "time", _frozen(self.time))
        object.__setattr__(self, "compensation", _frozen(self.compensation))
        object.__setattr__(self, "notes", tuple(self.notes))
        object.__setattr__(self, "metadata", dict(self.metadata))

    @property
    def label(self) -> str:
        return f"{self.sensor} {self.instance} ({self.source})"

    def for_fit(self) -> np.ndarray:
        """Raw readings with the vehicle's own motor / power compensation applied (the part of the
        correction a new calibration keeps)."""
        if self.compensation is None:
            return np.array(self.xyz)
        return np.asarray(self.xyz) + self.compensation


@dataclass(frozen=True)
class Source:
    """One stream of a log, for ``spherecal inspect`` and for the error messages."""

    sensor: str  # magnetometer, accelerometer, gyroscope, attitude, current, throttle
    instance: int | None
    name: str
    count: int
    rate_hz: float | None
    duration_s: float | None
    units: str | None
    logged: str  # raw / corrected / as published
    status: str  # how spherecal reads it, or why it cannot
    usable: bool = True
    device_id: int | None = None


@dataclass(frozen=True)
class Motion:
    """Gyroscope and accelerometer of one IMU in the vehicle frame (as the autopilot corrected
    them), for the mounting orientation and tilt compensation."""

    instance: int
    time: np.ndarray
    gyro: np.ndarray  # rad/s
    accel: np.ndarray | None  # m/s^2 (specific force)
    source: str
    frame: str = "vehicle frame"

    def __post_init__(self):
        object.__setattr__(self, "time", _frozen(self.time))
        object.__setattr__(self, "gyro", _frozen(self.gyro))
        object.__setattr__(self, "accel", _frozen(self.accel))


def rate_and_duration(t) -> tuple[float | None, float | None]:
    t = np.asarray(t, dtype=float)
    t = t[np.isfinite(t)]
    if len(t) < 2 or t[-1] <= t[0]:
        return None, None
    d = float(t[-1] - t[0])
    return (len(t) - 1) / d, d


@dataclass(frozen=True)
class LogContents:
    path: str
    format: str  # dataflash, ulog, tlog, rosbag
    autopilot: str | None
    firmware: str | None
    sources: tuple
    series: dict  # (sensor, instance) -> LogSeries
    refused: dict  # (sensor, instance) -> reason (exit 2)
    motion: tuple = ()  # Motion, one per IMU
    attitude: tuple | None = None  # (time, roll, pitch, yaw) degrees
    current: tuple | None = None  # (time, amps)
    throttle: tuple | None = None  # (time, 0..1)
    parameters: ParamTimeline | None = None
    notes: tuple = ()
    messages: dict = field(default_factory=dict)  # message / topic -> count

    def listing(self) -> str:
        parts = [f"{s.name} {s.sensor} {s.instance} ({s.count} samples{'' if s.usable else ', corrected only'})"
                 for s in self.sources if s.sensor in SENSORS]
        return "; ".join(parts) or "no magnetometer or accelerometer readings"

    def keys(self, sensor=None) -> list[tuple[str, int]]:
        out = set(self.series) | set(self.refused)
        return sorted(k for k in out if sensor is None or k[0] == sensor)

    def select(self, sensor=None, instance=None, topic=None) -> LogSeries:
        """One sensor instance (0-based); a clear error when it is ambiguous, absent or corrected only."""
        if sensor is not None and sensor not in SENSORS:
            raise InputError(f"sensor: expected magnetometer or accelerometer, found {sensor!r}")
        keys = self.keys()
        if not keys:
            raise InputError(f"{self.path}: no magnetometer or accelerometer readings in this {self.format} log")
        names = {}
        for k in keys:
            s = self.series.get(k)
            names[k] = s.source if s is not None else next((x.name for x in self.sources
                                                            if (x.sensor, x.instance) == k), "")
        cands = [k for k in keys if (sensor is None or k[0] == sensor)
                 and (instance is None or k[1] == int(instance))
                 and (topic is None or _topic_matches(names[k], topic))]
        if not cands:
            named = [x for x in self.sources if topic is not None and _topic_matches(x.name, topic) and not x.usable
                     and (sensor is None or x.sensor == sensor)]
            if named:
                raise InputError(f"{self.path}: {named[0].status}")
            raise InputError(f"{self.path}: nothing matches the selection; the log holds {self.listing()}")
        if len({k[0] for k in cands}) > 1:
            raise InputError(f"{self.path}: holds both sensors ({self.listing()}): choose one with "
                             "--sensor magnetometer|accelerometer")
        if instance is None:  # the first usable instance of that sensor
            usable = [k for k in cands if k in self.series]
            cands = usable or cands
        key = cands[0]
        if key in self.refused:
            raise InputError(f"{self.path}: {self.refused[key]}")
        return self.series[key]


def _topic_matches(name: str, topic) -> bool:
    """A topic or message name given by the user: exactly, or its base name (MAG for MAG2, IMU for IMU3)."""
    a, b = str(name).lower(), str(topic).lower()
    return a == b or a.rstrip("0123456789") == b


def looks_like_tlog(head: bytes) -> bool:
    """A MAVLink telemetry log's start (:mod:`.tlog`): eight bytes of a plausible time (years 2000-2100
    in µs) then a MAVLink 1 or 2 start byte. Here, not in :mod:`.tlog`, so that sniffing a file's format
    (:func:`spherecal.io.detect_format`) does not import the readers.
    """
    if len(head) < 9 or head[8] not in (0xFE, 0xFD):
        return False
    t = int.from_bytes(head[:8], "big")
    return 946684800e6 <= t <= 4102444800e6


def interp(t_src, values, t_dst) -> np.ndarray:
    """Linear interpolation of a (n,) or (n, k) series to other times (held at the ends)."""
    t_src = np.asarray(t_src, dtype=float)
    v = np.asarray(values, dtype=float)
    t_dst = np.asarray(t_dst, dtype=float)
    if v.ndim == 1:
        return np.interp(t_dst, t_src, v)
    return np.column_stack([np.interp(t_dst, t_src, v[:, j]) for j in range(v.shape[1])])


def detruncate(v) -> np.ndarray:
    """Integers written by a C ``(int16_t)`` cast of a float (truncation toward zero) back to the
    middle of the interval they stand for: the true value of 217 lies in [217, 218)."""
    a = np.asarray(v, dtype=float)
    return a + 0.5 * np.sign(a)
