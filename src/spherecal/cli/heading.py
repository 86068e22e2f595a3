"""``spherecal heading``: magnetic and true heading of a calibrated magnetometer (:func:`spherecal.sensors.headings`)."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from ..errors import InputError
from . import common
from .common import Subparsers

SIGNED_VALUE_OPTIONS = ("--forward", "--up")  # "--up -Z": joined to the option before parsing (cli.main)


def add_parser(subparsers: Subparsers) -> argparse.ArgumentParser:
    """Add ``heading`` to the subcommands.

    Parameters
    ----------
    subparsers : Subparsers
        What :meth:`argparse.ArgumentParser.add_subparsers` returned.

    Returns
    -------
    argparse.ArgumentParser
        The command's parser (its ``run`` default is :func:`run`).
    """
    p = subparsers.add_parser("heading", help="magnetic and true heading from a magnetometer calibration",
                              description="Headings (degrees clockwise from north) of the forward axis; tilt-compensated "
                                          "when accelerometer columns and a calibration are given.")
    p.add_argument("calibration", help="magnetometer calibration JSON")
    p.add_argument("file", help="recording of the magnetometer (and the accelerometer)")
    p.add_argument("--columns", help="magnetometer x,y,z columns")
    p.add_argument("--acc-cal", help="accelerometer calibration JSON (tilt compensation)")
    p.add_argument("--acc-columns", help="accelerometer x,y,z columns (with --acc-cal); the accelerometer reads the "
                                         "specific force: +1 g along the axis pointing up at rest (flip readings "
                                         "that show -1 g up)")
    p.add_argument("--forward", default="+X", help="the device's forward axis (default +X)")
    p.add_argument("--up", default="+Z", help="the axis pointing up when level, without an accelerometer (default +Z)")
    p.add_argument("--declination", type=common.in_range(-180, 180, "degrees"),
                   help="degrees east (default: from the calibration's field model, or --location)")
    p.add_argument("--location", type=common.location, help="LAT,LON[,HEIGHT_M] for the declination")
    p.add_argument("--date", help="YYYY-MM-DD for the declination")
    p.add_argument("-o", "--output", help="output CSV (default: standard output)")
    p.add_argument("--force", action="store_true",
                   help="write even when the readings do not fit the calibration (another sensor or unit)")
    p.set_defaults(run=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Write the headings of ``args.file`` as CSV.

    Without a declination (``--declination``, ``--location`` or the calibration's field model)
    the true heading is not written, and a note says so.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments of ``heading``.

    Returns
    -------
    int
        The exit code, 0 (a failure is raised: a :class:`~spherecal.errors.SpherecalError`
        carries its exit code).

    Raises
    ------
    InputError
        A bad output, calibration (not a magnetometer's) or recording (exit 2).
    CalibrationMismatch
        The readings do not fit the calibration and ``--force`` was not given (exit 3).
    """
    from .. import io
    from ..calibration import Calibration
    from ..sensors import headings, wmm
    from ..sensors.geomagnetic import parse_location

    common.check_outputs((args.output, "-o"), inputs=[args.calibration, args.file, args.acc_cal])
    if bool(args.acc_cal) != bool(args.acc_columns):
        raise InputError("tilt compensation needs both --acc-cal and --acc-columns")
    cal = Calibration.load(args.calibration)
    if cal.sensor not in (None, "magnetometer"):
        raise InputError(f"{args.calibration}: a heading needs a magnetometer calibration, found a {cal.sensor} one")
    mag = io.read(args.file, columns=args.columns, sensor="magnetometer", progress=args.progress)
    common.print_notes(mag)
    where = f"{args.file} [{','.join(map(str, mag.columns))}]"
    common.check_match(cal, mag.xyz, where, args.force)
    acc = None
    if args.acc_cal:
        acal = Calibration.load(args.acc_cal)
        if acal.sensor not in (None, "accelerometer"):
            raise InputError(f"--acc-cal {args.acc_cal}: expected an accelerometer calibration, found a {acal.sensor} one")
        araw = io.read(args.file, columns=args.acc_columns, progress=args.progress).xyz
        common.check_match(acal, araw, f"{args.file} [{args.acc_columns}]", args.force)
        acc = next(common.calibrated_blocks(acal, [araw], f"{args.file} [{args.acc_columns}]"))[1]
    decl = args.declination
    if decl is None and args.location:
        lat, lon, h = parse_location(args.location)
        decl = wmm(lat, lon, h, args.date).declination_deg
    if decl is None:
        decl = (cal.metadata.get("field_model") or {}).get("declination_deg")
        if decl is not None and not (isinstance(decl, (int, float)) and np.isfinite(decl)):
            raise InputError(f"{args.calibration}: metadata.field_model.declination_deg is not a number; give "
                             "--declination")
    m = next(common.calibrated_blocks(cal, [mag.xyz], where))[1]
    with np.errstate(invalid="ignore", divide="ignore"):
        h = headings(m, acc, forward=args.forward, up=args.up, declination_deg=decl or 0.0)
    cols = [h["magnetic_deg"]] + ([h["true_deg"]] if decl is not None else [])
    header = "magnetic_heading_deg" + (",true_heading_deg" if decl is not None else "")
    if acc is not None:
        cols += [h["inclination_deg"], h["tilt_deg"]]
        header += ",inclination_deg,tilt_deg"
    table = np.column_stack(cols)
    # a zero or missing vector has no direction: its row is left empty, not nan
    table[~np.all(np.isfinite(m), axis=1) | (np.linalg.norm(np.nan_to_num(m), axis=1) == 0)] = np.nan
    with common.output(args.output) as out:
        out.write(header + "\n")
        common.write_rows(out, table, fmt="%.4f")
    empty = int(np.count_nonzero(~np.all(np.isfinite(table), axis=1)))
    if empty:
        common.note(f"{empty} readings have no direction (missing or zero): their rows are left empty")
    if decl is None:
        print("note: no declination known (give --location or --declination) - true heading not written", file=sys.stderr)
    return 0
