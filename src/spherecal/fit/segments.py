"""A recording whose sensor changed, fitted part by part.

:func:`fit_segments` fits the whole recording once to find its stationary stretches
(:mod:`spherecal.fit.changes`: a step change starts a new part; two switching states are two parts
whose stretches alternate), then fits each part on its own readings, with every refusal rule: a part
too short or too partial to support a calibration is reported with its reason, the others with
their calibrations. A stationary recording is one part, fitted as :func:`spherecal.fit` fits it.
A drift has no stationary part: it is one part, and its fit is refused with the reason ``changed``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from numpy.typing import ArrayLike

from ..calibration import Calibration
from ..errors import InsufficientDataError
from .core import fit
from .options import FitOptions, options_from
from .prepare import check_time, validate

DEPTH = 2  # a part refused because it changed again is split again, this many times at most


@dataclass(frozen=True)
class Part:
    """One part of a recording: its number, the stretches of rows it holds ((first, last + 1), in
    the input's rows), their times when known, and its calibration or the reason it has none."""

    part: int
    stretches: tuple
    times: tuple | None
    calibration: Calibration | None
    refusal: str | None = None

    @property
    def n_rows(self) -> int:
        """Rows of the input in this part."""
        return int(sum(b - a for a, b in self.stretches))

    def to_dict(self) -> dict:
        """The part as strict-JSON values (the calibration as :meth:`Calibration.to_dict`)."""
        from ..quality import plain

        return {"part": self.part, "rows": [list(s) for s in self.stretches],
                "times": plain([list(t) for t in self.times]) if self.times is not None else None,
                "calibration": self.calibration.to_dict() if self.calibration is not None else None,
                "refused": self.refusal}


@dataclass(frozen=True)
class Segmented:
    """What :func:`fit_segments` found: the changes (of the fit of the whole recording) and the parts."""

    changes: tuple
    parts: tuple

    def to_dict(self) -> dict:
        """Strict-JSON values: ``changes`` (each :meth:`spherecal.quality.Change.to_dict`) and ``parts``."""
        return {"changes": [c.to_dict() for c in self.changes], "parts": [p.to_dict() for p in self.parts]}


def fit_segments(samples: ArrayLike, options: FitOptions | None = None, *, time: ArrayLike | None = None,
                 metadata: dict | None = None, **option_values: Any) -> Segmented:
    """Fit each stationary part of a recording on its own (the module docstring).

    Parameters
    ----------
    samples : array_like, shape (n, 3)
        Raw readings in the order they were recorded.
    options : FitOptions, optional
        As :func:`spherecal.fit`; the refusal rules hold for every part.
    time : array_like, shape (n,), optional
        Time stamps (seconds) of the rows.
    metadata : dict, optional
        Entries merged into each part's metadata (with ``part`` and its ``rows``).
    **option_values
        Any field of :class:`FitOptions`.

    Returns
    -------
    Segmented

    Raises
    ------
    InputError
        Malformed input or options.
    InsufficientDataError
        The whole recording cannot be fitted even to find its parts.

    Examples
    --------
    >>> from spherecal.simulate_hand import simulate_hand, with_change
    >>> rec = with_change(simulate_hand(3000, seed=1), "jump", 0.1)
    >>> result = fit_segments(rec.raw, time=rec.time)
    >>> [p.calibration is not None for p in result.parts], result.changes[0].kind
    ([True, True], 'offset')
    >>> result.parts[0].stretches[0][0], result.parts[1].stretches[0][1]  # the change's span is in neither
    (0, 3000)
    """
    opts = options_from(options, option_values)
    x = np.asarray(samples)
    validate(x)  # a clear error for malformed input before anything is fitted
    t = check_time(time, len(x))

    def fit_rows(rows, checks):
        meta = metadata if checks is False else {**(metadata or {}), "part": {"rows": _stretches_of(rows)}}
        return fit(x[rows], opts.replace(checks=opts.checks and checks), time=None if t is None else t[rows],
                   rows=rows, metadata=meta)

    return segments_by(fit_rows, len(x), t)




def segments_by(fit_rows: Callable[[np.ndarray, bool], Calibration], n: int, time=None, rows=None,
                depth: int = DEPTH) -> Segmented:
    """:func:`fit_segments` with any fit: ``fit_rows(positions, checks)`` fits the readings at
    ``positions`` (0..n-1, in order) with the refusal rules enforced or not (the sensor workflows of
    the command line pass theirs), reporting rows as ``rows[positions]`` (``rows``: the recording's
    row number of each position, default the positions); ``time``: the positions' time stamps. A part
    refused because it changed again is split again, ``depth`` times at most. The parts are numbered
    in the order they start, and their stretches are given in rows."""
    base = np.arange(n) if rows is None else np.asarray(rows)
    whole = fit_rows(np.arange(n), False)
    q = whole.quality
    changes = tuple(q.changes) if q is not None else ()
    pieces = _pieces(q.segments if q is not None else (), base, np.arange(n))
    if len(pieces) <= 1:  # stationary, or a change with no stationary part (a drift): the plain fit
        pieces = [np.arange(n)]
    parts = []
    for pos in pieces:
        parts += _fit_part(fit_rows, time, base, pos, depth)
    parts.sort(key=lambda p: p.stretches[0][0])
    return Segmented(changes, tuple(Part(k + 1, p.stretches, p.times, p.calibration, p.refusal)
                                    for k, p in enumerate(parts)))


def _pieces(segments, base, pos) -> list:
    """The positions (among ``pos``) of each part of ``segments`` (first row, last row + 1, part), in
    rows ``base[pos]``."""
    by_part: dict = {}
    rows = base[pos]
    for a, b, k in segments:
        lo, hi = np.searchsorted(rows, a), np.searchsorted(rows, b)
        if hi > lo:
            by_part.setdefault(int(k), []).append(pos[lo:hi])
    return [np.concatenate(v) for _, v in sorted(by_part.items())]


def _stretches_of(rows) -> list:
    """[[first, last + 1], ...] of sorted row numbers."""
    r = np.asarray(rows)
    cut = np.flatnonzero(np.diff(r) != 1) + 1
    return [[int(p[0]), int(p[-1]) + 1] for p in np.split(r, cut) if len(p)]


def _fit_part(fit_rows, t, base, pos, depth) -> list:
    """The part at positions ``pos`` fitted (a list of one Part), or, refused because it changed again
    and ``depth`` allows, its own parts."""
    pos = np.asarray(pos)
    runs = [np.asarray(r) for r in np.split(pos, np.flatnonzero(np.diff(pos) != 1) + 1) if len(r)]
    stretches = tuple((int(base[r[0]]), int(base[r[-1]]) + 1) for r in runs)
    times = tuple((float(t[r[0]]), float(t[r[-1]])) for r in runs) if t is not None else None
    try:
        cal = fit_rows(pos, True)
    except InsufficientDataError as exc:
        inner = _pieces(exc.segments, base, pos) if "changed" in exc.reasons and exc.segments else []
        if depth > 0 and len(inner) > 1:
            out = []
            for p in inner:
                out += _fit_part(fit_rows, t, base, p, depth - 1)
            return out
        return [Part(0, stretches, times, None, str(exc))]
    return [Part(0, stretches, times, cal)]
