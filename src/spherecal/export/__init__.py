"""Exports: the calibration in every ecosystem's own convention, and back where the format allows.

spherecal's convention is ``calibrated = matrix @ (raw - offset)``. Each target writes its own
formula in the file it produces, and the tests apply exactly that formula to raw readings:

==========  ====================================================================================
json        native, versioned (spherecal.calibration v1)
c           C header: ``out[i] = sum_j M[i][j] * (raw[j] - offset[j])``, ``static const float``
arduino     the same as a sketch snippet with ``spherecalApply(raw, out)``
ardupilot   ``.param``: ``corrected = MAT * (COMPASS_SCALE * (raw + COMPASS_OFS))`` in mGauss (MAT
            symmetric from DIA/ODI; the offset is *added*), accelerometer
            ``(raw - INS_ACCOFFS) * INS_ACCSCAL`` per axis in m/s^2 (no cross-axis terms)
px4         QGroundControl ``.params``: ``corrected = S * (raw - OFF)`` (S from XSCALE.. and
            XODIAG..=xy, YODIAG=xz, ZODIAG=yz) in gauss; accelerometer ``(raw - OFF) .* SCALE``
matlab      ``.m``: ``C = (D - b) * A`` with readings as rows (MATLAB ``magcal``'s convention)
magneto     Magneto's text layout: ``h_cal = A^-1 * (h - b)``
ros         YAML of imu_calib and similar nodes: ``corrected = SM * (raw - bias)``, SI units
csv         one row: offset, matrix (row-major), field, units
==========  ====================================================================================

Where a target cannot hold the calibration (ArduPilot's accelerometer has no cross-axis terms; both
autopilots hold only a symmetric matrix, not the rotation of a joint alignment), the export keeps
what it can, says so in the file and returns the warning; :func:`represented` gives the calibration
the target will actually apply, so the remaining error can be measured. Every number is checked
against the target's number type (a 32-bit float for C, Arduino, ArduPilot and PX4), and an
autopilot export against the limits of the autopilot's own calibrator and pre-arm checks
(:mod:`spherecal.export.limits`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..calibration import Calibration
from ..errors import InputError
from ..output import read_small
from . import autopilot, code, simple
from .autopilot import INSTANCES, check_instance  # noqa: F401  (the one place the ranges are stated)

WRITERS = {
    "json": simple.write_json, "csv": simple.write_csv, "matlab": simple.write_matlab,
    "magneto": simple.write_magneto, "ros": simple.write_ros, "c": code.write_c, "arduino": code.write_arduino,
    "ardupilot": autopilot.write_ardupilot, "px4": autopilot.write_px4,
}
READERS = {
    "json": simple.read_json, "csv": simple.read_csv, "matlab": simple.read_matlab, "magneto": simple.read_magneto,
    "ros": simple.read_ros, "c": code.read_c, "arduino": code.read_c, "ardupilot": autopilot.read_ardupilot,
    "px4": autopilot.read_px4,
}
EXTENSIONS = {".json": "json", ".csv": "csv", ".m": "matlab", ".txt": "magneto", ".yaml": "ros", ".yml": "ros",
              ".h": "c", ".hpp": "c", ".ino": "arduino", ".param": "ardupilot", ".parm": "ardupilot",
              ".params": "px4"}
FORMATS = tuple(WRITERS)
MAX_TEXT_BYTES = 1 << 20  # an exported calibration is a few kB


def export(cal: Calibration, fmt: str, **options: Any) -> tuple[str, list[str]]:
    """A calibration in a target's own file format and convention.

    Parameters
    ----------
    cal : Calibration
    fmt : str
        One of :data:`FORMATS` (the table in the module docstring gives each one's formula).
    **options
        ``name`` (identifier prefix of the C / Arduino code), ``instance`` (autopilot sensor
        instance, from 0: :func:`check_instance`), ``limits`` (``"refuse"``, the default, or
        ``"warn"``: what the autopilot would refuse, :mod:`spherecal.export.limits`).

    Returns
    -------
    tuple of (str, list of str)
        The file's text, and the warnings (what the target could not hold).

    Raises
    ------
    InputError
        An unknown format or instance, a calibration the target cannot take, or a number beyond
        the target's number type (a 32-bit float for C, Arduino and the autopilots; exit 2).
    InsufficientDataError
        A calibration the autopilot's own calibrator or pre-arm checks would refuse, with
        ``limits="refuse"`` (exit 3; :mod:`spherecal.export.limits`).

    Examples
    --------
    >>> from spherecal import Calibration
    >>> text, warns = export(Calibration.from_offset_scale([1, 2, 3], [1.0, 1.0, 1.0], units="uT"), "csv")
    >>> text.splitlines()[0].split(",")[:3]
    ['offset_x', 'offset_y', 'offset_z']
    """
    if fmt not in WRITERS:
        raise InputError(f"to: expected one of {', '.join(FORMATS)}, found {fmt!r}")
    return WRITERS[fmt](cal, **options)


def represented(cal: Calibration, fmt: str, **options: Any) -> Calibration:
    """The calibration a target applies once exported (lossy targets drop what they cannot hold).

    Parameters
    ----------
    cal : Calibration
    fmt : str
        One of :data:`FORMATS`.
    **options
        As for :func:`export`.

    Returns
    -------
    Calibration
        The exported file read back, so the remaining error can be measured.
    """
    options.setdefault("limits", "warn")  # what the target applies, whether or not the autopilot would accept it
    text, _ = export(cal, fmt, **options)
    return READERS[fmt](text, template=cal)


def read_back(text: str, fmt: str, template: Calibration | None = None) -> Calibration:
    """A calibration read back from an exported text (``spherecal convert``).

    Parameters
    ----------
    text : str
        The exported file's text.
    fmt : str
        Its format (:func:`sniff` guesses it).
    template : Calibration, optional
        Units and sensor for formats that do not state them.

    Returns
    -------
    Calibration

    Raises
    ------
    InputError
        A text cut short or edited so that it no longer holds a calibration, saying what is missing.
    """
    if fmt not in READERS:
        raise InputError(f"from: expected one of {', '.join(READERS)}, found {fmt!r}")
    try:
        return READERS[fmt](text, template=template)
    except InputError:
        raise
    except (KeyError, IndexError, ValueError, TypeError, OverflowError) as exc:
        raise InputError(f"convert: the {fmt} text is incomplete or malformed ({type(exc).__name__}: {exc}); export "
                         "the calibration again") from None


def read_text(path: str | Path) -> str:
    """The text of an exported calibration file.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    str

    Raises
    ------
    InputError
        A binary, huge or non-UTF-8 file.
    """
    p = Path(path)
    data = read_small(p, MAX_TEXT_BYTES, "an exported calibration file")
    if b"\x00" in data:
        raise InputError(f"{p}: a binary file; expected the text of an exported calibration (.json .h .ino .param "
                         ".params .m .txt .yaml .csv)")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(f"{p}: not UTF-8 text (byte {exc.start}); expected the text of an exported calibration") from None


def format_for(path: str | Path, fmt: str | None = None) -> str:
    """The export format of an output path (by its extension) unless given.

    Parameters
    ----------
    path : str or Path
    fmt : str, optional
        The format, when the caller knows it.

    Returns
    -------
    str
        One of :data:`FORMATS`.

    Raises
    ------
    InputError
        An extension no format has.

    Examples
    --------
    >>> format_for("vehicle.param"), format_for("cal.json")
    ('ardupilot', 'json')
    """
    if fmt:
        return fmt
    ext = Path(path).suffix.lower()
    if ext not in EXTENSIONS:
        raise InputError(f"{path}: cannot tell the format from the extension {ext!r}; expected one of "
                         f"{', '.join(sorted(EXTENSIONS))} (spherecal export --to FORMAT writes any name)")
    return EXTENSIONS[ext]


def sniff(text: str) -> str:
    """Guess the format of an exported text (for ``spherecal convert``).

    Parameters
    ----------
    text : str

    Returns
    -------
    str
        One of :data:`FORMATS`.

    Raises
    ------
    InputError
        A text of no known layout.
    """
    t = text.lstrip()
    if t.startswith("{"):
        return "json"
    if "_matrix[3][3]" in text and "const float" in text:
        return "arduino" if "spherecalApply" in text else "c"
    if "COMPASS_OFS" in text or "INS_ACCOFFS" in text:
        return "ardupilot"
    if "CAL_MAG" in text or "CAL_ACC" in text:
        return "px4"
    if "Combined bias" in text:
        return "magneto"
    if "SM:" in text and "bias:" in text:
        return "ros"
    if t.startswith("%") or "A = [" in text:
        return "matlab"
    if t.startswith("offset_x"):
        return "csv"
    raise InputError("convert: cannot tell the format of this text; give --from")


__all__ = ["export", "format_for", "read_back", "read_text", "represented", "sniff", "check_instance", "FORMATS",
           "EXTENSIONS", "INSTANCES"]
