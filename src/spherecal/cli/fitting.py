"""Reading and fitting a recording from parsed options: what ``fit``, ``plot`` and ``report`` share.

The fit itself (which fit runs for which sensor and size, the axis remap folded back) is
:func:`spherecal.fleet.recording.fit_file`, stated there once: ``spherecal fit`` and every device of
``spherecal fleet`` run the same function, so the two agree to the bit on the same file.
"""

from __future__ import annotations


import argparse
import numpy as np

from ..calibration import Calibration
from ..errors import InputError
from ..io import Recording
from . import common, options
from .terminal import Status


def load_recording(args: argparse.Namespace, columns: str | None = None, sensor: str | None = None,
                   axes: str | None = None) -> Recording:
    """Read ``args.file`` with the input options (:func:`spherecal.cli.options.add_input_options`)
    and print the reader's notes.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments (``file``, ``columns``, ``sensor``, ``format``, ``topic``, ``instance``,
        ``progress``).
    columns, sensor, axes : str, optional
        Override ``args.columns`` and ``args.sensor``; the axis remap to apply.

    Returns
    -------
    spherecal.io.Recording

    Raises
    ------
    InputError
        The file cannot be read as asked (the reader's message).
    """
    from ..fleet.recording import read_file

    return read_file(args.file, args, columns=columns, sensor=sensor, axes=axes, progress=args.progress,
                     on_notes=common.print_notes)


def fit_recording(args: argparse.Namespace) -> Calibration:
    """Fit the recording ``args.file`` with the fit options (:func:`spherecal.cli.options.add_fit_options`).

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments of ``fit``, ``plot`` or ``report``.

    Returns
    -------
    Calibration
        It takes the sensor's native readings (``--axes`` folded in).

    Raises
    ------
    InputError
        A bad option value or input (exit 2).
    InsufficientDataError
        The readings cannot support a calibration (exit 3).
    """
    from ..errors import InsufficientDataError
    from ..fleet.recording import fit_file

    try:
        cal = extended_fit(args)  # --gyro-columns / --gyro-file / --covariates of a magnetometer
        if cal is not None:
            return cal
        return fit_file(args.file, args, progress=args.progress, on_notes=common.print_notes)
    except InsufficientDataError as exc:
        raise with_covariate_hint(exc, args) from None


def with_covariate_hint(exc, args: argparse.Namespace):
    """A ``changed`` refusal of a file that has a current, throttle or temperature column, with the
    advice to give it (``--covariates NAME``) when it is not given already."""
    from .. import io
    from ..errors import InsufficientDataError

    if "changed" not in getattr(exc, "reasons", ()) or getattr(args, "covariates", None):
        return exc
    names = io.covariate_columns(args.file)
    if not names:
        return exc
    return InsufficientDataError(f"{exc}. The file has a column {', '.join(repr(n) for n in names)}: if the change moves "
                                 f"with it, --covariates {','.join(names)} fits the offset that moves with it",
                                 reasons=exc.reasons, changes=exc.changes, segments=exc.segments)


def extended_fit(args: argparse.Namespace) -> Calibration | None:
    """The gyro-aided fit (``--gyro-columns`` of a magnetometer recording, ``--gyro-file``) and the fit
    with covariates (``--covariates``), or None when neither is asked for (``--gyro-columns`` of an
    accelerometer recording is the accelerometer workflow's).

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments of ``fit``, ``plot`` or ``report``.

    Returns
    -------
    Calibration or None
        It takes the sensor's native readings (``--axes`` folded in).

    Raises
    ------
    InputError
        A streamed file, an accelerometer with ``--gyro-file`` or ``--covariates``, or as
        :func:`fit_with_gyro` and :func:`fit_with_covariates`.
    InsufficientDataError
        The readings cannot support the calibration (exit 3).
    """
    from .. import axes as axes_mod
    from .. import io
    from ..units import canonical

    gfile, gcols, covs = (getattr(args, k, None) for k in ("gyro_file", "gyro_columns", "covariates"))
    if not (gfile or gcols or covs):
        return None  # fit_file checks the unit and the axes of the plain fit
    canonical(args.units)  # a clear error for an unknown unit
    if args.axes:
        axes_mod.parse(args.axes)
    asked = "--gyro-file" if gfile else "--covariates" if covs else "--gyro-columns"
    fmt = args.format or io.detect_format(args.file)
    if args.stream or (io.text.file_size(args.file) > io.STREAM_BYTES and fmt in ("text", "parquet")):
        if not (gcols and not gfile and not covs and args.sensor == "accelerometer"):
            raise InputError(f"{asked}: a streamed fit (--stream, or a file above {io.STREAM_BYTES >> 20} MB) cannot "
                             "use the gyroscope or covariates; fit a shorter stretch of the log")
        return None
    from ..fleet.recording import part_of

    whole = load_recording(args, axes=args.axes)
    rec, rows = part_of(whole, args)
    args.part_rows = rows  # the gyroscope and covariate columns take the same rows
    common.check_readings(rec.xyz, args.file)
    sensor = args.sensor or rec.sensor
    if sensor == "accelerometer":
        if gfile or covs:
            raise InputError(f"{asked}: the gyro-aided fit and covariates are for a magnetometer; an accelerometer's "
                             "gyroscope columns (for its bias over still intervals) are given with --gyro-columns")
        return None
    units = args.units or rec.units
    source = {"source": whole.source_info() if rows is None else {**whole.source_info(), "range": args.range}}
    if gfile or gcols:
        cal = fit_with_gyro(args, rec, sensor, units, source)
    else:
        cal = fit_with_covariates(args, rec, sensor, units, source)
    return axes_mod.fold(cal, args.axes)


def fit_with_gyro(args: argparse.Namespace, rec: Recording, sensor: str | None, units: str | None,
                  source: dict) -> Calibration:
    """The gyro-aided fit (:func:`spherecal.fit.gyro.fit_gyro`) of a magnetometer recording, with
    the gyroscope from ``--gyro-columns`` of the same file or from ``--gyro-file`` (and the
    ``--covariates`` columns, when given).

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments of ``fit`` (``gyro_columns``, ``gyro_file``, ``gyro_units``, ``gyro_window``,
        ``gyro_delay``, ``fs`` and the fit options).
    rec : spherecal.io.Recording
        The magnetometer's readings (``--axes`` applied).
    sensor, units : str or None
        As decided from the options and the recording.
    source : dict
        The recording's description for the metadata.

    Returns
    -------
    Calibration
        In the remapped axes (the caller folds ``--axes`` back).

    Raises
    ------
    InputError
        No time (neither a time column nor ``--fs``), gyroscope columns not found, rates in the
        wrong unit, time stamps that go back.
    InsufficientDataError
        As :func:`spherecal.fit.gyro.fit_gyro`.
    """
    from .. import io
    from ..fit.gyro import fit_gyro
    from ..sensors.magnetometer import field_for

    t = _times(rec, args.fs, args.file)
    gyro_time = None
    if args.gyro_file:
        gcols = args.gyro_columns or io.find_columns(args.gyro_file, "gyroscope")
        if not gcols:
            raise InputError(f"--gyro-file: no gyroscope x, y, z columns found in the header of {args.gyro_file}; "
                             "name them with --gyro-columns")
        grec = io.read(args.gyro_file, columns=gcols, progress=args.progress)
        if grec.time is None:
            raise InputError(f"--gyro-file: {args.gyro_file} has no time column; a gyroscope in another file needs its "
                             "own time stamps on the magnetometer's clock")
        gyro, gyro_time = grec.xyz, np.asarray(grec.time, dtype=float)
        gsrc = {**grec.source_info(), "units": args.gyro_units}
    else:
        grec = load_recording(args, columns=args.gyro_columns)
        rows = getattr(args, "part_rows", None)
        if rows is not None and len(grec.xyz) > rows[-1]:
            grec = grec.select(rows, "the gyroscope's rows of --range")
        if len(grec.xyz) != len(rec.xyz):
            raise InputError(f"--gyro-columns: {len(grec.xyz)} gyroscope rows against {len(rec.xyz)} magnetometer rows; "
                             "the columns must come from the same rows of the file")
        gyro, gsrc = grec.xyz, {"columns": args.gyro_columns, "units": args.gyro_units}
    decided = dict(sensor=sensor or "magnetometer", field=args.field, units=units)
    extra = {}
    if args.location and args.field is None:
        decided["field"], decided["calibrated_units"], extra["field_model"] = field_for(units, args.location, args.date)
    cov = covariate_columns(args, rec) if getattr(args, "covariates", None) else None
    return fit_gyro(rec.xyz, gyro, t, options.fit_options(args, **decided), gyro_time=gyro_time,
                    rows=getattr(args, "part_rows", None),
                    gyro_units=args.gyro_units, window=args.gyro_window, estimate_delay=args.gyro_delay,
                    covariates=cov, metadata={**source, "gyroscope": gsrc, **extra,
                                              **({"covariate_columns": list(cov)} if cov else {})})


def fit_with_covariates(args: argparse.Namespace, rec: Recording, sensor: str | None, units: str | None,
                        source: dict) -> Calibration:
    """The fit with covariates (:func:`spherecal.fit.covariates.fit_covariates`) of ``--covariates``,
    columns of the same file.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments of ``fit`` (``covariates`` and the fit options).
    rec : spherecal.io.Recording
        The readings (``--axes`` applied).
    sensor, units : str or None
        As decided from the options and the recording.
    source : dict
        The recording's description for the metadata.

    Returns
    -------
    Calibration
        In the remapped axes (the caller folds ``--axes`` back).

    Raises
    ------
    InputError
        A column not found, of another length, constant or collinear with another.
    InsufficientDataError
        As :func:`spherecal.fit`.
    """
    from ..fit.covariates import fit_covariates

    cov = covariate_columns(args, rec)
    decided = dict(sensor=sensor, field=args.field, units=units)
    rows = getattr(args, "part_rows", None)
    t = rec.seconds()
    if t is None and args.fs:
        t = (np.arange(len(rec.xyz)) if rows is None else rows) / args.fs
    return fit_covariates(rec.xyz, cov, options.fit_options(args, **decided), time=t, rows=rows,
                          metadata={**source, "covariate_columns": list(cov)})


def covariate_columns(args: argparse.Namespace, rec: Recording) -> dict:
    """The ``--covariates`` columns of ``args.file``, by name.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments (``file``, ``covariates``, ``format``, ``progress``).
    rec : spherecal.io.Recording
        The readings, whose rows the columns must match.

    Returns
    -------
    dict
        Name -> (n,) values.

    Raises
    ------
    InputError
        Names repeated or missing, a column not found or of another length.
    """
    from .. import io

    names = [n.strip() for n in args.covariates.split(",") if n.strip()]
    if not names or len(set(names)) != len(names):
        raise InputError(f"--covariates: expected distinct column names such as current,temperature, found "
                         f"{args.covariates!r}")
    cov = {}
    rows = getattr(args, "part_rows", None)
    for name in names:
        try:
            col = io.read(args.file, columns=f"{name},{name},{name}", format=getattr(args, "format", None),
                          progress=args.progress)
        except InputError as exc:
            raise InputError(f"--covariates: the column {name!r} could not be read from {args.file} ({exc})") from None
        values = col.xyz[:, 0]
        if rows is not None and len(values) > rows[-1]:
            values = values[rows]
        if len(values) != len(rec.xyz):
            raise InputError(f"--covariates: {name!r} has {len(values)} rows against {len(rec.xyz)} readings")
        cov[name] = values
    return cov


def _times(rec: Recording, fs: float | None, where: str) -> np.ndarray:
    """The readings' time stamps in seconds: the file's time column, else ``--fs``."""
    if rec.time is not None:
        return rec.seconds()
    if fs:
        return np.arange(len(rec.xyz)) / fs
    raise InputError(f"{where}: no time column; a gyro-aided fit needs the time of each reading: give the sampling "
                     "rate with --fs HZ")


def add_recording_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments ``plot`` and ``report`` share: the recording, an optional calibration (default:
    fit the recording, with the input and fit options) and ``--quiet``.

    Parameters
    ----------
    p : argparse.ArgumentParser
        The command's parser.
    """
    p.add_argument("file", help="recording")
    p.add_argument("calibration", nargs="?", help="calibration JSON (default: fit the recording)")
    options.add_input_options(p)
    options.add_fit_options(p)
    p.add_argument("--quiet", action="store_true", help="no progress messages")


def recording_and_calibration(args: argparse.Namespace) -> tuple:
    """The readings and the calibration of ``plot`` and ``report``: the calibration given, or the
    recording fitted with the fit options.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments (``file``, ``calibration`` or None, the input and fit options, ``quiet``).

    Returns
    -------
    tuple
        ``(native readings, time or None, calibration, source description)``.

    Raises
    ------
    InputError
        As :func:`fit_recording`, or numbers too large to draw (exit 2).
    """
    status = Status(args.quiet)
    if args.calibration:
        cal = Calibration.load(args.calibration)
        status(f"reading {args.file}")
        rec = load_recording(args, sensor=args.sensor or cal.sensor)
        common.check_readings(rec.xyz, args.file)
    else:
        from .logs import is_log, log_calibration

        status(f"reading and fitting {args.file}")
        if is_log(args):  # as spherecal fit makes it: with the comparison with the vehicle's calibration
            _series, cal = log_calibration(args)
        else:
            cal = fit_recording(args)
        rec = load_recording(args, sensor=args.sensor or cal.sensor)
    status.done()
    check_drawable(cal, rec.xyz, args)
    return rec.xyz, rec.time, cal, rec.source_info()


def check_drawable(cal: Calibration, raw: np.ndarray, args: argparse.Namespace) -> None:
    """Figures of a calibration that does not belong to the readings are drawn (they show the
    mismatch) with a warning; numbers too large to draw are refused.

    Parameters
    ----------
    cal : Calibration
    raw : numpy.ndarray, shape (n, 3)
        The readings to draw.
    args : argparse.Namespace
        Parsed arguments (``file``, ``calibration``), for the messages.

    Raises
    ------
    InputError
        The readings or the calibration's surface are beyond what can be drawn (exit 2).
    """
    where = args.file
    list(common.calibrated_blocks(cal, [raw], where))
    with np.errstate(over="ignore", invalid="ignore"):
        mesh = cal.offset + cal.field * np.linalg.inv(cal.matrix).T
        big = max(float(np.abs(raw[np.isfinite(raw)]).max(initial=0.0)), float(np.abs(mesh).max()))
    if not np.isfinite(big) or big > common.READING_MAX:
        raise InputError(f"{args.calibration or where}: the calibration's numbers (offset up to "
                         f"{float(np.abs(cal.offset).max()):.3g}) are too large to draw; is it a calibration of these "
                         "readings? Fit them instead")
    common.check_match(cal, raw, where, force=True, refuse=False)
