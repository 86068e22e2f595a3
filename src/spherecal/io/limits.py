"""The range of readings spherecal fits, stated once (used by the command line and the live page).

The typical reading magnitude (the median over the readings of their largest component) must lie
between ``READING_MIN`` (1e-90) and ``READING_MAX`` (1e100) in the file's own unit: the fit is
scale-free inside that range (it normalises the cloud before squaring anything). Outside it the
readings are refused with the factor to rescale by. A few readings beyond 1e100 among ordinary ones
are glitches, not a unit: the fit ignores and counts them (:data:`spherecal.fit.core.MAX_ABS`).
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError

READING_MAX = 1e100
READING_MIN = 1e-90


TYPICAL_ROWS = 1024  # the typical reading of a larger array is the median over this many evenly spaced rows


def _typical(x) -> float:
    """Median over the rows of their largest finite |component| (0 when there is none); over
    :data:`TYPICAL_ROWS` evenly spaced rows of a larger array (the rule judges the unit within a
    factor of 1e90: a sample's median does that as well as all of them)."""
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return 0.0
    x = x.reshape(len(x), -1)
    if len(x) > TYPICAL_ROWS:
        x = x[::len(x) // TYPICAL_ROWS]
    return _typical_rows(x)


def _typical_lazy(block) -> float:
    """:func:`_typical` of a lazy block that no pass has parsed, from the very rows it would use
    (only those are parsed)."""
    n = len(block)
    if n <= TYPICAL_ROWS:
        return _typical(np.asarray(block))
    return _typical_rows(block.rows(np.arange(0, n, n // TYPICAL_ROWS)))


def _typical_rows(x: np.ndarray) -> float:
    """Median over all the rows of x (2-D floats) of their largest finite |component|."""
    if np.isfinite(x).all():  # the common case: the largest |component| column by column
        rows = np.abs(x[:, 0])
        for j in range(1, x.shape[1]):
            np.maximum(rows, np.abs(x[:, j]), out=rows)
        return float(np.median(rows)) if rows.size else 0.0
    with np.errstate(invalid="ignore"):
        a = np.where(np.isfinite(x), np.abs(x), np.nan)
        rows = np.nanmax(np.where(np.all(np.isnan(a), axis=1, keepdims=True), 0.0, a), axis=1)
    return float(np.median(rows)) if rows.size else 0.0


def _check_typical(m: float, where: str) -> None:
    span = f"(typical reading {READING_MIN:g} to {READING_MAX:g} in the file's unit)"
    if m > READING_MAX:
        k = int(math.floor(math.log10(m))) - 3
        raise InputError(f"{where}: the readings are about {m:.3g}, outside the range spherecal fits {span}; check "
                         f"--columns and the unit, or rescale the readings (divide them by 1e{k})")
    if 0 < m < READING_MIN:
        k = -int(math.floor(math.log10(m)))
        raise InputError(f"{where}: the readings are about {m:.3g}, outside the range spherecal fits {span}; "
                         f"check --columns and the unit, or rescale the readings (multiply them by 1e{k})")


def check_readings(xyz, where: str) -> None:
    """Refuse readings the fit cannot represent (the rule is in the module docstring). Readings
    that are all zero or not finite are left to the fit, which says what is wrong with them."""
    _check_typical(_typical(xyz), where)


def checked_blocks(make_blocks, where: str):
    """A re-readable block source checked as :func:`check_readings`: a block whose typical reading
    is above the range stops before it is used; the whole source is judged at the end of its pass
    (the median of the blocks' typical readings). A lazy block not yet parsed (plain: its readings
    are below 1e99) is judged after its use, from the rows :func:`_typical` takes (only those are
    parsed), so that each pass judges the very blocks the parsed source gives."""

    def gen():
        typ = []
        for b in make_blocks():
            if getattr(b, "materialised", True) is False:  # a lazy block: judged once the pass has used it
                yield b
                # every block counts in every pass's median, parsed or not: judging only the blocks the
                # first pass parsed (those its sample took many rows of, or not plain) refused a file whose
                # first blocks were tiny (1e-97, written with exponents) and the many plain ones after them
                # ordinary, which the parsed blocks fit (tests/io/test_stream_hostile.py)
                typ.append(_typical(np.asarray(b)) if b.materialised else _typical_lazy(b))
                continue
            m = _typical(b)
            if m > READING_MAX:
                _check_typical(m, where)
            typ.append(m)
            yield b
        _check_typical(float(np.median(typ)) if typ else 0.0, where)

    return gen
