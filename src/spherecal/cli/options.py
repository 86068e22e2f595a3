"""The option groups several commands share, built from the library's own choices, and their
mapping onto the library.

Every choice list comes from the module that owns it: methods, models and sensors from
:mod:`spherecal.fit.options`, reader formats from :mod:`spherecal.io`, units from
:mod:`spherecal.units`; the defaults of the fit options are those of
:class:`~spherecal.fit.options.FitOptions`. A value is checked where it is parsed when argparse can
(a type from :mod:`spherecal.cli.common`), else by the library, whose message names the option.

:func:`fit_options` is the one place a :class:`~spherecal.fit.options.FitOptions` is made from
parsed arguments; :func:`workflow_keywords` gives the part of it a sensor workflow
(:func:`~spherecal.sensors.fit_accelerometer`, :func:`~spherecal.sensors.fit_magnetometer`)
takes as keywords - the workflow itself decides the sensor, the field, the units and the gain prior.
"""

from __future__ import annotations

import argparse

from .. import io
from ..fit.gyro import GYRO_UNITS, WINDOW_S as GYRO_WINDOW
from ..fit.options import METHODS, MODELS, SENSOR_NAMES, FitOptions
from ..units import KIND
from . import common
from .common import non_negative, positive, whole

DEFAULTS = FitOptions()
STATIC = {"auto": "auto", "yes": True, "no": False}  # --static: the value the accelerometer workflow takes
SIGNED_VALUE_OPTIONS = ("--axes",)  # values may start with "-": joined to the option before parsing (cli.main)
# what a sensor workflow sets itself: never passed to it as a keyword
WORKFLOW_DECIDES = ("sensor", "field", "units", "calibrated_units", "gain_prior", "nominal_gain")


def unit_names(kind: str | None = None) -> str:
    """The unit names of :mod:`spherecal.units` of one kind ("acceleration" or "magnetic"; None:
    all), and ``counts``, for help texts.

    Parameters
    ----------
    kind : {"acceleration", "magnetic"}, optional

    Returns
    -------
    str
        The names, joined for a sentence.

    Examples
    --------
    >>> unit_names("acceleration")
    'g, m/s^2 or counts'
    """
    names = [u for u, k in KIND.items() if kind is None or k in (kind, "counts")]
    return ", ".join(names[:-1]) + " or " + names[-1]


def add_input_options(p: argparse.ArgumentParser, *, axes: bool = True) -> None:
    """Which readings of a file to use: columns, sensor, format, log topic and instance (and the
    axis remap, with ``axes``).

    Parameters
    ----------
    p : argparse.ArgumentParser
        The command's parser.
    axes : bool
        Also add ``--axes`` (commands that fit; applying a calibration takes native axes).
    """
    p.add_argument("--columns", help="x,y,z columns by name or 0-based index (default: found from the header)")
    p.add_argument("--sensor", choices=SENSOR_NAMES, help="which sensor the readings are from")
    p.add_argument("--format", choices=io.FORMATS, help="input format (default: found from the content)")
    p.add_argument("--topic", help="log topic or message to read (ULog topic, DataFlash message, ROS topic)")
    p.add_argument("--instance", type=whole(0), help="sensor instance in the log, from 0 (MAG = 0, MAG2 = 1; ULog "
                   "multi_id; RAW_IMU = 0, SCALED_IMU2 = 1)")
    p.add_argument("--params", help="the vehicle's parameters (.param / .params file) for a log that lacks them")
    if axes:
        p.add_argument("--axes", help="remap and flip axes before fitting, e.g. -Y,+X,-Z (folded into the calibration)")


def add_estimator_options(p: argparse.ArgumentParser) -> None:
    """``--model`` and ``--method``, with the choices and defaults of
    :class:`~spherecal.fit.options.FitOptions`.

    Parameters
    ----------
    p : argparse.ArgumentParser
        The command's parser.
    """
    p.add_argument("--model", default=DEFAULTS.model, choices=MODELS,
                   help=f"ellipsoid model (default: {DEFAULTS.model}, by information criterion)")
    p.add_argument("--method", default=DEFAULTS.method, choices=METHODS,
                   help=f"estimator (default: {DEFAULTS.method}; 'paper' is the published mean-centre baseline)")


def add_fit_options(p: argparse.ArgumentParser) -> None:
    """The options of a fit: field, model, method, prior, refusal rules, units, streaming, and the
    sensor workflow options (:func:`add_sensor_options`).

    Parameters
    ----------
    p : argparse.ArgumentParser
        The command's parser.
    """
    p.add_argument("--field", type=float, help="target magnitude of the calibrated readings (default: the fitted radius)")
    add_estimator_options(p)
    p.add_argument("--prior", type=float, default=DEFAULTS.prior,
                   help=f"width of the isotropy prior, 0 disables it (default {DEFAULTS.prior:g})")
    p.add_argument("--no-checks", dest="checks", action="store_false",
                   help="report the fit even when a refusal rule holds (the reasons become warnings); see "
                        "spherecal.fit.checks")
    p.add_argument("--units", help=f"unit of the raw readings: {unit_names()}")
    p.add_argument("--stream", action="store_true",
                   help=f"stream the file (two passes, bounded memory); automatic above {io.STREAM_BYTES >> 20} MB")
    p.add_argument("--range", metavar="START:END",
                   help="fit a part of the recording: reading numbers (1500:3000, 1500:) or times in seconds "
                        "(30s:60s), as a 'changed' refusal names them")
    add_sensor_options(p)


def add_sensor_options(p: argparse.ArgumentParser) -> None:
    """The options of the accelerometer and magnetometer workflows (:mod:`spherecal.sensors`):
    location, date, gravity, sensitivity, still poses, sampling rate, gyroscope columns.

    Parameters
    ----------
    p : argparse.ArgumentParser
        The command's parser.
    """
    g = p.add_argument_group("sensor workflows")
    g.add_argument("--location", type=common.location,
                   help="LAT,LON[,HEIGHT_M]: WMM2025 field (magnetometer) or normal gravity (--gravity local)")
    g.add_argument("--date", help="YYYY-MM-DD for the magnetic model (default: today)")
    g.add_argument("--gravity", default="standard",
                   help="accelerometer field: standard (1 g), local (WGS84 normal gravity at --location) or m/s^2")
    g.add_argument("--lsb-per-g", type=positive("counts per g"), help="accelerometer sensitivity when --units counts")
    g.add_argument("--static", choices=tuple(STATIC), default="auto",
                   help="accelerometer: fit the still poses of the log (auto: when at least 6 are found)")
    g.add_argument("--fs", type=positive("Hz"), help="sampling rate in Hz (default: from the time column or the file's metadata)")
    g.add_argument("--init-time", type=non_negative("s"),
                   help="length of the initial still period in s (default: from metadata)")
    g.add_argument("--gyro-columns", help="gyroscope x,y,z columns: accelerometer, report their bias over the still "
                                          "intervals (found from the header if omitted); otherwise a gyro-aided fit "
                                          "of the magnetometer (spherecal.fit.gyro)")
    g.add_argument("--gyro-units", choices=GYRO_UNITS, default="rad/s",
                   help="unit of the gyroscope columns of a gyro-aided fit (default rad/s; deg/s given as rad/s is refused)")
    g.add_argument("--gyro-file", help="gyro-aided fit with the gyroscope in another file (its own time column, same "
                                       "clock); --gyro-columns then names its columns (default: found from its header)")
    g.add_argument("--gyro-window", type=positive("s"), default=GYRO_WINDOW,
                   help=f"seconds between the two readings each gyro-aided residual compares (default {GYRO_WINDOW:g})")
    g.add_argument("--covariates", help="NAME[,NAME...]: columns (current, throttle, temperature...) the offset moves "
                                        "with; each kept only if it explains the readings (spherecal.fit.covariates)")
    g.add_argument("--gyro-delay", action="store_true",
                   help="gyro-aided fit: also estimate the delay between the two streams (within +-0.3 s)")


def fit_options(args: argparse.Namespace, **decided) -> FitOptions:
    """The :class:`~spherecal.fit.options.FitOptions` of the parsed fit options.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments of a command with :func:`add_fit_options`.
    **decided
        Options the command decided from the recording rather than from an option (``sensor``,
        ``field``, ``units``, ``calibrated_units``).

    Returns
    -------
    FitOptions

    Raises
    ------
    InputError
        A value the fit does not accept (``--field nan``, ``--prior -1``); the message names it.
    """
    return FitOptions(model=args.model, method=args.method, prior=args.prior, checks=args.checks, **decided)


def workflow_keywords(options: FitOptions) -> dict:
    """The keywords a sensor workflow takes from ``options``: every field but those it sets itself
    (:data:`WORKFLOW_DECIDES`).

    Parameters
    ----------
    options : FitOptions

    Returns
    -------
    dict
        ``model``, ``method``, ``prior``, ``checks`` and the other fit settings.

    Examples
    --------
    >>> sorted(workflow_keywords(FitOptions(method="geometric")))
    ['checks', 'cv_folds', 'max_refine', 'method', 'model', 'prior', 'seed']
    """
    return {k: v for k, v in options.to_dict().items() if k not in WORKFLOW_DECIDES}
