"""Source-code targets: a C header and an Arduino sketch snippet."""

from __future__ import annotations

import re

import numpy as np

from ..calibration import Calibration
from ..errors import InputError
from .common import build, check_float32, describe, num, numbers


def _ident(name: str) -> str:
    n = re.sub(r"[^A-Za-z0-9_]", "_", name or "spherecal")
    return n if not n[0].isdigit() else "_" + n


def c_float(v: float) -> str:
    """A C float literal: ``1`` would be an int and ``1f`` no literal at all, so the digits always
    hold a point or an exponent (``1.0f``, ``1.5e-05f``).

    Examples
    --------
    >>> c_float(1.0), c_float(-0.25), c_float(1.5e-05)
    ('1.0f', '-0.25f', '1.5e-05f')
    """
    t = num(v)
    if not any(c in t for c in ".eEn"):  # (inf and nan cannot reach here: a Calibration is finite)
        t += ".0"
    return t + "f"


def _arrays(cal, prefix, const="static const float", fmt="c"):
    check_float32(fmt, [("offset", [(f"{prefix}_offset[{i}]", v) for i, v in enumerate(cal.offset)]),
                        ("matrix", [(f"{prefix}_matrix[{i}][{j}]", cal.matrix[i][j]) for i in range(3) for j in range(3)]),
                        ("field", [(f"{prefix}_field", cal.field)])])
    off = ", ".join(c_float(x) for x in cal.offset)
    rows = ",\n    ".join("{" + ", ".join(c_float(x) for x in r) + "}" for r in cal.matrix)
    return [f"{const} {prefix}_offset[3] = {{{off}}};",
            f"{const} {prefix}_matrix[3][3] = {{\n    {rows}\n}};",
            f"{const} {prefix}_field = {c_float(cal.field)};"]


def write_c(cal: Calibration, name: str = "spherecal", **_):
    p = _ident(name)
    guard = p.upper() + "_CALIBRATION_H"
    lines = ["/*"] + [f" * {ln}" for ln in describe(cal)]
    lines += [f" * formula: out[i] = sum_j {p}_matrix[i][j] * (raw[j] - {p}_offset[j]), |out| ~= {p}_field",
              " */", f"#ifndef {guard}", f"#define {guard}", ""]
    lines += _arrays(cal, p)
    lines += ["", f"static inline void {p}_apply(const float raw[3], float out[3])", "{",
              "    float d[3];", "    int i;",
              f"    for (i = 0; i < 3; i++) d[i] = raw[i] - {p}_offset[i];",
              f"    for (i = 0; i < 3; i++) out[i] = {p}_matrix[i][0] * d[0] + {p}_matrix[i][1] * d[1] + "
              f"{p}_matrix[i][2] * d[2];",
              "}", "", f"#endif /* {guard} */", ""]
    return "\n".join(lines), []


def write_arduino(cal: Calibration, name: str = "spherecal", **_):
    p = _ident(name)
    lines = [f"// {ln}" for ln in describe(cal)]
    lines += [f"// paste into your sketch; spherecalApply(raw, out) gives out = {p}_matrix * (raw - {p}_offset)", ""]
    lines += _arrays(cal, p, const="const float", fmt="arduino")
    lines += ["", "void spherecalApply(const float raw[3], float out[3]) {",
              "  float d[3];",
              f"  for (int i = 0; i < 3; i++) d[i] = raw[i] - {p}_offset[i];",
              f"  for (int i = 0; i < 3; i++) out[i] = {p}_matrix[i][0] * d[0] + {p}_matrix[i][1] * d[1] + "
              f"{p}_matrix[i][2] * d[2];",
              "}", ""]
    return "\n".join(lines), []


def read_c(text: str, template=None):
    def block(suffix):
        m = re.search(rf"_{suffix}(?:\[3\])+\s*=\s*(\{{.*?\}});", text, re.S)
        if not m:
            raise InputError(f"convert: no '*_{suffix}' array in the source")
        return numbers(m.group(1).replace("f", ""))

    off = block("offset")
    mat = block("matrix")
    m = re.search(r"_field\s*=\s*([-+0-9.eE]+)f?;", text)
    try:
        field = float(m.group(1)) if m else (template.field if template else 1.0)
    except ValueError:
        raise InputError(f"convert: the field is not a number ({m.group(1)!r})") from None
    if len(off) != 3 or len(mat) != 9:
        raise InputError("convert: expected 3 offsets and 9 matrix entries")
    return build(off, np.array(mat).reshape(3, 3), field, template)
