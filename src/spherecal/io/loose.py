"""The text files the fast path cannot take: what loggers and spreadsheets really write.

:func:`spherecal.io.text.sniff` first looks for lines of numbers only (the fast path reads those
at memory speed). When it finds none, :func:`sniff_loose` looks again with Python's :mod:`csv`
module (quoted fields, a delimiter inside quotes) and accepts:

* text columns beside the numbers (a label, a state, a device name), read by name and skipped;
* time stamps in ISO 8601 (``2026-05-01T12:00:00.020Z``, ``2026-05-01 12:00:00``) or as a time of
  day (``12:00:00.020``), read as seconds;
* empty fields: a row whose x, y, z are empty holds another sensor's reading (a logger that writes
  the magnetometer on every tenth row) and is skipped, and counted;
* a delimiter at the end of every line (``x,y,z,`` from many Arduino sketches);
* decimal commas with ``;`` or tab delimiters (spreadsheets in most of Europe), detected from the
  numbers themselves.

A line of another width (a file whose lines use different delimiters) is an
:class:`~spherecal.errors.InputError` naming the line and what it holds. These files are read row by
row (about a microsecond per field): the fast path stays the one for plain numeric files.
"""

from __future__ import annotations

import csv
import datetime as _dt
import io as _io
import re
from typing import Iterator

import numpy as np

from ..errors import InputError

_DELIMS = (",", ";", "\t", None)
_MIN_RUN = 3
_DEC_COMMA = re.compile(r"^[-+]?\d+,\d+(?:[eE][-+]?\d+)?$")
_TIME_OF_DAY = re.compile(r"^(\d{1,2}):(\d{2}):(\d{2}(?:\.\d+)?)$")
ROWS_PER_BLOCK = 1 << 16


def _split(line: str, delim: str | None) -> list[str]:
    if delim is None:
        return line.split()
    return [t.strip() for t in next(csv.reader([line], delimiter=delim, skipinitialspace=True), [])]


def _number(tok: str, decimal: str) -> float | None:
    if decimal == ",":
        tok = tok.replace(",", ".")
    try:
        return float(tok)
    except ValueError:
        return None


def parse_time(tok: str) -> float | None:
    """A time stamp as seconds: a number, an ISO 8601 date and time (POSIX seconds, UTC unless
    it states its offset), or a time of day ``HH:MM:SS[.fff]`` (seconds since midnight); None
    when it is none of these.

    Examples
    --------
    >>> parse_time("12.5"), parse_time("00:01:02.5"), parse_time("1970-01-01T00:00:10Z")
    (12.5, 62.5, 10.0)
    """
    try:
        return float(tok)
    except ValueError:
        pass
    m = _TIME_OF_DAY.match(tok)
    if m:
        return int(m.group(1)) * 3600 + int(m.group(2)) * 60 + float(m.group(3))
    s = tok.strip()
    if len(s) < 10 or not s[:4].isdigit():
        return None
    try:
        d = _dt.datetime.fromisoformat(s[:-1] + "+00:00" if s.endswith(("Z", "z")) else s)
    except ValueError:
        return None
    if d.tzinfo is None:
        d = d.replace(tzinfo=_dt.timezone.utc)
    return d.timestamp()


def _widths(tokens: list[list[str] | None]) -> list[int | None]:
    return [None if t is None else len(t) for t in tokens]


def sniff_loose(stripped: list[str], time_names) -> dict | None:
    """The layout of a file's first lines read loosely: ``{"delimiter", "decimal", "trailing",
    "width", "start", "header", "numeric"}`` (``start``: index of the first data line among
    ``stripped``), or None when no run of lines with three number columns is found.

    A run is three or more consecutive lines of one width, at least three of whose columns hold a
    number (or nothing) on every line and a number on at least one."""
    best = None
    for delim in _DELIMS:
        toks: list[list[str] | None] = []
        for s in stripped:
            if not s or s.startswith("#"):
                toks.append(None)
                continue
            try:
                toks.append(_split(s, delim))
            except csv.Error:
                toks.append([s])
        lines = [i for i, t in enumerate(toks) if t is not None]
        # a delimiter closing every line (x,y,z,): one empty field at the end of each
        trailing = delim is not None and len(lines) >= 2 and all(toks[i][-1] == "" for i in lines[1:]) \
            and all(s.endswith(delim) for s in (stripped[i] for i in lines[1:]))
        if trailing:
            toks = [t[:-1] if t is not None and t and t[-1] == "" else t for t in toks]
        # decimal commas: with ; or tab, numbers written 1,25
        sample = [x for i in lines[:200] for x in toks[i]]
        decimal = "," if delim in (";", "\t", None) and sum(bool(_DEC_COMMA.match(x)) for x in sample) >= 3 else "."
        for k, i0 in enumerate(lines):
            if best is not None and i0 > best[0]:
                break  # a run starting after the best one found cannot win
            w = len(toks[i0])
            if w < 3:
                continue
            run = [i0]
            for i in lines[k + 1:k + 50]:
                if len(toks[i]) != w:
                    break
                run.append(i)
            if len(run) < min(_MIN_RUN, len(lines) - k) or (len(run) < _MIN_RUN and len(lines) > _MIN_RUN + 1):
                continue
            cols = []
            for c in range(w):
                vals = [toks[i][c] for i in run]
                if any(v != "" for v in vals) and all(v == "" or _number(v, decimal) is not None for v in vals):
                    cols.append(c)
            if len(cols) >= 3:
                cand = (i0, -w, delim, decimal, trailing, cols, toks)
                if best is None or cand[:2] < best[:2]:
                    best = cand
                break
    if best is None:
        return None
    start, negw, delim, decimal, trailing, cols, toks = best
    width = -negw
    prev = [i for i in range(start) if toks[i] is not None]
    header = None
    if prev:
        cand = toks[prev[-1]]
        if len(cand) == width and not all(_number(c, decimal) is not None for c in cand):
            header = cand
    # the first data line: after the header, the first line of the run's width (a header of that
    # width that is all text is the header, not data)
    return {"delimiter": delim, "decimal": decimal, "trailing": trailing, "width": width, "start": start,
            "header": header, "numeric": cols}


def iter_loose(info, wanted: list[int], required: list[int], time_col: int | None, first_line: int,
               rows_per_block: int = ROWS_PER_BLOCK) -> Iterator[np.ndarray]:
    """Blocks of (k, ``info.n_columns``) floats of a loosely read file: the ``wanted`` columns
    parsed (a time column as :func:`parse_time` reads it), the others NaN; rows whose ``required``
    columns (x, y, z) are all empty are skipped and counted in ``info.skipped``.

    Raises
    ------
    InputError
        A line of another width, or a field of a required column that is not a number.
    """
    delim, decimal, trailing, width = info.delimiter, info.decimal, info.trailing, info.n_columns
    skipped = partial = 0
    with open(info.path, "rb") as fh:
        fh.seek(info.data_offset)
        text = _io.TextIOWrapper(fh, encoding="utf-8", errors="replace", newline="")
        rows = []
        line_no = first_line - 1
        for raw in text:
            line_no += 1
            s = raw.strip()
            if not s or s.startswith("#"):
                continue
            try:
                t = _split(s, delim)
            except csv.Error as exc:
                raise InputError(f"{info.path}, line {line_no}: cannot split the line ({exc})") from None
            if trailing and t and t[-1] == "":
                t = t[:-1]
            if len(t) != width:
                shown = s if len(s) <= 80 else s[:77] + "..."
                other = [d for d in (",", ";", "\t") if d != delim and d in s]
                hint = (f"; it uses {_name(other[0])} where the file's other lines use {_name(delim)}: write one "
                        "delimiter throughout" if other and len(_split(s, other[0])) == width else "")
                raise InputError(f"{info.path}, line {line_no}: expected {width} fields separated by {_name(delim)}, "
                                 f"found {len(t)} in {shown!r}{hint}")
            req = [t[c] for c in required]
            if all(v == "" for v in req):
                skipped += 1
                continue
            if any(v == "" for v in req):
                partial += 1
                continue
            row = np.full(width, np.nan)
            for c in wanted:
                v = t[c]
                if v == "":
                    continue
                x = parse_time(v) if c == time_col else _number(v, decimal)
                if x is None:
                    if c in required:
                        shown = v if len(v) <= 40 else v[:37] + "..."
                        raise InputError(f"{info.path}, line {line_no}: column {c}"
                                         + (f" ({info.header[c]})" if info.header else "")
                                         + f" holds {shown!r}, not a number")
                    continue
                row[c] = x
            rows.append(row)
            if len(rows) >= rows_per_block:
                yield np.array(rows)
                rows = []
        text.detach()
    info.skipped = (skipped, partial)
    if rows:
        yield np.array(rows)


def _name(d) -> str:
    return {",": "commas", ";": "semicolons", "\t": "tabs", None: "spaces"}[d]
