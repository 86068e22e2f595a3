"""``spherecal fit``: fit a calibration to a recording, print its summary, write it in any format."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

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
    p.add_argument("--segments", choices=("auto",),
                   help="auto: fit every stationary part of a recording whose sensor changed while it was recorded "
                        "(sessions appended, a remount, two switching states) on its own; -o writes NAME.partN.EXT "
                        "for each part fitted")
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
    if args.segments:
        return run_segments(args)
    cal = fit_recording(args)
    lim = common.export_limits(args)
    texts = [(out, format_for(out), *export(cal, format_for(out), limits=lim)) for out in args.output or []]
    notes = []
    common.write_outputs([(out, text) for out, _fmt, text, _w in texts])  # every export made first, then all or none
    for out, fmt, _text, warns in texts:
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


def part_path(path: str, k: int) -> str:
    """NAME.partK.EXT of an output path.

    Examples
    --------
    >>> part_path("out/cal.json", 2)
    'out/cal.part2.json'
    """
    from pathlib import Path

    p = Path(path)
    return str(p.with_name(f"{p.stem}.part{k}{p.suffix}"))


def run_segments(args: argparse.Namespace) -> int:
    """``fit --segments auto``: every stationary part of the recording fitted on its own
    (:func:`spherecal.fit.segments.segments_by` with the fit ``spherecal fit`` runs).

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments of ``fit``.

    Returns
    -------
    int
        0 when at least one part was fitted.

    Raises
    ------
    InputError
        A streamed file, a gyro-aided fit or covariates (one ellipsoid per part is the plain fit's).
    InsufficientDataError
        No part could be fitted (exit 3), with each part's reason.
    """
    from types import SimpleNamespace

    from ..errors import InsufficientDataError
    from ..export import export, format_for
    from ..fit.segments import segments_by
    from ..fleet.recording import fit_readings, part_of
    from ..io import STREAM_BYTES, detect_format
    from ..io.text import file_size
    from ..report.text import summary
    from .fitting import load_recording

    extra = [o for o, v in (("--gyro-columns", args.gyro_columns), ("--gyro-file", args.gyro_file),
                            ("--covariates", args.covariates)) if v]
    fmt = args.format or detect_format(args.file)
    if args.stream or (file_size(args.file) > STREAM_BYTES and fmt in ("text", "parquet")):
        extra.append(f"--stream (or a file above {STREAM_BYTES >> 20} MB)")
    if extra:
        raise InputError(f"--segments: not with {', '.join(extra)}; fit one part with --range START:END instead")
    whole = load_recording(args, axes=args.axes)
    rec, base = part_of(whole, args)
    base = np.arange(len(whole.xyz)) if base is None else base
    source = whole.source_info()

    def fit_rows(rows, checks):
        settings = SimpleNamespace(**{**vars(args), "checks": args.checks and checks, "range": None})
        part = rec.select(rows, "a part") if len(rows) < len(rec.xyz) else rec
        return fit_readings(part, settings, source=source, rows=base[rows])

    t = rec.seconds()
    if t is None and args.fs:
        t = base / float(args.fs)
    result = segments_by(fit_rows, len(rec.xyz), t, rows=base)
    fitted = [p for p in result.parts if p.calibration is not None]
    if not fitted:
        raise InsufficientDataError("samples: no part of the recording supports a calibration: " + "; ".join(
            f"part {p.part} (rows {_rows_text(p.stretches)}): {p.refusal}" for p in result.parts))
    notes = []
    texts = []
    for p in fitted:  # every export is made before the first file is written
        for out in args.output or []:
            texts.append((part_path(out, p.part), format_for(out),
                          *export(p.calibration, format_for(out), limits=common.export_limits(args))))
    common.write_outputs([(out, text) for out, _fmt, text, _w in texts])  # all or none
    for out, fmt_, _text, warns in texts:
        notes.append(f"wrote {out} ({fmt_})" + "".join(f"\n  warning: {w}" for w in warns))
    if args.json:
        print(json.dumps(result.to_dict(), allow_nan=False))
        for n in notes:
            print(n, file=sys.stderr)
        return 0
    print(f"spherecal fit --segments auto: {len(result.parts)} part{'s' if len(result.parts) > 1 else ''}"
          + (f", {len(result.changes)} change{'s' if len(result.changes) > 1 else ''} found:" if result.changes
             else ": no change found along the recording"))
    for c in result.changes:
        print(f"  - {c.describe()}")
    for p in result.parts:
        print(f"\npart {p.part}: rows {_rows_text(p.stretches)}" + (f" (t = {_times_text(p.times)})" if p.times else ""))
        print(summary(p.calibration, source=args.file) if p.calibration is not None else f"  refused: {p.refusal}")
    if notes:
        print("\n" + "\n".join(notes))
    return 0


def _rows_text(stretches) -> str:
    s = ", ".join(f"{a}:{b}" for a, b in stretches[:6])
    return s + (f", ... ({len(stretches)} stretches)" if len(stretches) > 6 else "")


def _times_text(times) -> str:
    s = ", ".join(f"{a:.2f}-{b:.2f} s" for a, b in times[:6])
    return s + (", ..." if len(times) > 6 else "")
