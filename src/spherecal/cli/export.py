"""``spherecal export``: a calibration JSON in another ecosystem's format (:mod:`spherecal.export`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..export import FORMATS, INSTANCES
from . import common, logs
from .common import Subparsers


def add_parser(subparsers: Subparsers) -> argparse.ArgumentParser:
    """Add ``export`` to the subcommands.

    Parameters
    ----------
    subparsers : Subparsers
        What :meth:`argparse.ArgumentParser.add_subparsers` returned.

    Returns
    -------
    argparse.ArgumentParser
        The command's parser (its ``run`` default is :func:`run`).
    """
    ranges = ", ".join(f"{fmt} {r.start}-{r.stop - 1}" for fmt, r in INSTANCES.items())
    p = subparsers.add_parser("export", help="write a calibration for another ecosystem",
                              description="Convert a calibration JSON to: " + ", ".join(FORMATS) +
                                          ". Each file states its own formula.")
    p.add_argument("calibration", help="calibration JSON written by 'spherecal fit -o'")
    p.add_argument("--to", required=True, choices=FORMATS, help="target format")
    p.add_argument("--name", default="spherecal", help="identifier prefix in C / Arduino code")
    p.add_argument("--instance", type=int, help=f"autopilot sensor instance, from 0 like fit --instance ({ranges}: "
                   "ArduPilot COMPASS_OFS, OFS2, OFS3; PX4 CAL_MAGn); default: the one the calibration was fitted on")
    p.add_argument("-o", "--output", help="output file (default: standard output)")
    p.add_argument("--force", action="store_true",
                   help="write autopilot parameters that the autopilot's own calibrator or pre-arm checks would "
                        "refuse, or that the comparison with the vehicle's calibration advises against (the file "
                        "says which)")
    p.set_defaults(run=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Write ``args.calibration`` in the format ``args.to``.

    A target whose extension implies another format is written with a warning.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments of ``export``.

    Returns
    -------
    int
        The exit code, 0 (a failure is raised: a :class:`~spherecal.errors.SpherecalError`
        carries its exit code).

    Raises
    ------
    InputError
        A bad instance, output or calibration (exit 2).
    """
    from ..calibration import Calibration
    from ..export import EXTENSIONS, check_instance, export

    check_instance(args.to, args.instance)
    common.check_outputs((args.output, "-o"), inputs=[args.calibration])
    cal = Calibration.load(args.calibration)
    keep = logs.keep_current(cal.metadata.get("vehicle"), args.to, neither=True)
    if keep and not args.force:
        from ..errors import InsufficientDataError

        raise InsufficientDataError(f"{args.calibration}: its comparison with the vehicle's current calibration says to "
                                    f"keep that ({keep}); nothing written. Keep the vehicle's parameters, or write the "
                                    "new ones anyway with --force", reasons=("keep",))
    opts = {"name": args.name, "limits": common.export_limits(args)}
    if args.instance is not None:
        opts["instance"] = args.instance
    text, warns = export(cal, args.to, **opts)
    common.write_output(args.output, text)
    if args.to in ("ardupilot", "px4"):  # what the file changes on the vehicle, parameter by parameter
        from ..export.autopilot import parameter_changes

        for name, old, new in parameter_changes(cal, text, args.to):
            print(f"change: {logs.change_text(name, old, new)}", file=sys.stderr)
    if args.output:
        implied = EXTENSIONS.get(Path(args.output).suffix.lower())
        if implied and implied != args.to and (implied, args.to) not in (("c", "arduino"), ("arduino", "c")):
            warns = [f"{args.output} has the extension of {implied} files but holds {args.to}"] + list(warns)
        print(f"wrote {args.output} ({args.to})", file=sys.stderr)
    for w in warns:
        print(f"warning: {w}", file=sys.stderr)
    return 0
