"""What every command shares: outputs checked before anything is done and written atomically,
option values checked where they are parsed, readings checked for a range the fit can handle, and
CSV rows that never hold ``nan`` or ``inf``.

Rules stated once here:

* **Outputs** (:func:`check_outputs`, :func:`output`): every target is validated (format, folder
  exists and is writable, not an input, not given twice) before the command reads its input; the
  file is written through a temporary file renamed on success (:mod:`spherecal.output`).
* **Readings range** (:func:`spherecal.io.limits.check_readings`, stated there): outside it the
  command stops with exit 2 and the factor to rescale by.
* **CSV cells**: a value that is not a finite number is written as an empty cell (the CSV way of
  saying "missing"), never as ``nan`` / ``inf``.
* **Readings and a calibration** (:func:`check_match`, :func:`calibrated_blocks`): readings that do
  not fit a calibration (rule: :meth:`spherecal.Calibration.match`) are refused with exit 3 unless
  ``--force``; a reading that calibrates to a number too large to hold is refused with exit 2.
"""

from __future__ import annotations

import argparse
import math
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Protocol

import numpy as np

from .. import output as out_files
from ..calibration import Calibration, CalibrationMismatch, Match
from ..errors import InputError
from ..io.limits import READING_MAX, READING_MIN, check_readings, checked_blocks  # noqa: F401


class Subparsers(Protocol):
    """What :meth:`argparse.ArgumentParser.add_subparsers` returns, as a command module uses it."""

    def add_parser(self, name: str, **kwargs: Any) -> argparse.ArgumentParser:
        """A new subcommand's parser."""


# ---------------------------------------------------------------- outputs
def export_limits(args) -> str:
    """``"warn"`` when ``--force`` or ``--no-checks`` lets an export through that its autopilot would
    refuse (:mod:`spherecal.export.limits`), else ``"refuse"``."""
    return "warn" if getattr(args, "force", False) or getattr(args, "checks", True) is False else "refuse"


def check_outputs(*targets: tuple, inputs: Iterable = ()) -> None:
    """Validate output targets before anything is read or written.

    Parameters
    ----------
    *targets : tuple
        ``(path, option[, format check])``; a None path (standard output) is skipped.
    inputs : iterable of path or None
        The command's inputs: a target that is one of them is refused.

    Raises
    ------
    InputError
        A target that cannot be written (missing folder, a folder, an input, given twice, a format
        the check refuses); the message names the option.
    """
    out_files.check_targets(targets, inputs=[i for i in inputs if i is not None])


@contextmanager
def output(path: str | Path | None, what: str = "-o", mode: str = "w") -> Iterator:
    """A file object for ``path`` (atomic: renamed into place on success) or standard output.

    Parameters
    ----------
    path : path or None
        The target; None is standard output.
    what : str
        The option named in error messages.
    mode : {"w", "wb"}

    Yields
    ------
    file object
    """
    if path is None:
        yield sys.stdout if mode == "w" else sys.stdout.buffer
        return
    with out_files.atomic_open(path, mode, what=what) as fh:
        yield fh


def write_output(path: str | Path | None, data: str | bytes, what: str = "-o") -> None:
    """Write ``data`` (str or bytes) to ``path`` atomically, or to standard output when None.

    Parameters
    ----------
    path : path or None
    data : str or bytes
    what : str
        The option named in error messages.
    """
    if path is None:
        (sys.stdout.buffer if isinstance(data, (bytes, bytearray)) else sys.stdout).write(data)
        return
    out_files.atomic_write(path, data, what=what)


def write_outputs(items, what: str = "-o") -> None:
    """Write several files all or none: each goes to a temporary file beside its target, and the
    targets are replaced only when every one was written (a full disk or an unwritable folder for
    the last leaves none of them).

    Parameters
    ----------
    items : iterable of (path or None, str or bytes)
        None: standard output, written after the files.
    what : str
        The option named in error messages.
    """
    import contextlib

    later = []
    with contextlib.ExitStack() as stack:
        opened = []
        for path, data in items:
            if path is None:
                later.append(data)
                continue
            mode = "wb" if isinstance(data, (bytes, bytearray)) else "w"
            opened.append((stack.enter_context(out_files.atomic_open(path, mode, what=what)), data))
        for fh, data in opened:
            fh.write(data)
    for data in later:
        write_output(None, data)


def extension_check(allowed: dict, what: str) -> Callable[[Path], None]:
    """A format check for :func:`check_outputs`: the target's extension must be one of ``allowed``.

    Parameters
    ----------
    allowed : dict
        Extension (``".png"``) -> description (``"PNG image"``).
    what : str
        The option named in the error message.

    Returns
    -------
    callable
        ``check(path)``, raising InputError for another extension.
    """

    def check(p: Path):
        if p.suffix.lower() not in allowed:
            raise InputError(f"{what} {p}: expected {' or '.join(sorted(allowed))} "
                             f"({', '.join(sorted(set(allowed.values())))}), found {p.suffix or 'no extension'!r}")

    return check


def note(message: str) -> None:
    """Print ``note: message`` on standard error."""
    print(f"note: {message}", file=sys.stderr)


def print_notes(rec: Any) -> None:
    """Print the notes a reader left on a :class:`~spherecal.io.Recording` (what it chose)."""
    for n in getattr(rec, "notes", ()) or ():
        note(n)


def floats(text: str, n: int, name: str) -> list[float]:
    """``n`` comma-separated numbers of option ``--name``.

    Parameters
    ----------
    text : str
        The option's value.
    n : int
        How many numbers it must hold.
    name : str
        The option, without ``--``.

    Returns
    -------
    list of float

    Raises
    ------
    InputError
        Not numbers, or another count; the message names the option.

    Examples
    --------
    >>> floats("0.3,-0.2,0.5", 3, "offset")
    [0.3, -0.2, 0.5]
    """
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"--{name}: expected {n} comma-separated numbers, found {text!r}") from None
    if len(vals) != n:
        raise InputError(f"--{name}: expected {n} comma-separated numbers, found {len(vals)} in {text!r}")
    return vals


# ---------------------------------------------------------------- option values (argparse types)
def _number(text, name):
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected a number, found {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, found {text!r}")
    return v


def positive(unit: str = "") -> Callable[[str], float]:
    """argparse type: a finite number > 0.

    Parameters
    ----------
    unit : str
        Named in the message (``"Hz"``).

    Returns
    -------
    callable
        ``parse(text) -> float``, raising :class:`argparse.ArgumentTypeError` (a one-line usage
        error naming the option).
    """

    def parse(text):
        v = _number(text, unit)
        if v <= 0:
            raise argparse.ArgumentTypeError(f"expected a positive number{' of ' + unit if unit else ''}, found {text!r}")
        return v

    parse.__name__ = "positive number"
    return parse


def non_negative(unit: str = "") -> Callable[[str], float]:
    """argparse type: a finite number >= 0.

    Parameters
    ----------
    unit : str
        Named in the message (``"s"``).

    Returns
    -------
    callable
        ``parse(text) -> float``, raising :class:`argparse.ArgumentTypeError`.
    """

    def parse(text):
        v = _number(text, unit)
        if v < 0:
            raise argparse.ArgumentTypeError(f"expected a number >= 0{' in ' + unit if unit else ''}, found {text!r}")
        return v

    parse.__name__ = "number"
    return parse


def in_range(lo: float, hi: float, unit: str = "") -> Callable[[str], float]:
    """argparse type: a finite number in [lo, hi].

    Parameters
    ----------
    lo, hi : float
        The bounds (inclusive).
    unit : str
        Named in the message (``"degrees"``).

    Returns
    -------
    callable
        ``parse(text) -> float``, raising :class:`argparse.ArgumentTypeError`.
    """

    def parse(text):
        v = _number(text, unit)
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"expected a number from {lo:g} to {hi:g}{' ' + unit if unit else ''}, "
                                             f"found {text!r}")
        return v

    parse.__name__ = "number"
    return parse


def whole(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """argparse type: a whole number, optionally bounded.

    Parameters
    ----------
    lo, hi : int, optional
        The bounds (inclusive).

    Returns
    -------
    callable
        ``parse(text) -> int``, raising :class:`argparse.ArgumentTypeError`.
    """

    def parse(text):
        try:
            v = int(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"expected a whole number, found {text!r}") from None
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            span = f"from {lo} to {hi}" if lo is not None and hi is not None else (f">= {lo}" if lo is not None else f"<= {hi}")
            raise argparse.ArgumentTypeError(f"expected a whole number {span}, found {text!r}")
        return v

    parse.__name__ = "whole number"
    return parse


def location(text: str) -> str:
    """argparse type: LAT,LON[,HEIGHT_M] with finite numbers.

    Returns
    -------
    str
        ``text`` unchanged: the sensors layer parses it (:func:`spherecal.sensors.geomagnetic.parse_location`).

    Raises
    ------
    argparse.ArgumentTypeError
        Not two or three finite numbers.
    """
    from ..sensors.geomagnetic import parse_location

    try:
        vals = parse_location(text)
    except InputError as exc:
        raise argparse.ArgumentTypeError(str(exc).replace("location: ", "", 1)) from None
    if not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"expected LAT,LON[,HEIGHT_M] as finite numbers, found {text!r}")
    return text


# ---------------------------------------------------------------- CSV
def write_rows(fh: Any, a: np.ndarray, fmt: str = "%.9g") -> None:
    """Write the rows of ``a`` as CSV; cells that are not finite numbers are left empty.

    Parameters
    ----------
    fh : file object
        Open for writing text.
    a : numpy.ndarray, shape (n, k)
    fmt : str
        printf-style format of one cell.
    """
    a = np.atleast_2d(np.asarray(a, dtype=float))
    if not len(a):
        return
    ok = np.isfinite(a)
    if ok.all():
        np.savetxt(fh, a, delimiter=",", fmt=fmt)
        return
    lines = []
    for row, good in zip(a, ok):
        lines.append(",".join(fmt % v if g else "" for v, g in zip(row, good)))
    fh.write("\n".join(lines) + "\n")


def need_matplotlib(command: str) -> None:
    """Fail before any work when matplotlib is missing (plot, report)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise InputError(f"{command} needs matplotlib, which is not installed: pip install 'spherecal[report]'") from None


# ---------------------------------------------------------------- readings and a calibration
def check_match(cal: Calibration, raw: np.ndarray, where: str, force: bool, refuse: bool = True) -> Match:
    """Refuse (exit 3) or warn when readings do not fit a calibration (rule: :meth:`Calibration.match`).

    Parameters
    ----------
    cal : Calibration
    raw : numpy.ndarray, shape (n, 3)
        The readings (a first part of them is enough).
    where : str
        Where the readings come from, for the message.
    force : bool
        ``--force``: warn instead of refusing.
    refuse : bool
        False: only ever warn (figures that show the mismatch).

    Returns
    -------
    Match
        What :meth:`Calibration.match` found.

    Raises
    ------
    CalibrationMismatch
        The readings do not fit and neither ``force`` nor ``refuse=False`` was given (exit 3).
    """
    m = cal.match(raw, f"the readings of {where}")
    if m.problem and refuse and not force:
        raise CalibrationMismatch(f"{m.problem.rstrip('.')}. Fit these readings instead (spherecal fit), or give "
                                  "--force to write the result anyway")
    if m.problem:
        print(f"warning: {m.problem}" + (" (written anyway: --force)" if refuse else ""), file=sys.stderr)
    if m.warning:
        print(f"warning: {m.warning}", file=sys.stderr)
    return m


def calibrated_blocks(cal: Calibration, blocks: Iterable[np.ndarray], where: str) -> Iterator[tuple]:
    """Calibrate blocks of readings, refusing a reading too large to hold once calibrated.

    Parameters
    ----------
    cal : Calibration
    blocks : iterable of numpy.ndarray, shape (k, 3)
    where : str
        Where the readings come from, for the message.

    Yields
    ------
    tuple
        ``(raw, calibrated, |calibrated|)`` per block.

    Raises
    ------
    InputError
        A finite reading that calibrates to a number too large to hold (it is not written as inf).
    """
    done = 0
    for block in blocks:
        with np.errstate(over="ignore", invalid="ignore"):
            h = cal.apply(block)
            nrm = np.linalg.norm(h, axis=1)
        bad = np.all(np.isfinite(block), axis=1) & ~(np.all(np.isfinite(h), axis=1) & np.isfinite(nrm))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise InputError(f"{where}: reading {done + i + 1} ({', '.join(f'{v:.6g}' for v in block[i])}) calibrates "
                             "to a number too large to hold: the readings are far outside what this calibration was "
                             "made for; check --columns and the calibration")
        done += len(block)
        yield block, h, nrm
