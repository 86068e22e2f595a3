"""``spherecal fit``: fit a calibration to a recording, print its summary, write it in any format."""

from __future__ import annotations

import argparse
import json
import sys

from ..errors import InputError
from ..export import EXTENSIONS
from . import common, logs, options
from .common import Subparsers
from .fitting import fit_recording


def add_parser(subparsers: Subparsers) -> argparse.ArgumentParser:
    """Add ``fit`` to the subcommands.

    Parameters
    ----------
    subparsers : Subparsers
        What :meth:`argparse.ArgumentParser.add_subparsers` returned.

    Returns
    -------
    argparse.ArgumentParser
        The command's parser (its ``run`` default is :func:`run`).
    """
    p = subparsers.add_parser("fit", help="fit a calibration to a recording", description="Fit a calibration to a recording.")
    p.add_argument("file", help="recording: CSV / text with x, y, z columns, .npy, Parquet or a flight log")
    options.add_input_options(p)
    options.add_fit_options(p)
    p.add_argument("-o", "--output", action="append",
                   help="write the calibration; the format follows the extension (" + " ".join(EXTENSIONS) +
                        "); may be given more than once")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the summary")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    logs.add_fit_options(p)
    p.set_defaults(run=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Fit ``args.file``; every output is made before the first is written.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments of ``fit``.

    Returns
    -------
    int
        The exit code, 0 (a failure is raised: a :class:`~spherecal.errors.SpherecalError`
        carries its exit code).

    Raises
    ------
    InputError
        A bad output, recording or option value (exit 2).
    InsufficientDataError
        The readings cannot support a calibration (exit 3); nothing is written.
    """
    from ..export import export, format_for

    if logs.is_log(args):  # flight and robot logs: raw readings, the vehicle's calibration, orientation
        extra = [o for o, v in (("--gyro-columns", args.gyro_columns), ("--gyro-file", args.gyro_file)) if v]
        if extra:
            raise InputError(f"{', '.join(extra)}: a flight log's gyroscope is taken with --gyro-aided (and its "
                             "current and throttle with --covariates current,throttle)")
        return logs.cmd_fit_log(args)
    common.check_outputs(*[(o, "-o", format_for) for o in args.output or []], inputs=[args.file])
    cal = fit_recording(args)
    texts = [(out, format_for(out), *export(cal, format_for(out))) for out in args.output or []]
    notes = []
    for out, fmt, text, warns in texts:  # every export is made before the first file is written
        common.write_output(out, text)
        notes.append(f"wrote {out} ({fmt})" + "".join(f"\n  warning: {w}" for w in warns))
    if args.json:
        print(json.dumps(cal.to_dict(), allow_nan=False))
        for n in notes:
            print(n, file=sys.stderr)
    else:
        from ..report.text import summary

        print(summary(cal, source=args.file))
        if notes:
            print("\n" + "\n".join(notes))
    return 0
