"""Helpers shared by the exporters: number formatting, header lines, the polar factor."""

from __future__ import annotations

import re

import numpy as np

from ..geometry import rotation_angle_deg

from ..calibration import Calibration
from ..errors import InputError


def num(v: float) -> str:
    return f"{float(v):.9g}"


def safe(text) -> str:
    """Text from a calibration file made safe for a comment line of any target: control characters
    (a line break would end the comment and inject code or parameters) become spaces, C comment
    ends are broken up, and the length is bounded."""
    t = "".join(ch if ch.isprintable() else " " for ch in str(text))
    t = t.replace("*/", "* /").replace("/*", "/ *")
    return t if len(t) <= 200 else t[:197] + "..."


def describe(cal: Calibration) -> list[str]:
    return [safe(ln) for ln in _describe(cal)]


def _describe(cal: Calibration) -> list[str]:
    src = cal.metadata.get("source")
    src = src.get("name") if isinstance(src, dict) else None
    lines = [f"spherecal calibration: {cal.sensor or 'sensor'}, model {cal.model}, method {cal.method}",
             f"raw unit {cal.units or 'unknown'}, calibrated unit {cal.calibrated_units or cal.units or 'as raw'}, "
             f"field {num(cal.field)}"]
    if src:
        lines.append(f"fitted on {src}")
    if cal.axes:
        lines.append(f"axis remap {cal.axes} is folded into the matrix (native sensor readings in)")
    return lines


def symmetric_part(M: np.ndarray) -> tuple[np.ndarray, float]:
    """(S, angle in degrees) with M = R S, S symmetric positive definite (polar decomposition)."""
    U, s, Vt = np.linalg.svd(M)
    S = Vt.T @ np.diag(s) @ Vt
    R = U @ Vt
    return S, rotation_angle_deg(R)


def numbers(text: str) -> list[float]:
    return [float(v) for v in re.findall(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?", text)]


def build(offset, matrix, field, template: Calibration | None, **kw) -> Calibration:
    base = dict(sensor=None, units=None, calibrated_units=None, model="full", method="imported")
    if template is not None:
        base.update(sensor=template.sensor, units=template.units, calibrated_units=template.calibrated_units,
                    model=template.model, method=template.method, axes=template.axes)
    base.update(kw)
    try:
        return Calibration(offset, matrix, field, **base)
    except InputError as exc:
        raise InputError(f"convert: the numbers read do not form a calibration ({exc})") from exc


FLOAT32_MAX = float(np.finfo(np.float32).max)  # 3.4028235e38
FLOAT32_TINY = float(np.finfo(np.float32).tiny)  # 1.1754944e-38, the smallest normal float32
NUMBER_TYPES = {"c": "32-bit float (C float)", "arduino": "32-bit float (C float)",
                "ardupilot": "32-bit float (AP_Float)", "px4": "32-bit float (PX4 float parameter)"}


def check_float32(fmt: str, values) -> None:
    """Refuse numbers a 32-bit float target cannot hold: beyond :data:`FLOAT32_MAX` they become
    inf on the target; a value that is not negligible beside the others of its group (a millionth of
    the largest) but below the smallest normal float32 flushes to zero or loses its digits.

    Parameters
    ----------
    fmt : str
        The target (a key of :data:`NUMBER_TYPES`).
    values : iterable of (str, iterable of (str, float))
        Groups of (name, value): a group holds numbers of one kind (offsets, matrix entries).

    Raises
    ------
    InputError
        A number out of the target's range, naming it, its value and the range (exit 2).
    """
    kind = NUMBER_TYPES.get(fmt, "32-bit float")
    for _group, items in values:
        items = [(n, float(v)) for n, v in items]
        big = max((abs(v) for _, v in items if np.isfinite(v)), default=0.0)
        for name, v in items:
            if not np.isfinite(v) or abs(v) > FLOAT32_MAX:
                raise InputError(f"to {fmt}: {name} = {v:.6g} is beyond what the target stores (a {kind}, at most "
                                 f"{FLOAT32_MAX:.6g} in size; it would read inf): nothing written. Is this a calibration "
                                 "of these units? Check it with spherecal apply, or fit the recording again")
            if v != 0.0 and abs(v) < FLOAT32_TINY and abs(v) > 1e-6 * big:
                raise InputError(f"to {fmt}: {name} = {v:.6g} is below the smallest normal {kind} ({FLOAT32_TINY:.6g}): "
                                 "the target would flush it to zero or keep only some of its digits; nothing written. "
                                 "Export in a larger unit, or check the calibration")
