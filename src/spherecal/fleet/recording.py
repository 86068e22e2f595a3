"""The fit of one recording from its settings: the fit ``spherecal fit`` runs, and the one every
device of a fleet runs (so a fleet row and ``spherecal fit`` on the same file agree to the bit).

Which fit runs (rule stated once here):

* a recording of a known accelerometer (``sensor="accelerometer"``, or a format that says so) goes
  through :func:`spherecal.sensors.fit_accelerometer` (gravity as the field, still poses, gyroscope
  bias);
* a known magnetometer through :func:`spherecal.sensors.fit_magnetometer` (the WMM field at
  ``location``);
* anything else, and every file streamed (``stream``, or a text / Parquet file larger than
  :data:`spherecal.io.STREAM_BYTES`), through :func:`spherecal.fit` or
  :func:`spherecal.fit.stream.fit_stream` with one :class:`~spherecal.fit.options.FitOptions`.

The axis remap ``axes`` is applied to the readings and folded back into the calibration, which
therefore always takes the sensor's native readings.

The settings are any object with the attributes of :data:`DEFAULTS` (the parsed arguments of
``spherecal fit``, or :func:`settings` of a dictionary); they are the input options
(``columns``, ``sensor``, ``format``, ``topic``, ``instance``, ``params``, ``axes``) and the fit
options (``field``, ``model``, ``method``, ``prior``, ``checks``, ``units``, ``stream``,
``location``, ``date``, ``gravity``, ``lsb_per_g``, ``static``, ``fs``, ``init_time``,
``gyro_columns``, ``range``) of the command line, with its defaults. ``range`` (``START:END``,
:mod:`spherecal.io.ranges`) fits a part of the recording; every row number reported (outliers,
changes) is the recording's own. Each fit gets the readings' time stamps, for the report of changes.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable, Mapping

import numpy as np

from ..calibration import Calibration
from ..errors import InputError
from ..fit.options import FitOptions
from ..io import Recording
from ..io.limits import check_readings, checked_blocks
from ..profiling import stage

_FIT = FitOptions()
# every setting of a recording's fit and its default (those of `spherecal fit`)
DEFAULTS: dict = {"columns": None, "sensor": None, "format": None, "topic": None, "instance": None, "params": None,
                  "axes": None, "field": None, "model": _FIT.model, "method": _FIT.method, "prior": _FIT.prior,
                  "checks": True, "units": None, "stream": False, "location": None, "date": None,
                  "gravity": "standard", "lsb_per_g": None, "static": "auto", "fs": None, "init_time": None,
                  "gyro_columns": None, "range": None}
STATIC = {"auto": "auto", "yes": True, "no": False}  # `static`: the value the accelerometer workflow takes
# what a sensor workflow sets itself: never passed to it as a keyword
WORKFLOW_DECIDES = ("sensor", "field", "units", "calibrated_units", "gain_prior", "nominal_gain")


def settings(values: Mapping[str, Any] | None = None, **more: Any) -> SimpleNamespace:
    """Settings of a recording's fit: :data:`DEFAULTS` updated by ``values`` and ``more``.

    Parameters
    ----------
    values : mapping, optional
        Settings by name (keys of :data:`DEFAULTS`).
    **more
        More settings by name.

    Returns
    -------
    types.SimpleNamespace
        One attribute per key of :data:`DEFAULTS`.

    Raises
    ------
    InputError
        A name that is not a setting.

    Examples
    --------
    >>> settings({"field": 50.0}).model
    'auto'
    """
    given = {**(values or {}), **more}
    unknown = sorted(set(given) - set(DEFAULTS))
    if unknown:
        raise InputError(f"settings: unknown setting(s) {', '.join(unknown)}; expected some of {', '.join(DEFAULTS)}")
    return SimpleNamespace(**{**DEFAULTS, **given})


def fit_options(s: Any, **decided: Any) -> FitOptions:
    """The :class:`~spherecal.fit.options.FitOptions` of settings ``s`` (model, method, prior, checks)
    and of what was decided from the recording (``sensor``, ``field``, ``units``, ``calibrated_units``).

    Parameters
    ----------
    s : object
        Settings (attributes of :data:`DEFAULTS`).
    **decided
        Options decided from the recording.

    Returns
    -------
    FitOptions
    """
    return FitOptions(model=s.model, method=s.method, prior=s.prior, checks=s.checks, **decided)


def workflow_keywords(options: FitOptions) -> dict:
    """The keywords a sensor workflow takes from ``options``: every field but those it sets itself.

    Parameters
    ----------
    options : FitOptions

    Returns
    -------
    dict
    """
    return {k: v for k, v in options.to_dict().items() if k not in WORKFLOW_DECIDES}


def read_file(path: str | Path, s: Any, *, columns: str | None = None, sensor: str | None = None,
              axes: str | None = None, progress: Callable | None = None,
              on_notes: Callable[[Recording], None] | None = None) -> Recording:
    """Read ``path`` with the input settings of ``s``.

    Parameters
    ----------
    path : str or Path
        The recording.
    s : object
        Settings (attributes of :data:`DEFAULTS`).
    columns, sensor, axes : str, optional
        Override ``s.columns`` and ``s.sensor``; the axis remap to apply.
    progress : callable, optional
        The reader's progress callback.
    on_notes : callable, optional
        Called with the recording (the command line prints its notes).

    Returns
    -------
    spherecal.io.Recording

    Raises
    ------
    InputError
        The file cannot be read as asked (the reader's message).
    """
    from .. import io

    with stage("read the recording"):
        rec = io.read(path, columns=columns if columns is not None else s.columns, sensor=sensor or s.sensor,
                      format=getattr(s, "format", None), topic=getattr(s, "topic", None),
                      instance=getattr(s, "instance", None), axes=axes, progress=progress,
                      params=getattr(s, "params", None))
    if on_notes is not None:
        on_notes(rec)
    return rec


def fit_file(path: str | Path, s: Any, *, progress: Callable | None = None,
             on_notes: Callable[[Recording], None] | None = None) -> Calibration:
    """Fit the recording ``path`` with the settings ``s`` (the rule of the module docstring).

    Parameters
    ----------
    path : str or Path
        The recording.
    s : object
        Settings (attributes of :data:`DEFAULTS`; the parsed arguments of ``spherecal fit``).
    progress : callable, optional
        The reader's progress callback.
    on_notes : callable, optional
        Called with each recording read.

    Returns
    -------
    Calibration
        It takes the sensor's native readings (``axes`` folded in).

    Raises
    ------
    InputError
        A bad setting or input (exit 2).
    InsufficientDataError
        The readings cannot support a calibration (exit 3).
    """
    from .. import axes as axes_mod
    from .. import io
    from ..units import canonical

    path = str(path)
    canonical(s.units)  # a clear error for an unknown unit
    if s.axes:
        axes_mod.parse(s.axes)
    fmt = s.format or io.detect_format(path)
    big = s.stream or (io.text.file_size(path) > io.STREAM_BYTES and fmt in ("text", "parquet"))
    if big:
        from concurrent.futures import ThreadPoolExecutor

        from ..fit.stream import fit_stream

        sensor, decided, extra = _decide(s, s.sensor, s.units)
        make_blocks, names = io.stream(path, columns=s.columns, sensor=sensor, format=fmt, axes=s.axes,
                                       progress=progress, lazy=True)
        make_blocks = checked_blocks(make_blocks, path)
        first = 0
        if getattr(s, "range", None):  # a part of the stream: its rows are counted from the file's first
            from ..io.ranges import stream_range

            make_blocks, first = stream_range(make_blocks, s.range)
        meta = {"source": {"path": path, "name": Path(path).name, "columns": names,
                           "sha256": None, "streamed": True,
                           **({"range": s.range} if getattr(s, "range", None) else {})}, **extra}
        with ThreadPoolExecutor(max_workers=1) as pool:  # hashing releases the GIL: it runs beside the passes
            digest = pool.submit(io.sha256, path)
            cal = fit_stream(make_blocks, fit_options(s, **decided), metadata=meta, first_row=first)
            source = dict(cal.metadata["source"], sha256=digest.result())
        return axes_mod.fold(cal.replace(metadata={**cal.metadata, "source": source}), s.axes)
    rec = read_file(path, s, axes=s.axes, progress=progress, on_notes=on_notes)

    def gyro_reader():
        gcols = s.gyro_columns or io.find_columns(path, "gyroscope")
        return read_file(path, s, columns=gcols, axes=s.axes, progress=progress, on_notes=on_notes).xyz if gcols else None

    return fit_readings(rec, s, source=rec.source_info(), gyro=gyro_reader)


def part_of(rec: Recording, s: Any) -> tuple[Recording, np.ndarray | None]:
    """The readings of the range ``s.range`` (all of them without one) and their row numbers.

    Parameters
    ----------
    rec : spherecal.io.Recording
    s : object
        Settings (``range``: ``START:END`` or None).

    Returns
    -------
    tuple
        (the recording's part, the row numbers of its readings, or None for the whole).

    Raises
    ------
    InputError
        A malformed range, or one that holds no reading.
    """
    spec = getattr(s, "range", None)
    if not spec:
        return rec, None
    from ..io.ranges import select_range

    return select_range(rec, spec, fs=getattr(s, "fs", None))


def fit_readings(rec: Recording, s: Any, *, source: dict, gyro: Callable[[], np.ndarray | None] | None = None,
                 rows: np.ndarray | None = None) -> Calibration:
    """Fit readings already read (a file's, or one device's rows of a dataset) with the settings ``s``.

    Parameters
    ----------
    rec : spherecal.io.Recording
        The readings (axes already remapped by ``s.axes``).
    s : object
        Settings (attributes of :data:`DEFAULTS`).
    source : dict
        Where the readings came from (the calibration's ``metadata["source"]``).
    gyro : callable, optional
        Returns the gyroscope readings of an accelerometer recording, or None.
    rows : numpy.ndarray, optional
        The row numbers of ``rec``'s readings in the file, when ``rec`` is a part of it already (the
        parts of ``spherecal fit --segments``); ``s.range`` is then not applied again.

    Returns
    -------
    Calibration
        It takes the sensor's native readings (``axes`` folded in).

    Raises
    ------
    InputError
        A bad setting or input (exit 2).
    InsufficientDataError
        The readings cannot support a calibration (exit 3).
    """
    from .. import axes as axes_mod
    from ..fit import fit
    from ..sensors import fit_accelerometer, fit_magnetometer
    from ..units import canonical

    canonical(s.units)
    whole = rec
    if rows is None:
        rec, rows = part_of(rec, s)
    check_readings(rec.xyz, rec.path)
    sensor = s.sensor or rec.sensor
    units = s.units or rec.units
    meta = {"source": source if rows is None else {**source, "range": s.range, "rows": int(len(rows))}}
    t = rec.seconds()
    if t is None and s.fs:
        t = (np.arange(len(whole.xyz)) if rows is None else rows) / float(s.fs)
    when = dict(time=t, rows=rows)
    if sensor == "accelerometer":
        g = gyro() if gyro is not None else None
        if g is not None and rows is not None and len(g) == len(whole.xyz):
            g = g[rows]
        cal = fit_accelerometer(rec.xyz, units=units, lsb_per_g=s.lsb_per_g, gravity=s.gravity,
                                location=s.location, static=STATIC[s.static],
                                fs=s.fs or rec.sample_rate(), gyro=g,
                                init_time=s.init_time if s.init_time is not None else rec.init_time(),
                                metadata=meta, **when, **workflow_keywords(fit_options(s)))
    elif sensor == "magnetometer":
        cal = fit_magnetometer(rec.xyz, units=units, location=s.location, date=s.date, field=s.field,
                               metadata=meta, **when, **workflow_keywords(fit_options(s)))
    else:
        sensor, decided, extra = _decide(s, sensor, units)
        cal = fit(rec.xyz, fit_options(s, **decided), metadata={**meta, **extra}, **when)
    return axes_mod.fold(cal, s.axes)


def _decide(s, sensor, units):
    """sensor, the FitOptions decided from the settings, and the extra metadata, for the general fit."""
    from ..sensors.magnetometer import field_for

    if s.location and sensor is None:
        raise InputError("--location: say which sensor the readings are from (--sensor magnetometer for the "
                         "WMM field, --sensor accelerometer with --gravity local)")
    decided = dict(sensor=sensor, field=s.field, units=units)
    extra = {}
    if sensor == "magnetometer" and s.location and s.field is None:
        decided["field"], decided["calibrated_units"], extra["field_model"] = field_for(units, s.location, s.date)
    return sensor, decided, extra
