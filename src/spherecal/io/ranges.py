"""A part of a recording by reading number or time: ``--range START:END``.

``START`` and ``END`` are reading numbers (0-based, ``END`` excluded, as the change reports number
them) or times in seconds with an ``s`` suffix (the time stamps of the file, as the change reports
print them: ``30s:60s``); either may be left out (``1500:`` is from reading 1500 to the end).
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError

OPTION = "--range"


def _bound(text: str, what: str):
    text = text.strip()
    if not text:
        return None, None
    kind = "time" if text.endswith("s") else "rows"
    body = text[:-1] if kind == "time" else text
    try:
        v = float(body) if kind == "time" else int(body)
    except ValueError:
        raise InputError(f"{OPTION}: expected START:END with reading numbers (1500:3000) or times in seconds "
                         f"(30s:60s), found {what!r}") from None
    if kind == "time" and not np.isfinite(v):
        raise InputError(f"{OPTION}: expected a finite time, found {what!r}")
    return kind, v


def parse(spec: str) -> tuple[str, float | None, float | None]:
    """(kind, start, end) of a range: kind "rows" or "time", None for an open end.

    Examples
    --------
    >>> parse("1500:"), parse("30s:60.5s")
    (('rows', 1500, None), ('time', 30.0, 60.5))
    """
    if not isinstance(spec, str) or spec.count(":") != 1:
        raise InputError(f"{OPTION}: expected START:END with reading numbers (1500:3000) or times in seconds "
                         f"(30s:60s), found {spec!r}")
    a, b = spec.split(":")
    (ka, va), (kb, vb) = _bound(a, spec), _bound(b, spec)
    kinds = {k for k in (ka, kb) if k is not None}
    if not kinds:
        raise InputError(f"{OPTION}: give a start or an end, found {spec!r}")
    if len(kinds) > 1:
        raise InputError(f"{OPTION}: both ends are reading numbers or both are times (with s), found {spec!r}")
    if va is not None and vb is not None and vb <= va:
        raise InputError(f"{OPTION}: the end must come after the start, found {spec!r}")
    if kinds == {"rows"} and any(v is not None and v < 0 for v in (va, vb)):
        raise InputError(f"{OPTION}: reading numbers start at 0, found {spec!r}")
    return kinds.pop(), va, vb


def select_range(rec, spec: str, fs: float | None = None):
    """The readings of ``rec`` (a :class:`~spherecal.io.Recording`) in the range ``spec``, and their
    row numbers; ``fs``: the rate (Hz) that times the readings of a file without a time column.

    Raises
    ------
    InputError
        A malformed range, a time range without time stamps, or a range that holds no reading.
    """
    kind, a, b = parse(spec)
    n = len(rec.xyz)
    if kind == "rows":
        lo, hi = int(a or 0), int(n if b is None else min(b, n))
        if lo >= n or hi <= lo:
            raise InputError(f"{OPTION}: {spec!r} holds no reading of {rec.path}, which has {n} (0 to {n - 1})")
        rows = np.arange(lo, hi)
    else:
        t = rec.seconds()
        if t is None and fs:
            t = np.arange(n) / float(fs)
        if t is None:
            raise InputError(f"{OPTION}: {rec.path} has no time column and states no rate: give the range in "
                             "reading numbers (1500:3000), or the rate with --fs")
        back = np.flatnonzero(np.diff(t[np.isfinite(t)]) < 0)
        if len(back):
            raise InputError(f"{OPTION}: the time stamps of {rec.path} go back (at reading {int(back[0]) + 1}: sessions "
                             "appended?), so a time may be in the file twice: give the range in reading numbers "
                             "(1500:3000)")
        sel = np.isfinite(t) & (t >= (-np.inf if a is None else a)) & (t < (np.inf if b is None else b))
        rows = np.flatnonzero(sel)
        if not len(rows):
            raise InputError(f"{OPTION}: {spec!r} holds no reading of {rec.path}, whose times run from "
                             f"{np.nanmin(t):.6g} s to {np.nanmax(t):.6g} s")
    return rec.select(rows, f"fitting readings {int(rows[0])} to {int(rows[-1])} of {n} ({OPTION} {spec})"), rows


def stream_range(make_blocks, spec: str):
    """A re-readable block source (a streamed file's) cut to the range ``spec`` of reading numbers,
    and the first row it keeps (a streamed fit numbers its rows from there).

    Raises
    ------
    InputError
        A range in seconds (a streamed file's time column is not read), or malformed.
    """
    kind, a, b = parse(spec)
    if kind != "rows":
        raise InputError(f"{OPTION}: a streamed fit reads no time column; give the range in reading numbers "
                         f"(1500:3000), found {spec!r}")
    lo, hi = int(a or 0), (None if b is None else int(b))

    def gen():
        row = 0
        for block in make_blocks():
            k = len(block)
            first, last = row, row + k
            row = last
            if last <= lo:
                continue
            if hi is not None and first >= hi:
                break
            if first >= lo and (hi is None or last <= hi):
                yield block  # whole (a lazy block stays lazy)
                continue
            x = np.asarray(block, dtype=float)
            yield x[max(lo - first, 0):(k if hi is None else min(hi - first, k))]

    return gen, lo
