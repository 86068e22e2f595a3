"""Delimited text (CSV) reader: what people actually log.

* header or none; delimiter comma, semicolon, tab or white space (sniffed);
* metadata lines above the header (``Fs,50.00``) are kept as ``key -> value``;
* columns chosen by name (case-insensitive) or 0-based index, or found automatically: an
  ``x, y, z`` triplet such as ``mx,my,mz``, ``mag_x_gauss,...`` or ``acc_x,...`` (gyroscope
  triplets are skipped unless asked for; ``sensor`` picks between a magnetometer and an
  accelerometer triplet);
* ``#`` comment lines and blank lines are skipped; any other bad line is an
  :class:`~spherecal.errors.InputError` naming the file and its line number;
* the file is read in blocks (``iter_blocks``), never whole, so memory does not grow with it;
* files of numbers only take the fast path (:func:`_parse_decimal`, pyarrow, numpy); the others
  (text columns, ISO time stamps, empty fields, a delimiter closing each line, decimal commas) are
  read by :mod:`spherecal.io.loose` with Python's :mod:`csv` module.
"""

from __future__ import annotations

import io as _io
import os
import re
import warnings
from dataclasses import dataclass, field
from functools import total_ordering
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from ..errors import InputError

_DELIMS = (",", ";", "\t", None)  # None: runs of white space
_SNIFF_BYTES = 1 << 16
_SNIFF_MAX_BYTES = 1 << 24  # a settings dump or 30 000 columns before the first data lines
_BLOCK_BYTES = 1 << 22
_MIN_RUN = 3
_AXIS_RE = re.compile(r"(?<![a-z])([xyz])(?![a-z])|(?<=[a-z])([xyz])$|^([xyz])(?=[a-z_])", re.I)
TIME_NAMES = ("t", "time", "t_s", "timestamp", "time_s", "ts", "seconds", "t_ms", "time_ms", "millis", "timestamp_ms",
              "t_us", "time_us", "timestamp_us", "micros", "t_ns", "time_ns", "timestamp_ns", "datetime", "date_time",
              "utc", "utc_time", "time_utc")


@dataclass
class TableInfo:
    """What was learnt about a text file before reading its data."""

    path: str
    delimiter: str | None
    n_columns: int
    header: list[str] | None
    data_line: int  # 1-based number of the first data line
    data_offset: int  # byte offset of the first data line
    metadata: dict = field(default_factory=dict)
    loose: bool = False  # read row by row (spherecal.io.loose): text columns, empty fields, decimal commas...
    decimal: str = "."
    trailing: bool = False  # a delimiter closes every line
    skipped: tuple = (0, 0)  # loose rows without x, y, z (all empty, some empty), counted once read

    def describe_columns(self) -> str:
        if self.header:
            return ", ".join(f"{i}:{h}" for i, h in enumerate(self.header))
        return f"{self.n_columns} unnamed columns (0..{self.n_columns - 1})"


def _split(line: str, delim: str | None) -> list[str]:
    return [t.strip() for t in (line.split(delim) if delim else line.split())]


def _numeric(tokens: list[str]) -> bool:
    if not tokens:
        return False
    try:
        for t in tokens:
            float(t)
    except ValueError:
        return False
    return True


def sniff(path) -> TableInfo:
    """Find delimiter, header, metadata and the first data line of a text file (the first 64 kB,
    and up to 16 MB when its first lines are longer: a settings dump, thousands of columns); lines
    of numbers only, else the loose layout of :func:`spherecal.io.loose.sniff_loose`."""
    p = Path(path)
    size = _SNIFF_BYTES
    while True:
        try:
            with open(p, "rb") as fh:
                head = fh.read(size)
        except OSError as exc:
            raise InputError(f"{p}: cannot open the file ({exc.strerror})") from exc
        try:
            return _sniff(p, head, size)
        except _NoData:
            if len(head) < size or size >= _SNIFF_MAX_BYTES or head.count(b"\n") >= 2000:
                raise
        size *= 4


class _NoData(InputError):
    """No data lines in the first bytes read (more may be read)."""


def _sniff(p: Path, head: bytes, window: int) -> TableInfo:
    if b"\x00" in head:
        raise InputError(f"{p}: this is a binary file, expected text with one reading per line "
                         "(for flight logs and bags see the readers in spherecal.io)")
    if b"\n" not in head and head.count(b"\r") >= 2:  # several lines, none ended by a line feed
        raise InputError(f"{p}: the lines end with a carriage return alone (the classic Mac OS format), where a "
                         "line feed is expected; convert the file first, e.g. tr '\\r' '\\n' < old.csv > new.csv")
    bom = 3 if head.startswith(b"\xef\xbb\xbf") else 0  # Excel's "CSV UTF-8" starts with a byte-order mark
    text = head[bom:].decode("utf-8", errors="replace")
    lines = text.splitlines(keepends=True)
    if len(head) == window and lines and not lines[-1].endswith(("\n", "\r")):
        lines = lines[:-1]  # truncated by the sniff window
    stripped = [ln.strip() for ln in lines]
    best = None
    for delim in _DELIMS:
        # first run of >= _MIN_RUN consecutive numeric lines with the same width >= 3 (lines are split
        # as the search reaches them: it usually stops within the first few)
        toks = [None if not s or s.startswith("#") else False for s in stripped]  # False: not split yet
        run_start, width, run = None, None, 0
        for i, t in enumerate(toks):
            if best is not None and (run_start if run else i) > best[0]:
                break  # a run starting after the best one found cannot win
            if t is None:
                continue
            if t is False:
                t = toks[i] = _split(stripped[i], delim)
            if len(t) >= 3 and _numeric(t) and (width is None or len(t) == width):
                if run == 0:
                    run_start, width = i, len(t)
                run += 1
                if run >= _MIN_RUN or i == len(toks) - 1:
                    break
            else:
                run_start, width, run = None, None, 0
        lines_left = sum(t is not None for t in toks[run_start:]) if run_start is not None else 0
        tiny = sum(t is not None for t in toks) <= _MIN_RUN + 1  # a short run only in a file of a few lines
        if run_start is not None and (run >= _MIN_RUN or (tiny and run >= lines_left)):
            cand = (run_start, width, delim)
            if best is None or cand[0] < best[0] or (cand[0] == best[0] and cand[1] > best[1]):
                best = cand
    if best is None:
        from .loose import sniff_loose

        lay = sniff_loose(stripped, TIME_NAMES)
        if lay is None:
            raise _NoData(
                f"{p}: no data found: expected lines with at least 3 columns of numbers separated by commas, "
                "semicolons, tabs or spaces (optionally under a header line; text columns, time stamps and empty "
                "fields may stand beside them)" + _mixed_delimiters(stripped))
        start = lay["start"]
        meta = {}
        for i in range(start):
            s = stripped[i]
            if s and not s.startswith("#"):
                toks = _split(s, lay["delimiter"])
                if len(toks) >= 2 and toks != lay["header"]:
                    meta[toks[0]] = toks[1] if len(toks) == 2 else toks[1:]
        offset = bom + sum(len(ln.encode("utf-8", errors="replace")) for ln in lines[:start])
        return TableInfo(str(p), lay["delimiter"], lay["width"], lay["header"], start + 1, offset, meta, loose=True,
                         decimal=lay["decimal"], trailing=lay["trailing"])
    start, width, delim = best
    header = None
    meta = {}
    pre = [i for i in range(start) if stripped[i] and not stripped[i].startswith("#")]
    if pre:
        cand = _split(stripped[pre[-1]], delim)
        if len(cand) == width and not _numeric(cand):
            header = cand
            pre = pre[:-1]
    for i in pre:
        toks = _split(stripped[i], delim if delim else None)
        if len(toks) >= 2:
            meta[toks[0]] = toks[1] if len(toks) == 2 else toks[1:]
    offset = bom + sum(len(ln.encode("utf-8", errors="replace")) for ln in lines[:start])
    return TableInfo(str(p), delim, width, header, start + 1, offset, meta)


def _mixed_delimiters(stripped: list[str]) -> str:
    """'; the lines use different delimiters (...)' when lines of numbers split on different ones."""
    uses: dict = {}
    for i, s in enumerate(stripped[:400]):
        if not s or s.startswith("#"):
            continue
        for d in _DELIMS:
            t = _split(s, d)
            if len(t) >= 3 and _numeric(t):
                uses.setdefault(d, []).append(i + 1)
                break
    if len(uses) < 2:
        return ""
    parts = [f"{_delim_name(d)} on lines {', '.join(map(str, ln[:3]))}{'...' if len(ln) > 3 else ''}"
             for d, ln in uses.items()]
    return f"; the lines use different delimiters ({'; '.join(parts)}): write one delimiter throughout the file"


def _axis_key(name: str):
    """(stem, axis) if the name holds exactly one x/y/z axis token, e.g. 'mag_x_gauss' -> ('mag_#_gauss', 'x')."""
    low = name.lower()
    hits = [m for m in _AXIS_RE.finditer(low)]
    if len(hits) != 1:
        return None
    m = hits[0]
    axis = next(g for g in m.groups() if g)
    stem = low[:m.start()] + "#" + low[m.end():]
    return stem, axis


def triplets(header: list[str]) -> list[tuple[str, list[int]]]:
    """Column triplets (stem, [ix, iy, iz]) found in a header."""
    groups: dict[str, dict[str, int]] = {}
    for i, h in enumerate(header):
        k = _axis_key(h)
        if k:
            groups.setdefault(k[0], {}).setdefault(k[1], i)
    return [(stem, [g["x"], g["y"], g["z"]]) for stem, g in groups.items() if set(g) >= {"x", "y", "z"}]


def stem_kind(stem: str) -> str:
    """The sensor a column triplet's stem names (from :func:`triplets`): "gyroscope",
    "magnetometer", "accelerometer" or "unknown".

    Parameters
    ----------
    stem : str
        The name of the triplet with its axis letter replaced by ``#`` (``"mag_#_gauss"``).

    Returns
    -------
    str
        The sensor kind.

    Examples
    --------
    >>> stem_kind("gyro_#"), stem_kind("m#"), stem_kind("acc#_g"), stem_kind("temp_#")
    ('gyroscope', 'magnetometer', 'accelerometer', 'unknown')
    """
    s = stem.replace("#", "").strip("_- .")
    if any(s.startswith(g) for g in ("gyr", "gyro", "rate", "omega")) or s in ("g", "w", "gyr"):
        return "gyroscope"
    if any(s.startswith(m) for m in ("mag", "compass", "field")) or s in ("m", "b", "h"):
        return "magnetometer"
    if s.startswith("acc") or s in ("a", "acc", "accel"):
        return "accelerometer"
    return "unknown"


def resolve_columns(info: TableInfo, columns=None, sensor: str | None = None) -> list[int]:
    """0-based indices of the x, y, z columns."""
    p = info.path
    if columns is not None:
        if isinstance(columns, str):
            columns = [c.strip() for c in columns.split(",") if c.strip()]
        columns = list(columns)
        if len(columns) != 3:
            raise InputError(f"columns: expected three columns (x, y, z), found {len(columns)}: {columns}")
        out = []
        for c in columns:
            if isinstance(c, (int, np.integer)) or (isinstance(c, str) and re.fullmatch(r"-?\d+", c)):
                i = int(c)
                if not 0 <= i < info.n_columns:
                    raise InputError(f"columns: index {i} is out of range for {p}, which has "
                                     f"{info.n_columns} columns ({info.describe_columns()})")
                out.append(i)
                continue
            if not info.header:
                raise InputError(f"columns: {c!r} is a name but {p} has no header line; use 0-based "
                                 f"indices ({info.describe_columns()})")
            names = [h.lower() for h in info.header]
            if c.lower() not in names:
                raise InputError(f"columns: no column named {c!r} in {p}; it has {info.describe_columns()}")
            out.append(names.index(c.lower()))
        return out
    if info.header:
        names = [h.lower() for h in info.header]
        if {"x", "y", "z"} <= set(names):
            return [names.index("x"), names.index("y"), names.index("z")]
        found = [(stem, idx, stem_kind(stem)) for stem, idx in triplets(info.header)]
        if sensor:
            pick = [f for f in found if f[2] == sensor]
            if len(pick) == 1:
                return pick[0][1]
        usable = [f for f in found if f[2] != "gyroscope"]
        if len(usable) == 1:
            return usable[0][1]
        if len(usable) > 1:
            opts = "; ".join(",".join(info.header[i] for i in f[1]) for f in usable)
            raise InputError(
                f"{p}: several x/y/z column groups ({opts}): choose one with --columns "
                f"(e.g. --columns {','.join(info.header[i] for i in usable[0][1])}) or with --sensor"
            )
    if info.n_columns == 3:
        return [0, 1, 2]
    if info.n_columns == 4 and info.header and info.header[0].lower() in TIME_NAMES:
        return [1, 2, 3]
    raise InputError(
        f"{p}: cannot tell which columns hold x, y, z among {info.describe_columns()}: "
        "choose them with --columns (names or 0-based indices)"
    )


def column_notes(info: TableInfo, chosen: list[int]) -> list[str]:
    """A note when the columns were chosen among several x/y/z groups of the header (say which)."""
    if not info.header:
        return []
    groups = [idx for stem, idx in triplets(info.header) if stem_kind(stem) != "gyroscope"]
    names = [h.lower() for h in info.header]
    if {"x", "y", "z"} <= set(names):
        plain = [names.index("x"), names.index("y"), names.index("z")]
        if plain not in groups:
            groups.append(plain)
    others = [g for g in groups if g != list(chosen)]
    if not others:
        return []
    show = lambda g: ",".join(info.header[i] for i in g)  # noqa: E731
    return [f"{info.path}: used the columns {show(chosen)} among the x/y/z groups "
            f"{'; '.join(show(g) for g in [list(chosen)] + others)}; choose another with --columns"]


def time_column(info: TableInfo) -> int | None:
    if not info.header:
        return None
    for i, h in enumerate(info.header):
        if h.lower() in TIME_NAMES:
            return i
    return None


def _parse_slow(block: bytes, info: TableInfo, first_line: int) -> np.ndarray:
    rows = []
    for k, raw in enumerate(block.split(b"\n")):
        s = raw.decode("utf-8", errors="replace").strip()
        if not s or s.startswith("#"):
            continue
        toks = _split(s, info.delimiter)
        try:
            vals = [float(t) for t in toks]
        except ValueError:
            vals = None
        if vals is None or len(vals) != info.n_columns:
            shown = s if len(s) <= 80 else s[:77] + "..."
            raise InputError(
                f"{info.path}, line {first_line + k}: expected {info.n_columns} numbers separated by "
                f"{_delim_name(info.delimiter)}, found {shown!r}"
            )
        rows.append(vals)
    return np.asarray(rows, dtype=float).reshape(-1, info.n_columns)


def _delim_name(d):
    return {",": "commas", ";": "semicolons", "\t": "tabs", None: "spaces"}[d]


_arrow = None
ARROW_MIN_BYTES = 48 << 20  # importing pyarrow and its first read cost about 0.4 s


def _parse_arrow(block: bytes, info: TableInfo) -> np.ndarray | None:
    """pyarrow's CSV reader (multi-threaded, about 3 x numpy's on this project's machine) on a plain
    block: a one-character delimiter, no comments; None when pyarrow is missing or the block is not
    plain (the other parsers then read it and report any bad line)."""
    global _arrow
    if _arrow is None:
        try:
            import pyarrow as pa
            import pyarrow.csv as pc
        except ImportError:
            _arrow = False
        else:
            _arrow = (pa, pc)
    if not _arrow or info.delimiter is None or len(info.delimiter) != 1 or b"#" in block:
        return None
    pa, pc = _arrow
    names = [f"c{i}" for i in range(info.n_columns)]
    try:
        table = pc.read_csv(pa.py_buffer(block), read_options=pc.ReadOptions(column_names=names),
                            parse_options=pc.ParseOptions(delimiter=info.delimiter),
                            convert_options=pc.ConvertOptions(column_types={n: pa.float64() for n in names}))
    except (pa.ArrowInvalid, pa.ArrowTypeError, ValueError):
        return None
    if table.num_rows == 0 or any(c.null_count for c in table.columns):
        return None
    return np.column_stack([c.to_numpy() for c in table.columns])


_FAST_CODES = frozenset(b"0123456789-+.\n")  # bytes of a number or a line end (not delimiters)
_NUMBER_BYTES = b"0123456789-+.\r\n"  # with the delimiter, the only bytes of a fast block
_MAX_TOKEN = 16  # bytes of one number on the fast path: at most 15 digits, exact as int64 and float64


def _parse_decimal(block: bytes, info: TableInfo) -> np.ndarray | None:
    """The common case at memory speed: integers or fixed-point decimals (``-12``, ``3.250``), one
    delimiter character, every line complete. Each column's numbers must all have the same number
    of decimals (what ``printf("%.3f")`` writes); the digits are read as integers by numpy's C
    parser and divided by the power of ten, which is the correctly rounded value ``strtod`` gives
    (both operands are exact in float64 and IEEE division rounds correctly), so the array is the
    one ``numpy.loadtxt`` reads. None on anything else (exponents, comments, blank lines, varying
    decimals, a missing field): the general parsers read such a block and report a bad line."""
    delim = info.delimiter
    if delim is None or len(delim) != 1 or not block:
        return None
    dcode = ord(delim)
    if dcode in _FAST_CODES or dcode > 127 or dcode in (0, 13):
        return None  # the delimiter must be one ASCII byte that is not part of a number or a line end
    ncol = info.n_columns
    if block.translate(None, _NUMBER_BYTES + delim.encode()):
        return None  # a byte that is not a digit, sign, point, delimiter or line end
    b = np.frombuffer(block, dtype=np.uint8)
    if b"\r" in block:
        # A CR is a line end only before a LF (CRLF) or as the block's last byte, as loadtxt reads it;
        # dropping any other CR would join two lines into one row ("4,5\r6,7\n" read as 4, 56, 7)
        cr = np.flatnonzero(b == 13)
        cr = cr[cr < len(b) - 1]
        if len(cr) and (b[cr + 1] != 10).any():
            return None
        b = b[b != 13]
        if not len(b):
            return None
    if b[-1] != 10:
        b = np.append(b, np.uint8(10))
    plus = b"+" in block
    if dcode == 44 and not plus:  # "," : the only bytes below "-" are then the delimiter and the line end
        seps = np.flatnonzero(b < 45)
    elif dcode == 9:  # tab: the only bytes below 11
        seps = np.flatnonzero(b < 11)
    else:
        seps = np.flatnonzero((b == dcode) | (b == 10))
    if len(seps) == 0 or len(seps) % ncol:
        return None
    kinds = b[seps].reshape(-1, ncol)
    if (kinds[:, -1] != 10).any() or (ncol > 1 and (kinds[:, :-1] == 10).any()):
        return None  # a line with too few or too many fields
    starts = np.empty_like(seps)
    starts[0] = 0
    starts[1:] = seps[:-1] + 1
    width = seps - starts
    if width.min() < 1 or width.max() > _MAX_TOKEN:
        return None  # an empty field or a number too long to be exact
    def digit(at):  # the bytes at these positions are digits
        v = b[at]
        return (v >= 48) & (v <= 57)

    # numpy's parser refuses a sign that is not at the start of a number ("1-2", "--1", "1.-2" once
    # the point is gone) but reads a lone "-" or "+" as 0: a field of one sign, or of a sign and a
    # point, must not reach it (only fields of one or two bytes can be such)
    short = np.flatnonzero(width <= 2)
    if len(short):
        first = b[starts[short]]
        signed = (first == 45) | (first == 43)
        if (signed & ((width[short] == 1) | (b[np.minimum(starts[short] + 1, len(b) - 1)] == 46))).any():
            return None
    dots = np.flatnonzero(b == 46) if b"." in block else np.zeros(0, dtype=np.intp)
    if len(dots) and not ((digit(np.maximum(dots - 1, 0)) & (dots > 0)) | digit(dots + 1)).all():
        return None  # a point with no digit beside it
    scale = None
    if len(dots):
        tok = np.searchsorted(seps, dots)  # the field each point is in
        if len(tok) > 1 and (np.diff(tok) == 0).any():
            return None  # two points in one field
        has = np.zeros(len(seps), dtype=bool)
        has[tok] = True
        decimals = np.zeros(len(seps), dtype=np.int64)
        decimals[tok] = seps[tok] - dots - 1
        has, decimals = has.reshape(-1, ncol), decimals.reshape(-1, ncol)
        if (has != has[0]).any() or (decimals != decimals[0]).any():
            return None  # a column whose numbers differ in their decimals
        scale = 10.0 ** decimals[0]
    b_signed = b
    if scale is not None:
        b = b[b != 46]
    raw = block if (scale is None and len(b) == len(block)) else b.tobytes()  # no CR or point taken out
    text = raw.replace(b"\n", delim.encode()).decode("ascii")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            vals = np.fromstring(text, dtype=np.int64, sep=delim)
    except (ValueError, DeprecationWarning):
        return None
    if len(vals) != len(seps):
        return None
    out = vals.astype(float)
    zeros = np.flatnonzero(vals == 0)
    if len(zeros):  # "-0" and "-0.00" are negative zeros, as strtod reads them
        out[zeros[b_signed[starts[zeros]] == 45]] = -0.0
    out = out.reshape(-1, ncol)
    if scale is not None:
        out /= scale
    return out


def _parse_block(block: bytes, info: TableInfo, first_line: int, fast: bool = False) -> np.ndarray:
    """The fixed-point fast path (:func:`_parse_decimal`; on two cores faster than pyarrow's
    reader once its threads and conversion are counted: 1.4 vs 2.3 s per 10^7 rows), else
    pyarrow's CSV reader (``fast``: a large file, when it is installed and the block is plain),
    else numpy's C parser, on a block of whole lines; on any irregularity the line-by-line parser
    finds the bad line and reports it with its number."""
    arr = _parse_decimal(block, info)
    if arr is None and fast:
        arr = _parse_arrow(block, info)
    if arr is not None:
        return arr
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            arr = np.loadtxt(_io.BytesIO(block), delimiter=info.delimiter, comments="#", dtype=float, ndmin=2)
    except ValueError:
        return _parse_slow(block, info, first_line)
    if arr.size == 0:
        return np.zeros((0, info.n_columns))
    if arr.shape[1] != info.n_columns:
        return _parse_slow(block, info, first_line)
    return arr


ProgressCallback = Callable[[int, int], None]  # progress(bytes read so far, file size)


@total_ordering
class LineNumber:
    """The 1-based number of the line that starts at byte ``offset`` of a data block, counted only
    when a message needs it (counting every block's lines cost a pass over each block; a bad line is
    rare): an int in arithmetic and comparisons."""

    def __init__(self, info: TableInfo, offset: int):
        self._info, self._offset, self._value = info, offset, None

    def __int__(self) -> int:
        if self._value is None:
            n, todo = self._info.data_line, self._offset - self._info.data_offset
            with open(self._info.path, "rb") as fh:
                fh.seek(self._info.data_offset)
                while todo > 0:
                    chunk = fh.read(min(todo, 1 << 22))
                    if not chunk:
                        break
                    n += chunk.count(b"\n")
                    todo -= len(chunk)
            self._value = n
        return self._value

    __index__ = __int__

    def __add__(self, k) -> int:
        return int(self) + int(k)

    __radd__ = __add__

    def __sub__(self, k) -> int:
        return int(self) - int(k)

    def __rsub__(self, k) -> int:
        return int(k) - int(self)

    def __eq__(self, other) -> bool:
        return int(self) == int(other)

    def __lt__(self, other) -> bool:
        return int(self) < int(other)

    def __hash__(self) -> int:
        return hash(int(self))

    def __repr__(self) -> str:
        return str(int(self))

_PLAIN_LINE_BYTES = 100  # a plain block's lines are shorter: every number is below 1e99 in magnitude


class LazyBlock:
    """A block of a streamed text file whose rows are parsed when asked for.

    ``numpy.asarray(block)`` parses every row (once: the array is kept). A *plain* block
    (:attr:`all_usable`: every line holds only digits, signs, points and the delimiter, no exponent,
    ``nan``, comment or blank line, and is shorter than 100 bytes) holds only rows of finite numbers
    below 1e99 in magnitude, usable by the fit (within its +-1e100) before they are parsed: for it
    ``len()`` is known from the line ends and :meth:`rows` parses only the rows asked for (a random
    sample takes a few thousand of a file's millions). A block that is not plain is parsed when its
    length or rows are asked for. A malformed line is reported as the parsed block reports it, with
    its line number.
    """

    def __init__(self, block: bytes, info: TableInfo, first_line: int, fast: bool, columns):
        self._block, self._info, self._first, self._fast = block, info, first_line, fast
        self._columns = list(columns)
        self._ends: np.ndarray | None = None
        self._plain: bool | None = None
        self._array: np.ndarray | None = None

    @property
    def all_usable(self) -> bool:
        """True for a plain block (see the class docstring); checked once, when first asked."""
        if self._plain is None:
            self._plain = self._check()
        return self._plain

    def _check(self) -> bool:
        block, delim = self._block, self._info.delimiter
        if delim is None or len(delim) != 1 or not block.endswith(b"\n") or block[0:1] in (b"\r", b"\n"):
            return False
        if block.translate(None, b"0123456789+-.\r\n" + delim.encode()):
            return False  # some other byte
        if b"\r" in block and block.count(b"\r") != block.count(b"\r\n"):
            return False  # a carriage return inside a line
        ends = np.flatnonzero(np.frombuffer(block, dtype=np.uint8) == 10)
        widths = np.diff(ends, prepend=-1)  # line lengths + 1
        if widths.min() <= 1 or widths.max() > _PLAIN_LINE_BYTES:
            return False  # a blank line (not a row) or a line long enough for a huge number
        self._ends = ends
        return True

    @property
    def materialised(self) -> bool:
        """True once every row has been parsed."""
        return self._array is not None

    def __len__(self) -> int:
        if self._array is None and self.all_usable:
            return len(self._ends)
        return len(np.asarray(self))

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        if self._array is None:
            arr = _parse_block(self._block, self._info, self._first, self._fast)
            self._array = np.ascontiguousarray(arr[:, self._columns])
        return self._array if dtype is None else self._array.astype(dtype, copy=False)

    def rows(self, index) -> np.ndarray:
        """The rows at ``index`` (0-based, increasing), parsed: (k, columns) floats."""
        index = np.asarray(index, dtype=np.intp)
        if self._array is not None or not self.all_usable or len(index) > len(self) // 8:
            return np.asarray(self)[index]
        if not len(index):
            return np.zeros((0, len(self._columns)))
        starts = np.concatenate([[0], self._ends[:-1] + 1])
        blk = self._block
        part = b"".join([blk[a:b] for a, b in zip(starts[index].tolist(), (self._ends[index] + 1).tolist())])
        try:
            arr = _parse_block(part, self._info, self._first)
        except InputError:
            arr = None
        if arr is None or len(arr) != len(index):  # a bad line among them: the whole block names it
            return np.asarray(self)[index]
        return np.ascontiguousarray(arr[:, self._columns])


def iter_blocks(info: TableInfo, block_bytes: int = _BLOCK_BYTES, progress: ProgressCallback | None = None,
                lazy_columns=None, columns=None, extra=()) -> Iterator[np.ndarray]:
    """Yield (k, n_columns) float arrays of consecutive data rows.

    Parameters
    ----------
    info : TableInfo
        What :func:`sniff` learnt about the file.
    block_bytes : int
        Bytes read at a time (a block ends at the last complete line).
    progress : callable, optional
        Called as ``progress(bytes read so far, file size)`` after each block is read (the command
        line draws a progress bar with it; the library itself never draws anything).
    lazy_columns : list of int, optional
        Yield each block as a :class:`LazyBlock` of these columns (parsed when its rows are asked
        for) instead of parsing it now (a file with a one-character delimiter).
    columns, extra : list of int, optional
        For a loosely read file (``info.loose``): the x, y, z columns (a row with them empty is
        skipped) and other columns to parse (the time); the rest stay NaN.

    Yields
    ------
    numpy.ndarray or LazyBlock
        The rows of one block, shape (k, ``info.n_columns``) (a :class:`LazyBlock` of
        ``lazy_columns`` when asked for).

    Raises
    ------
    InputError
        A line that is not ``info.n_columns`` numbers (the message names the file and the line).
    """
    total = file_size(info.path)
    if info.loose:
        from .loose import iter_loose

        cols = list(columns if columns is not None else lazy_columns if lazy_columns is not None else
                    range(info.n_columns))
        tcol = time_column(info)
        for arr in iter_loose(info, cols + [c for c in extra if c not in cols], cols, tcol, info.data_line):
            if progress is not None:
                progress(total, total)
            yield arr
        return
    fast = total >= ARROW_MIN_BYTES  # pyarrow pays for its start-up on files this large
    offset = info.data_offset  # of the next block, in the file
    lazy = lazy_columns is not None and info.delimiter is not None and len(info.delimiter) == 1
    with open(info.path, "rb") as fh:
        fh.seek(info.data_offset)
        tail = b""
        while True:
            chunk = fh.read(block_bytes)
            if not chunk:
                break
            chunk = tail + chunk
            cut = chunk.rfind(b"\n")
            if cut < 0:
                tail = chunk
                continue
            block, tail = chunk[:cut + 1], chunk[cut + 1:]
            if progress is not None:
                progress(fh.tell(), total)
            line_no = LineNumber(info, offset)
            arr = LazyBlock(block, info, line_no, fast, lazy_columns) if lazy else _parse_block(block, info, line_no, fast)
            offset += len(block)
            if len(arr):
                yield arr
        if tail.strip():
            arr = _parse_block(tail, info, LineNumber(info, offset), fast)
            if len(arr):
                yield arr


@dataclass
class Table:
    """Readings read from a file: x, y, z (and time if the file had a time column)."""

    xyz: np.ndarray
    time: np.ndarray | None
    info: TableInfo
    columns: list[int]

    @property
    def column_names(self) -> list[str]:
        if self.info.header:
            return [self.info.header[i] for i in self.columns]
        return [str(i) for i in self.columns]


def read_text(path: str | Path, columns: str | list | None = None, sensor: str | None = None,
              progress: ProgressCallback | None = None) -> Table:
    """Read the x, y, z columns (and time) of a delimited text file, into one preallocated array.

    Parameters
    ----------
    path : str or Path
    columns, sensor : optional
        Choose the columns as in :func:`resolve_columns`.
    progress : callable, optional
        Called as in :func:`iter_blocks`.

    Returns
    -------
    Table

    Raises
    ------
    InputError
        No data, unknown columns, or a bad line (named by its number).
    """
    info = sniff(path)
    cols = resolve_columns(info, columns, sensor)
    tcol = time_column(info)
    want = cols + ([tcol] if tcol is not None else [])
    out, n = None, 0
    for arr in iter_blocks(info, progress=progress, columns=cols, extra=[tcol] if tcol is not None else []):
        sel = arr[:, want]
        if out is None:  # estimate the rows from the first block's bytes per line
            est = int(file_size(path) / max(_BLOCK_BYTES / max(len(arr), 1), 1) * 1.05) + len(arr) + 16
            out = np.empty((max(est, len(arr)), len(want)))
        if n + len(sel) > len(out):
            grown = np.empty((int((n + len(sel)) * 1.3) + 16, len(want)))
            grown[:n] = out[:n]
            out = grown
        out[n:n + len(sel)] = sel
        n += len(sel)
    if out is None:
        out = np.zeros((0, len(want)))
    data = out[:n]
    xyz = np.ascontiguousarray(data[:, :3]) if tcol is not None else data
    t = data[:, 3].copy() if tcol is not None else None
    return Table(xyz, t, info, cols)


def iter_xyz(path: str | Path, columns: str | list | None = None, sensor: str | None = None,
             block_bytes: int = _BLOCK_BYTES, progress: ProgressCallback | None = None, lazy: bool = False) -> tuple:
    """The x, y, z blocks of a very large text file, for streaming.

    Parameters
    ----------
    path, columns, sensor
        As for :func:`read_text`.
    block_bytes : int
        Bytes read at a time.
    progress : callable, optional
        As in :func:`iter_blocks` (called on every pass).
    lazy : bool
        Blocks come as :class:`LazyBlock` objects (for a consumer that needs only some rows of a
        pass: :func:`spherecal.fit.stream.fit_stream`'s random sample).

    Returns
    -------
    tuple
        ``(info, columns, gen)``: the :class:`TableInfo`, the 0-based columns, and ``gen()``
        returning a fresh iterator of (k, 3) blocks.

    Raises
    ------
    InputError
        No data or unknown columns (a bad line is raised by the iterator).
    """
    info = sniff(path)
    cols = resolve_columns(info, columns, sensor)

    def gen():
        for arr in iter_blocks(info, block_bytes, progress, lazy_columns=cols if lazy and not info.loose else None,
                               columns=cols):
            yield arr if isinstance(arr, LazyBlock) else np.ascontiguousarray(arr[:, cols])

    return info, cols, gen


def file_size(path) -> int:
    try:
        return os.path.getsize(path)
    except OSError:
        return 0
