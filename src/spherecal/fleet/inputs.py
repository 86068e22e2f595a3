"""What a fleet run fits: the units (one device, or one device and session) found in the input, and
the per-device settings table.

Rules stated once here:

* **Folder or glob of recordings** (one device per file): every regular file under the folder (not
  hidden, sorted), or every file the glob matches. Without ``device_pattern`` the device is the
  file's path relative to the folder (or the glob's fixed part) without its extension; with it, the
  regular expression is searched in that relative path (``/`` separated) and its named groups
  ``device`` (required) and ``session`` (optional) give the unit. A file the pattern does not match
  is left out (counted in a note); two files giving the same device and session are refused.
* **Parquet dataset** (``device_column`` given): a file or folder, local or any fsspec URL,
  hive-partitioned or not. The devices come from the partition keys when the device column is one,
  else from reading the device (and session) column of each file, on the workers.
* **Settings table** (CSV with a ``device`` column, optional ``session``, and any of the settings of
  :data:`spherecal.fleet.recording.DEFAULTS`, with ``-`` or ``_``): a row overrides the run's settings
  for its device (and session; a row without session holds for every session of the device).
"""

from __future__ import annotations

import csv
import glob as glob_mod
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import InputError
from .recording import DEFAULTS

# how a settings-table cell is read, by setting (the others are text; an empty cell keeps the run's value)
_FLOATS = ("field", "prior", "lsb_per_g", "fs", "init_time")
_INTS = ("instance",)
_BOOLS = ("checks", "stream")


@dataclass(frozen=True)
class Unit:
    """One fit of a fleet run.

    Attributes
    ----------
    device, session : str
        The device and session (``""`` when there is no session) as written in the table.
    input : str
        The recording's path, or the dataset's URL.
    files : tuple of str
        For a dataset: the files holding the unit's rows (empty for a recording).
    filter : tuple
        For a dataset: the device value and session value as stored (to filter the rows by).
    overrides : dict
        Settings of this unit from the settings table.
    """

    device: str
    session: str
    input: str
    files: tuple = ()
    filter: tuple = ()
    overrides: dict = field(default_factory=dict)

    @property
    def key(self) -> tuple:
        """``(device, session)``: a unit's identity in the results table."""
        return (self.device, self.session)


def is_url(text: str) -> bool:
    """True for ``s3://...``-style fsspec URLs (not for Windows drive letters)."""
    return re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]+://", str(text)) is not None


def recording_files(input: str) -> tuple[list[str], str]:
    """The files of a folder or glob, and the base their device names are relative to.

    Parameters
    ----------
    input : str
        A folder, or a glob pattern (``logs/*/mag.csv``).

    Returns
    -------
    tuple
        ``(sorted file paths, base folder)``.

    Raises
    ------
    InputError
        Nothing to read.
    """
    p = Path(input)
    if p.is_dir():
        files = sorted(str(q) for q in p.rglob("*") if q.is_file()
                       and not any(part.startswith(".") for part in q.relative_to(p).parts))
        base = str(p)
    elif p.is_file():
        files, base = [str(p)], str(p.parent)
    else:
        files = sorted(f for f in glob_mod.glob(str(input), recursive=True) if os.path.isfile(f))
        fixed = re.split(r"[*?\[]", str(input), maxsplit=1)[0]
        base = fixed if fixed.endswith(("/", os.sep)) else os.path.dirname(fixed)
        base = base or "."
    if not files:
        raise InputError(f"INPUT: expected a folder of recordings, a glob or a Parquet dataset (with --device-column), "
                         f"found nothing to read at {input!r}")
    return files, base


def file_units(input: str, device_pattern: str | None = None) -> tuple[list[Unit], list[str]]:
    """The units of a folder or glob of recordings (one device per file, see the module docstring).

    Parameters
    ----------
    input : str
        Folder or glob.
    device_pattern : str, optional
        Regular expression with the named group ``device`` (and optionally ``session``).

    Returns
    -------
    tuple
        ``(units, notes)``.

    Raises
    ------
    InputError
        No files, a bad pattern, or two files for one device and session.
    """
    files, base = recording_files(input)
    rx = None
    if device_pattern:
        try:
            rx = re.compile(device_pattern)
        except re.error as exc:
            raise InputError(f"--device-pattern: not a regular expression ({exc}): {device_pattern!r}") from None
        if "device" not in rx.groupindex:
            raise InputError(f"--device-pattern: expected a named group (?P<device>...), found {device_pattern!r}")
    units, seen, skipped = [], {}, []
    for f in files:
        rel = Path(os.path.relpath(f, base)).as_posix()
        if rx is None:
            device, session = str(Path(rel).with_suffix("")), ""
        else:
            m = rx.search(rel)
            if m is None:
                skipped.append(rel)
                continue
            device = m.group("device")
            session = (m.group("session") or "") if "session" in rx.groupindex else ""
        key = (device, session)
        if key in seen:
            raise InputError(f"--device-pattern: {seen[key]} and {f} both give device {device!r}"
                             + (f" session {session!r}" if session else "")
                             + "; add a (?P<session>...) group or make the pattern tell them apart")
        seen[key] = f
        units.append(Unit(device, session, f))
    notes = []
    if skipped:
        notes.append(f"{len(skipped)} file(s) do not match --device-pattern and are left out (first: {skipped[0]})")
    if not units:
        raise InputError(f"--device-pattern: expected it to match some of the {len(files)} file(s) under {base}, "
                         f"found none (first path tried: {Path(os.path.relpath(files[0], base)).as_posix()})")
    return units, notes


def open_dataset(url: str, files: list | None = None):
    """The pyarrow dataset at ``url`` (or of some of its files), hive partitioning discovered.

    Parameters
    ----------
    url : str
        A Parquet file or folder, local or an fsspec URL.
    files : list of str, optional
        Only these files of it (paths on its filesystem).

    Returns
    -------
    tuple
        ``(pyarrow.dataset.Dataset, filesystem, root path)``.

    Raises
    ------
    InputError
        pyarrow or fsspec missing, or nothing readable at ``url``.
    """
    try:
        import fsspec
        import pyarrow.dataset as pds
    except ImportError:
        raise InputError("a Parquet dataset needs pyarrow and fsspec: pip install 'spherecal[fleet]'") from None
    try:
        fs, root = fsspec.core.url_to_fs(str(url))
        if files is None:
            ds = pds.dataset(root, filesystem=fs, format="parquet", partitioning="hive")
        else:
            base = root if fs.isdir(root) else os.path.dirname(root)
            ds = pds.dataset(list(files), filesystem=fs, format="parquet", partitioning="hive", partition_base_dir=base)
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"INPUT: cannot open {url} as a Parquet dataset ({type(exc).__name__}: {exc}); "
                         "give a Parquet file or folder") from None
    return ds, fs, root


def dataset_files(url: str, device_column: str, session_column: str | None) -> tuple[list[str], dict | None]:
    """The files of a Parquet dataset, and their devices when the device is a partition key.

    Parameters
    ----------
    url : str
    device_column, session_column : str
        The columns naming the device and the session.

    Returns
    -------
    tuple
        ``(file paths, {file: [(device, session)]} or None)``: None when the devices must be read
        from the files (:func:`devices_in_files`, run on the workers).

    Raises
    ------
    InputError
        A column that is not in the dataset, or a dataset without files.
    """
    import pyarrow.dataset as pds

    ds, _, _ = open_dataset(url)
    names = ds.schema.names
    for opt, col in (("--device-column", device_column), ("--session-column", session_column)):
        if col is not None and col not in names:
            raise InputError(f"{opt}: expected a column of {url} ({', '.join(names)}), found {col!r}")
    frags = list(ds.get_fragments())
    if not frags:
        raise InputError(f"INPUT: {url} holds no Parquet files")
    files = [f.path for f in frags]
    keys = {}
    for f in frags:
        part = pds.get_partition_keys(f.partition_expression) or {}
        if device_column not in part or (session_column and session_column not in part):
            return files, None
        keys[f.path] = [(part[device_column], part[session_column] if session_column else None)]
    return files, keys


def devices_in_files(url: str, files: list, device_column: str, session_column: str | None) -> dict:
    """Read the device (and session) column of some files of a dataset (a worker's task).

    Parameters
    ----------
    url : str
        The dataset.
    files : list of str
        Its files to read.
    device_column, session_column : str

    Returns
    -------
    dict
        ``{file: [(device, session), ...]}`` with the values as stored (session None without a
        session column).
    """
    out = {}
    for f in files:
        ds, _, _ = open_dataset(url, [f])
        cols = [device_column] + ([session_column] if session_column else [])
        t = ds.to_table(columns=cols)
        pairs = zip(t.column(device_column).to_pylist(),
                    t.column(session_column).to_pylist() if session_column else [None] * t.num_rows)
        out[f] = sorted(set(pairs), key=lambda k: (str(k[0]), str(k[1])))
    return out


def missing_id(v) -> bool:
    """A device id that is no id: null, NaN or empty."""
    return v is None or (isinstance(v, float) and v != v) or (isinstance(v, str) and not v.strip())


def unowned_files(by_file: dict) -> list[str]:
    """The files of a dataset that hold rows without a device id."""
    return sorted(f for f, pairs in by_file.items() if any(missing_id(d) for d, _ in pairs))


def dataset_units(url: str, by_file: dict) -> list[Unit]:
    """The units of a dataset from the devices of each file.

    Parameters
    ----------
    url : str
    by_file : dict
        ``{file: [(device, session), ...]}``.

    Returns
    -------
    list of Unit
        Sorted by device and session; each with the files holding its rows.
    """
    where: dict = {}
    for f, pairs in by_file.items():
        for dev, sess in pairs:
            if missing_id(dev):  # rows no device owns: left out, and said (dataset_units_notes)
                continue
            where.setdefault((dev, sess), []).append(f)
    units = []
    for (dev, sess), files in where.items():
        units.append(Unit(str(dev), "" if sess is None else str(sess), str(url), tuple(sorted(files)), (dev, sess)))
    return sorted(units, key=lambda u: u.key)


def read_settings_table(path: str) -> dict:
    """The per-device settings table (module docstring).

    Parameters
    ----------
    path : str
        A CSV file with a header.

    Returns
    -------
    dict
        ``{(device, session or None): {setting: value}}``.

    Raises
    ------
    InputError
        Not readable, no ``device`` column, an unknown column, a value of the wrong type, or a
        device given twice.
    """
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.DictReader(fh))
            header = rows[0].keys() if rows else []
    except OSError as exc:
        raise InputError(f"--settings: cannot read {path} ({exc.strerror or exc})") from None
    except (csv.Error, UnicodeDecodeError) as exc:
        raise InputError(f"--settings: {path} is not a CSV table ({exc})") from None
    if not rows:
        raise InputError(f"--settings: expected a header and one row per device in {path}, found no rows")
    names = {h: (h or "").strip().replace("-", "_") for h in header}
    if "device" not in names.values():
        raise InputError(f"--settings: expected a 'device' column in {path}, found {', '.join(map(str, header))}")
    unknown = [h for h, n in names.items() if n not in DEFAULTS and n not in ("device", "session")]
    if unknown:
        raise InputError(f"--settings: unknown column(s) {', '.join(map(str, unknown))} in {path}; expected device, "
                         f"session and settings among {', '.join(DEFAULTS)}")
    out = {}
    for line, row in enumerate(rows, start=2):
        vals = {names[h]: (v or "").strip() for h, v in row.items() if h is not None}
        dev = vals.pop("device")
        sess = vals.pop("session", "") or None
        if not dev:
            raise InputError(f"--settings: {path} line {line}: the device cell is empty")
        settings = {}
        for k, v in vals.items():
            if v == "":
                continue
            try:
                if k in _FLOATS:
                    settings[k] = float(v)
                elif k in _INTS:
                    settings[k] = int(v)
                elif k in _BOOLS:
                    if v.lower() not in ("true", "false", "yes", "no", "1", "0"):
                        raise ValueError(v)
                    settings[k] = v.lower() in ("true", "yes", "1")
                else:
                    settings[k] = v
            except ValueError:
                kind = "a number" if k in _FLOATS else "a whole number" if k in _INTS else "true or false"
                raise InputError(f"--settings: {path} line {line}: {k} expected {kind}, found {v!r}") from None
        if (dev, sess) in out:
            raise InputError(f"--settings: {path} line {line}: device {dev!r}" + (f" session {sess!r}" if sess else "")
                             + " is given twice")
        out[(dev, sess)] = settings
    return out


def apply_settings(units: list[Unit], table: dict) -> tuple[list[Unit], list[str]]:
    """Attach the settings-table rows to the units (a session row before the device's row).

    Parameters
    ----------
    units : list of Unit
    table : dict
        From :func:`read_settings_table`.

    Returns
    -------
    tuple
        ``(units with their overrides, notes)``: a note names the table's devices the input lacks.
    """
    used, out = set(), []
    for u in units:
        over = {}
        for k in ((u.device, None), (u.device, u.session or None)):
            if k in table:
                over.update(table[k])
                used.add(k)
        out.append(Unit(u.device, u.session, u.input, u.files, u.filter, over) if over else u)
    missing = [k for k in table if k not in used]
    notes = [f"{len(missing)} device(s) of the settings table are not in the input (first: {missing[0][0]})"] if missing else []
    return out, notes


def dataset_columns(names: list, s: Any, exclude: tuple) -> tuple[list, str | None]:
    """The x, y, z columns and the time column of a dataset, by the reader's rules for a table.

    Parameters
    ----------
    names : list of str
        The dataset's columns.
    s : object
        Settings (``columns``, ``sensor``).
    exclude : tuple of str
        The device and session columns (never readings).

    Returns
    -------
    tuple
        ``(three column names, time column or None)``.

    Raises
    ------
    InputError
        The columns cannot be found or are not in the dataset.
    """
    from ..io import text

    cols = [n for n in names if n not in exclude]
    info = text.TableInfo("the dataset", ",", len(cols), list(cols), 1, 0)
    idx = text.resolve_columns(info, s.columns, s.sensor)
    t = text.time_column(info)
    return [cols[i] for i in idx], (cols[t] if t is not None else None)
