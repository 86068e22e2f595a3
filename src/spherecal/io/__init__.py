"""Readers: files in, arrays out. The estimator never sees a file.

``read(path)`` returns a :class:`Recording` (x, y, z of one sensor, time if present, its unit when
the format states one, where it came from); ``stream(path)`` a re-readable source of blocks for
files too large to hold in memory. Formats, found from the content (and the extension):

=============  ==========================================================================
text           CSV / delimited text (:mod:`spherecal.io.text`)
serial         serial-monitor captures: MotionCal ``Raw:`` lines, number lines among chatter
npy            NumPy ``.npy`` (memory-mapped)
parquet        Apache Parquet (``pyarrow``; read in row groups)
ulog           PX4 ULog: sensor_mag, sensor_accel (raw; calibrated topics refused)
dataflash      ArduPilot DataFlash ``.bin``: MAG/MAG2/MAG3, IMU (corrected; undone with PARM)
tlog           MAVLink telemetry ``.tlog``: RAW_IMU, SCALED_IMU2/3 (undone with PARAM_VALUE)
rosbag         ROS 1 ``.bag`` and ROS 2 bags (sqlite3, MCAP): MagneticField, Imu (``rosbags``)
=============  ==========================================================================

Logs (:mod:`spherecal.io.logs`) deliver what the autopilot calls raw: its own calibration undone
with the parameters the log holds, or a refusal (exit 2) when it cannot be.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import InputError
from .. import axes as axes_mod
from . import logs, serial_lines, sources, text

STREAM_BYTES = 64 << 20  # text files larger than this are streamed by the command line
FORMATS = ("text", "serial", "npy", "parquet", "ulog", "dataflash", "tlog", "rosbag")
LOG_FORMATS = logs.FORMATS
TABLE_FORMATS = ("text", "npy", "parquet")  # tables whose x, y, z columns are chosen by name or index
_MAGIC = [(b"ULog\x01\x12\x35", "ulog"), (b"\xa3\x95\x80", "dataflash"), (b"#ROSBAG V2.0", "rosbag"),
          (b"\x89MCAP0\r\n", "rosbag"), (b"PAR1", "parquet"), (b"\x93NUMPY", "npy"), (b"SQLite format 3\x00", "rosbag")]
_EXT = {".ulg": "ulog", ".bin": "dataflash", ".tlog": "tlog", ".bag": "rosbag", ".db3": "rosbag", ".mcap": "rosbag",
        ".parquet": "parquet", ".pq": "parquet", ".npy": "npy"}


@dataclass
class Recording:
    """Raw readings of one sensor and where they came from.

    Attributes
    ----------
    xyz : numpy.ndarray, shape (n, 3)
        The readings, in the file's unit (axes remapped when ``axes`` is set).
    time : numpy.ndarray or None
        Their times in seconds, when the file has them.
    path, format, columns
        The file, its format (one of :data:`FORMATS`) and the columns or topic read.
    metadata : dict
        What the file said besides the readings (rate, instance, ...).
    units, sensor
        The unit and the sensor the format states (None when it does not say).
    axes : str or None
        The remap applied to ``xyz``.
    notes : list of str
        What the reader chose for the user (printed by the command line).
    log : LogSeries or None
        For a flight log: the series and the vehicle's own correction.

    Examples
    --------
    >>> from spherecal.cli.demo import demo_path
    >>> rec = read(demo_path())
    >>> rec.xyz.shape, rec.format, rec.sample_rate()
    ((22743, 3), 'text', 50.0)
    """

    xyz: np.ndarray
    time: np.ndarray | None
    path: str
    format: str
    columns: list = field(default_factory=list)
    metadata: dict = field(default_factory=dict)
    units: str | None = None  # the unit the format states (ROS: T; ULog: gauss, m/s^2; DataFlash: mG)
    sensor: str | None = None  # the sensor the format states
    axes: str | None = None  # the remap applied to xyz, if any
    notes: list = field(default_factory=list)  # what the reader chose for the user (printed by the CLI)
    log: "logs.LogSeries | None" = None  # for a flight log: the series and the vehicle's own correction

    def sample_rate(self) -> float | None:
        """Readings per second.

        Returns
        -------
        float or None
            From the time column (seconds, or ms by its name; the mean rate, as host timestamps
            are often bursty), else from the logger's metadata; None when neither says.
        """
        if self.time is not None and len(self.time) > 10:
            t = np.asarray(self.time, dtype=float)
            t = t[np.isfinite(t)]
            if len(t) > 10 and t[-1] > t[0]:
                step = float((t[-1] - t[0]) / (len(t) - 1)) * self._time_unit()
                return 1.0 / step if step > 0 else None
        return self._stated_rate()

    def _time_unit(self) -> float:
        """Seconds per unit of the time column (ms, us or ns by its name)."""
        name = (self.metadata.get("_time_column") or "").lower()
        if "ms" in name or "milli" in name:
            return 1e-3
        if "us" in name or "micro" in name:
            return 1e-6
        if name.endswith("ns") or "nano" in name:
            return 1e-9
        return 1.0

    def _stated_rate(self) -> float | None:
        """The rate the logger's metadata states (``Fs,50`` and the like), or None."""
        for k in ("Fs", "fs", "sample_rate", "sampling_rate", "rate", "Hz", "frequency"):
            if k in self.metadata:
                try:
                    return float(self.metadata[k])
                except (TypeError, ValueError):
                    pass
        return None

    def seconds(self) -> np.ndarray | None:
        """The readings' time stamps in seconds.

        Returns
        -------
        numpy.ndarray or None
            The time column (ms or us by its name converted), or the reading number over the
            logger's stated rate; None when neither is known.
        """
        if self.time is not None:
            return np.asarray(self.time, dtype=float) * self._time_unit()
        fs = self._stated_rate()
        return np.arange(len(self.xyz)) / fs if fs else None

    def select(self, rows: np.ndarray, note: str) -> "Recording":
        """The readings of ``rows`` only (a part of the recording), with ``note`` among the notes.

        Parameters
        ----------
        rows : numpy.ndarray
            Row numbers (or a boolean mask) of the readings to keep.
        note : str
            What was selected, for the user.

        Returns
        -------
        Recording
        """
        t = self.seconds()
        meta = dict(self.metadata, _time_column="t_s") if t is not None else dict(self.metadata)
        return replace(self, xyz=self.xyz[rows], time=None if t is None else t[rows], metadata=meta,
                       notes=[*self.notes, note])

    def init_time(self) -> float | None:
        """Length of the initial still period.

        Returns
        -------
        float or None
            Seconds, when the logger recorded it (an ``Initialization time`` line, say).
        """
        for k, v in self.metadata.items():
            if "init" in str(k).lower():
                try:
                    return float(v)
                except (TypeError, ValueError):
                    return None
        return None

    def source_info(self) -> dict:
        """Where the readings came from, for a calibration's metadata.

        Returns
        -------
        dict
            path, name, format, columns, the file's SHA-256, rows (and the axes, topic, instance...).
        """
        return {"path": str(self.path), "name": Path(self.path).name, "format": self.format,
                "columns": list(self.columns), "sha256": sha256(self.path), "rows": int(len(self.xyz)),
                **({"axes": self.axes} if self.axes else {}),
                **({k: v for k, v in self.metadata.items() if k in ("topic", "instance", "message", "device_id",
                                                                     "logged")})}


def sha256(path: str | Path) -> str:
    """The SHA-256 of a file (of every file of a folder, in sorted order, for a ROS 2 bag).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    str
        64 hexadecimal digits.
    """
    path = sources.readable(path)
    p = Path(path)
    h = hashlib.sha256()
    files = sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else [p]
    for f in files:
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


def detect_format(path: str | Path) -> str:
    """The format of a file, from its first bytes (and its extension).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    str
        One of :data:`FORMATS`.

    Raises
    ------
    InputError
        Missing, a folder that is not a ROS 2 bag, an extension that does not match the content,
        UTF-16 text, or a binary file of unknown format.
    """
    path = sources.readable(path)
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file")
    if p.is_dir():
        if (p / "metadata.yaml").exists() or any(p.glob("*.db3")) or any(p.glob("*.mcap")):
            return "rosbag"
        raise InputError(f"{p}: is a folder, but not a ROS 2 bag (no metadata.yaml); expected a file of readings")
    with open(p, "rb") as fh:
        head = fh.read(4096)
    for magic, fmt in _MAGIC:
        if head.startswith(magic):
            return fmt
    from .logs.common import looks_like_tlog

    if looks_like_tlog(head):
        return "tlog"
    ext = _EXT.get(p.suffix.lower())
    if ext is not None:
        raise InputError(f"{p}: the extension says {ext} but the content does not start like one "
                         "(truncated or a different format?)")
    if head.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise InputError(f"{p}: UTF-16 text (Excel's \"Unicode text\"); save it as UTF-8 (\"CSV UTF-8\") and read it again")
    if b"\x00" in head:
        raise InputError(f"{p}: a binary file of unknown format; expected text (CSV), .npy, Parquet, "
                         "PX4 ULog, ArduPilot DataFlash, a MAVLink .tlog or a ROS bag")
    lines = head.decode("utf-8", errors="replace").splitlines()[:60]
    return "serial" if serial_lines.is_serial_log(lines) else "text"


def _read_npy(path, columns) -> Recording:
    try:
        a = np.load(path, allow_pickle=False, mmap_mode="r")
    except (ValueError, OSError, EOFError) as exc:
        raise InputError(f"{path}: not a readable NumPy .npy file ({exc})") from exc
    kind = a.dtype.kind
    if a.dtype.names:
        raise InputError(f"{path}: a structured array (fields {', '.join(a.dtype.names)}); save the readings as a "
                         "plain (n, 3) array of numbers, e.g. np.column_stack([a['x'], a['y'], a['z']])")
    if kind == "c":
        raise InputError(f"{path}: holds complex numbers ({a.dtype}); expected real readings: save "
                         "np.real(a) if the imaginary parts are zero")
    if kind not in "iuf":
        what = {"U": "text", "S": "bytes", "b": "booleans", "M": "dates", "m": "time spans", "O": "Python objects",
                "V": "raw bytes"}.get(kind, str(a.dtype))
        raise InputError(f"{path}: holds {what} ({a.dtype}), expected numbers: an (n, 3) array of readings")
    if a.ndim != 2 or a.shape[1] < 3:
        raise InputError(f"{path}: expected a 2-D array with at least 3 columns, found shape {a.shape}")
    cols = _index_columns(columns, a.shape[1], path)
    return Recording(np.asarray(a[:, cols], dtype=float), None, str(path), "npy", [str(c) for c in cols])


def _index_columns(columns, width, path):
    if columns is None:
        if width == 3:
            return [0, 1, 2]
        raise InputError(f"{path}: the array has {width} columns; choose x, y, z with --columns (0-based)")
    try:
        cols = [int(c) for c in (columns.split(",") if isinstance(columns, str) else columns)]
    except ValueError:
        raise InputError(f"columns: this format has no names, expected three 0-based indices, found {columns!r}") from None
    if len(cols) != 3 or not all(0 <= c < width for c in cols):
        raise InputError(f"columns: expected three 0-based indices below {width}, found {cols}")
    return cols


def _parquet_columns(path, columns, sensor):
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise InputError("reading Parquet needs pyarrow: pip install 'spherecal[parquet]'") from None
    try:
        pf = pq.ParquetFile(str(path))
    except Exception as exc:
        raise InputError(f"{path}: not a readable Parquet file ({exc})") from exc
    names = pf.schema_arrow.names
    info = text.TableInfo(str(path), ",", len(names), list(names), 1, 0)
    cols = text.resolve_columns(info, columns, sensor)
    tcol = text.time_column(info)
    return pf, [names[i] for i in cols], (names[tcol] if tcol is not None else None)


def _read_parquet(path, columns, sensor) -> Recording:
    pf, names, tname = _parquet_columns(path, columns, sensor)
    parts, times = [], []
    for batch in pf.iter_batches(columns=names + ([tname] if tname else []), batch_size=1 << 18):
        parts.append(np.column_stack([batch.column(n).to_numpy(zero_copy_only=False) for n in names]).astype(float))
        if tname:
            times.append(batch.column(tname).to_numpy(zero_copy_only=False).astype(float))
    xyz = np.concatenate(parts) if parts else np.zeros((0, 3))
    return Recording(xyz, np.concatenate(times) if times else None, str(path), "parquet", names,
                     {"_time_column": tname} if tname else {})


def _read_serial(path, columns, sensor) -> Recording:
    cols = None
    if columns is not None:
        cols = _index_columns(columns, 10**6, path)
    with open(path, "r", encoding="utf-8", errors="replace") as fh:
        xyz, units, counts = serial_lines.read_lines(fh, sensor, cols)
    if len(xyz) == 0:
        raise InputError(f"{path}: no readings found among {counts['chatter'] + counts['other_width']} lines: expected "
                         "MotionCal 'Raw:' lines or lines of three numbers (choose wider lines' columns with --columns)")
    return Recording(xyz, None, str(path), "serial", ["x", "y", "z"], {"lines": counts}, units=units,
                     sensor=sensor if units else None)


_NAMES = {"ulog": "a PX4 ULog", "dataflash": "an ArduPilot DataFlash log", "tlog": "a MAVLink telemetry log",
          "rosbag": "a ROS bag",
          "parquet": "a Parquet file", "npy": "a NumPy .npy file"}


def check_format(path: str | Path, fmt: str) -> None:
    """Check a format given by the user (``--format``) against what the file starts with, so that
    a CSV read as a DataFlash log is one clear error, not pages of a parser's complaints.

    Parameters
    ----------
    path : str or Path
    fmt : str
        One of :data:`FORMATS`.

    Raises
    ------
    InputError
        An unknown format, or a file that does not start like one (with the format it looks like).
    """
    path = sources.readable(path)
    if fmt not in FORMATS:
        raise InputError(f"format: expected one of {', '.join(FORMATS)}, found {fmt!r}")
    if fmt in ("text", "serial"):
        return
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file")
    if p.is_dir():
        if fmt != "rosbag":
            raise InputError(f"{p}: is a folder; --format {fmt} reads a file")
        return
    with open(p, "rb") as fh:
        head = fh.read(64)
    if any(head.startswith(m) for m, f in _MAGIC if f == fmt):
        return
    if fmt == "tlog":
        from .logs.common import looks_like_tlog

        if looks_like_tlog(head):
            return
    try:
        found = detect_format(p)
    except InputError:
        found = None
    hint = (f"it looks like {found}: drop --format (or give --format {found})" if found
            else "is it truncated or of another format?")
    raise InputError(f"{p}: --format {fmt} was given but the file does not start like {_NAMES[fmt]}; {hint}")


def load_log(path: str | Path, *, format: str | None = None,
             params: str | Path | None = None) -> "logs.LogContents":
    """Every stream of a flight or robot log (:func:`spherecal.io.logs.load`).

    Parameters
    ----------
    path : str or Path
        A DataFlash ``.bin``, ULog ``.ulg``, MAVLink ``.tlog`` or ROS bag.
    format : str, optional
        One of :data:`LOG_FORMATS` (default: found from the content).
    params : str or Path, optional
        The vehicle's parameters for a log that lacks them.

    Returns
    -------
    LogContents
        Every series (raw readings, the vehicle's correction), the parameters and notes.

    Raises
    ------
    InputError
        Not a log, or a log whose corrections cannot be undone (the message says what is missing).
    """
    path = sources.readable(path)
    if format is not None:
        check_format(path, format)
    fmt = format or detect_format(path)
    if fmt not in logs.FORMATS:
        raise InputError(f"{path}: is {_NAMES.get(fmt, 'a ' + fmt + ' file')}, not a flight or robot log (expected a "
                         "DataFlash .bin, ULog .ulg, telemetry .tlog or ROS bag)")
    return logs.load(path, fmt, params)


def recording_of(series: "logs.LogSeries", path: str | Path, fmt: str, contents: "logs.LogContents | None" = None,
                 instance: int | None = None) -> Recording:
    """A :class:`Recording` of one series of a log.

    Parameters
    ----------
    series : LogSeries
        One sensor instance of :func:`load_log`'s contents.
    path : str or Path
    fmt : str
        The log's format.
    contents : LogContents, optional
        The whole log (its notes and the other instances are named in the recording's notes).
    instance : int, optional
        The instance the user chose (None: the reader chose it, and says so).

    Returns
    -------
    Recording
    """
    meta = {"topic" if fmt in ("ulog", "rosbag") else "message": series.source, "instance": int(series.instance),
            "logged": series.logged, "raw_from": series.how}
    if series.device_id is not None:
        meta["device_id"] = int(series.device_id)
    notes = list(series.notes)
    if contents is not None:
        notes = list(contents.notes) + notes
        others = [k for k in contents.keys(series.sensor) if k[1] != series.instance]
        if instance is None and others:
            notes.append(f"{series.label} was chosen; the log also holds {series.sensor} instance"
                         f"{'s' if len(others) > 1 else ''} {', '.join(str(k[1]) for k in others)} (choose with "
                         "--instance, counted from 0)")
        meta["available"] = contents.listing()
    if series.logged == "corrected":
        notes.append(f"{series.how}")
    if series.compensation is not None:
        notes.append(f"{series.label}: the vehicle's motor / power compensation is applied to the raw readings (the "
                     "part of its correction a new calibration keeps)")
    return Recording(series.for_fit(), series.time.copy(), str(path), fmt, [series.source], meta, series.units,
                     series.sensor, notes=notes, log=series)


def read(path: str | Path, *, columns: str | list | None = None, sensor: str | None = None,
         format: str | None = None, topic: str | None = None, instance: int | None = None,
         axes: str | None = None, progress: text.ProgressCallback | None = None,
         params: str | Path | None = None) -> Recording:
    """Read the x, y, z readings of one sensor from a file (optionally remapping its axes).

    For a flight or robot log, the raw readings: the autopilot's own correction undone with the
    parameters the log holds (or ``params``, a parameter file for logs without them).

    Parameters
    ----------
    path : str or Path
        The file (or a ROS 2 bag's folder).
    columns : str or list, optional
        The x, y, z columns, by name or 0-based index (default: found from the header).
    sensor : {"magnetometer", "accelerometer"}, optional
        Which sensor to read when the file holds both.
    format : str, optional
        One of :data:`FORMATS` (default: found from the content; a given one is checked).
    topic, instance : optional
        The log topic or message and the sensor instance (ULog, DataFlash, ROS).
    axes : str, optional
        A remap such as ``"-Y,+X,-Z"`` applied to the readings (:mod:`spherecal.axes`).
    progress : callable, optional
        Called as ``progress(bytes read, file size)`` while a text file is read
        (:func:`spherecal.io.text.iter_blocks`).
    params : str or Path, optional
        The vehicle's parameters (.param / .params) for a log that lacks them.

    Returns
    -------
    Recording

    Raises
    ------
    InputError
        The file is missing, of another format than given, or cannot be read as asked; the
        message names the file (and the line) and what to do.
    """
    path = sources.readable(path)
    if format is not None:
        check_format(path, format)
    fmt = format or detect_format(path)
    if fmt == "npy":
        rec = _read_npy(path, columns)
    elif fmt == "parquet":
        rec = _read_parquet(path, columns, sensor)
    elif fmt == "serial":
        rec = _read_serial(path, columns, sensor)
    elif fmt == "text":
        t = text.read_text(path, columns, sensor, progress=progress)
        meta = dict(t.info.metadata)
        tcol = text.time_column(t.info)
        if tcol is not None:
            meta["_time_column"] = t.info.header[tcol]
        rec = Recording(t.xyz, t.time, str(path), "text", t.column_names, meta)
        if columns is None:
            rec.notes += text.column_notes(t.info, t.columns)
        skipped, partial = t.info.skipped
        if skipped or partial:
            names = ",".join(t.column_names)
            rec.notes.append(f"{path}: {skipped + partial} rows without {names} were skipped"
                             + (f" ({partial} with only some of them)" if partial else "")
                             + " (rows of another sensor, or a logger that writes this one less often)")
    else:
        contents = logs.load(path, fmt, params)
        rec = recording_of(contents.select(sensor, instance, topic), path, fmt, contents, instance)
    if axes is not None:
        rec.xyz = axes_mod.remap(rec.xyz, axes)
        rec.axes = axes_mod.canonical(axes)
    if sources.note_for(path):
        rec.notes.insert(0, sources.note_for(path))
    return rec


def find_columns(path: str | Path, kind: str) -> str | None:
    """The x, y, z columns of one kind of sensor in a text file's header.

    Parameters
    ----------
    path : str or Path
    kind : {"gyroscope", "accelerometer", "magnetometer"}

    Returns
    -------
    str or None
        ``"gx,gy,gz"``-style names, or None when the file is not text or has no such triplet.
    """
    path = sources.readable(path)
    if detect_format(path) != "text":
        return None
    info = text.sniff(path)
    if not info.header:
        return None
    for stem, idx in text.triplets(info.header):
        if text.stem_kind(stem) == kind:
            return ",".join(info.header[i] for i in idx)
    return None


COVARIATE_NAMES = ("current", "curr", "amps", "battery_current", "throttle", "thr", "thrust", "pwm", "motor",
                   "temperature", "temp", "temp_c", "t_degc", "heater")


def covariate_columns(path: str | Path) -> list[str]:
    """The columns of a text file's header named like a covariate (a current, throttle or temperature).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    list of str
        Their names as the header spells them (empty when the file is not text or has none).
    """
    path = sources.readable(path)
    if detect_format(path) != "text":
        return []
    try:
        info = text.sniff(path)
    except InputError:
        return []
    return [h for h in info.header or [] if h.strip().lower() in COVARIATE_NAMES]


def stream(path: str | Path, *, columns: str | list | None = None, sensor: str | None = None,
           format: str | None = None, axes: str | None = None, progress: text.ProgressCallback | None = None,
           lazy: bool = False, **kw) -> tuple:
    """A re-readable source of blocks for a file too large to hold.

    Parameters
    ----------
    path, columns, sensor, format, axes, progress
        As for :func:`read` (``progress`` is called on every pass over a text file).
    lazy : bool
        A plain text block may come as a :class:`spherecal.io.text.LazyBlock` (parsed when its rows
        are asked for: ``numpy.asarray(block)``); for :func:`spherecal.fit.stream.fit_stream`,
        whose first pass takes a few thousand random rows. Not with ``axes``.
    **kw
        ``topic`` and ``instance`` for the formats read whole (logs).

    Returns
    -------
    tuple
        ``(make_blocks, column names)``: ``make_blocks()`` returns a fresh iterator of (k, 3)
        blocks and can be called more than once. Text and Parquet are read in blocks; other
        formats are read whole, once.

    Raises
    ------
    InputError
        As for :func:`read`.
    """
    path = sources.readable(path)
    if format is not None:
        check_format(path, format)
    fmt = format or detect_format(path)
    if fmt == "text":
        info, cols, gen = text.iter_xyz(path, columns, sensor, progress=progress, lazy=lazy and axes is None)
        names = [info.header[i] for i in cols] if info.header else [str(i) for i in cols]
    elif fmt == "parquet":
        pf, names, _ = _parquet_columns(path, columns, sensor)

        def gen():
            for batch in pf.iter_batches(columns=names, batch_size=1 << 18):
                yield np.column_stack([batch.column(n).to_numpy(zero_copy_only=False) for n in names]).astype(float)
    else:
        rec = read(path, columns=columns, sensor=sensor, format=fmt, progress=progress, **kw)
        names = rec.columns

        def gen():
            yield rec.xyz
    if axes is None:
        return gen, names
    return (lambda: (axes_mod.remap(b, axes) for b in gen())), names


__all__ = ["Recording", "read", "stream", "detect_format", "check_format", "find_columns", "sha256",
           "load_log", "recording_of", "FORMATS", "LOG_FORMATS", "TABLE_FORMATS", "STREAM_BYTES"]
