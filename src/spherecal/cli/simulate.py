"""``spherecal simulate``: a synthetic cloud with a known truth (:mod:`spherecal.simulate`).

``--preset board`` writes a combined IMU log instead (:func:`spherecal.simulate.simulate_board`): columns
``t,ax,ay,az,gx,gy,gz,mx,my,mz`` (accelerometer counts, gyroscope rad/s, magnetometer uT), and ``--truth``
holds both true calibrations and the gyroscope bias.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from ..errors import InputError
from ..simulate import BOARD, COVERAGES, PRESETS, VEHICLE_MOTIONS
from ..simulate_hand import CHANGES
from . import common
from .common import Subparsers, in_range, non_negative, positive, whole


def add_parser(subparsers: Subparsers) -> argparse.ArgumentParser:
    """Add ``simulate`` to the subcommands.

    Parameters
    ----------
    subparsers : Subparsers
        What :meth:`argparse.ArgumentParser.add_subparsers` returned.

    Returns
    -------
    argparse.ArgumentParser
        The command's parser (its ``run`` default is :func:`run`).
    """
    p = subparsers.add_parser("simulate", help="make a synthetic cloud with a known truth",
                              description="Make a synthetic cloud with known truth (see spherecal.simulate).")
    p.add_argument("-n", type=whole(1), default=None,
                   help="number of readings (default 1000); with --vehicle the seconds of the log (default 120)")
    p.add_argument("--preset", choices=(*PRESETS, "board"),
                   help="sensor preset (adxl345: the seed paper's accelerometer; board: a combined accelerometer + "
                        "gyroscope + magnetometer log t,ax..az,gx..gz,mx..mz with still poses, for fit-pair)")
    p.add_argument("--coverage", default="full", choices=COVERAGES, help="orientations covered (default full)")
    p.add_argument("--field", type=positive(), default=1.0, help="field magnitude (default 1)")
    p.add_argument("--offset", default="0,0,0", help="offset in units of the field, e.g. 0.3,-0.2,0.5")
    p.add_argument("--scale", default="1,1,1", help="per-axis scale, e.g. 1.05,0.97,1.0")
    p.add_argument("--cross", default="0,0,0", help="symmetric cross-axis terms xy,xz,yz")
    p.add_argument("--misalignment", default="0,0,0", help="roll,pitch,yaw of the sensor frame in degrees")
    p.add_argument("--noise", type=non_negative(), default=0.005, help="noise standard deviation in units of the field")
    p.add_argument("--counts-per-unit", type=positive(), help="quantise to integer counts at this many counts per field unit")
    p.add_argument("--outliers", type=in_range(0, 0.9), default=0.0, help="share of gross outliers, e.g. 0.05")
    p.add_argument("--cap-angle", type=in_range(1, 180, "degrees"), default=60.0,
                   help="cap mode: directions within this angle of +Z, degrees (default 60)")
    p.add_argument("--band-angle", type=in_range(1, 90, "degrees"), default=30.0,
                   help="band mode: latitudes within +- this angle, degrees (default 30)")
    p.add_argument("--tilt", type=in_range(0, 90, "degrees"), default=25.0,
                   help="yaw mode: roll/pitch range in degrees (0: planar)")
    p.add_argument("--inclination", type=in_range(-90, 90, "degrees"), default=None,
                   help=f"yaw mode and board: field inclination in degrees (default 60; board: {BOARD['inclination']})")
    p.add_argument("--poses", type=whole(1, 100000), default=None,
                   help=f"poses mode: number of static poses (default 12; board: {BOARD['n_poses']})")
    p.add_argument("--vehicle", choices=tuple(VEHICLE_MOTIONS),
                   help="a vehicle's log instead of a cloud: magnetometer (field 50) and gyroscope (rad/s) at 100 Hz "
                        "with a time column (t_s,mx,my,mz,gx,gy,gz); -n is then the number of seconds (default 120)")
    p.add_argument("--hand", action="store_true",
                   help="a device turned by hand at 50 Hz instead of a cloud (t_s,x,y,z in time order; "
                        "spherecal.simulate_hand): -n readings, --cap-angle 180 covers the whole sphere")
    p.add_argument("--change", metavar="KIND[:SIZE]",
                   help="with --hand, the sensor changes while it is recorded: " + ", ".join(CHANGES)
                        + " (SIZE in units of the field, or a share of readings for clip; default 0.1), e.g. jump:0.1")
    p.add_argument("--seed", type=whole(0), default=0, help="random seed (default 0)")
    p.add_argument("-o", "--output", required=True, help="output CSV of raw readings")
    p.add_argument("--truth", help="write the true calibration (JSON)")
    p.set_defaults(run=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Write the simulated readings (and the truth with ``--truth``).

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments of ``simulate``.

    Returns
    -------
    int
        The exit code, 0 (a failure is raised: a :class:`~spherecal.errors.SpherecalError`
        carries its exit code).

    Raises
    ------
    InputError
        A bad output or option value, or options that give readings that are not finite (exit 2).
    """
    from ..simulate import simulate

    common.check_outputs((args.output, "-o"), (args.truth, "--truth"))
    if args.preset is not None and args.vehicle:
        raise InputError(f"--preset {args.preset} --vehicle {args.vehicle}: two different logs; choose one")
    if args.preset == "board":
        return run_board(args)
    if args.vehicle:
        return _vehicle(args)
    if args.hand or args.change:
        return _hand(args)
    sim = simulate(
        1000 if args.n is None else args.n, field=args.field, offset=common.floats(args.offset, 3, "offset"),
        scale=common.floats(args.scale, 3, "scale"), cross=common.floats(args.cross, 3, "cross"),
        misalignment=common.floats(args.misalignment, 3, "misalignment"),
        noise=args.noise, counts_per_unit=args.counts_per_unit, outliers=args.outliers, coverage=args.coverage,
        cap_angle=args.cap_angle, band_angle=args.band_angle, tilt=args.tilt,
        inclination=60.0 if args.inclination is None else args.inclination,
        n_poses=args.poses or 12, seed=args.seed, preset=args.preset,
    )
    if not np.all(np.isfinite(sim.raw)):
        raise InputError("simulate: the options give readings that are not finite numbers; use smaller values")
    fmt = "%d" if (args.counts_per_unit or args.preset) else "%.9g"
    with common.output(args.output) as out:
        out.write("x,y,z,outlier\n")
        np.savetxt(out, np.column_stack([sim.raw, sim.outlier.astype(int)]), delimiter=",", fmt=[fmt, fmt, fmt, "%d"])
    if args.truth:
        sim.truth.save(args.truth)
    _say(args, f"wrote {len(sim.raw)} readings to {args.output}" + (f" and the truth to {args.truth}" if args.truth else ""))
    return 0


def _hand(args: argparse.Namespace) -> int:
    """``--hand`` (and ``--change``): a device turned by hand (:func:`spherecal.simulate_hand.simulate_hand`)."""
    from ..simulate_hand import simulate_hand, with_change

    if not args.hand:
        raise InputError("--change: a change happens along a recording in time; give --hand as well")
    for name, (flag, default) in _CLOUD_OPTIONS.items():
        if name in ("coverage", "outliers", "tilt", "band_angle") and getattr(args, name) != default:
            raise InputError(f"{flag}: not an option of --hand (the trajectory covers --cap-angle around +Z)")
    cap = args.cap_angle if args.cap_angle != 60.0 else 180.0  # --hand covers the whole sphere unless told
    rec = simulate_hand(3000 if args.n is None else args.n, field=args.field,
                        offset=common.floats(args.offset, 3, "offset"), scale=common.floats(args.scale, 3, "scale"),
                        cross=common.floats(args.cross, 3, "cross"),
                        misalignment=common.floats(args.misalignment, 3, "misalignment"), noise=args.noise,
                        cap_angle=cap, counts_per_unit=args.counts_per_unit, seed=args.seed)
    if args.change:
        kind, _, size = args.change.partition(":")
        if kind not in CHANGES:
            raise InputError(f"--change: expected one of {', '.join(CHANGES)}, found {kind!r}")
        try:
            value = float(size) if size else 0.1
        except ValueError:
            raise InputError(f"--change: expected KIND:SIZE with a number, found {args.change!r}") from None
        if not np.isfinite(value) or (kind == "clip" and not 0 < value < 1):
            raise InputError(f"--change: expected a finite size{' between 0 and 1 for clip' if kind == 'clip' else ''}, "
                             f"found {args.change!r}")
        rec = with_change(rec, kind, value, seed=args.seed)
    if not np.all(np.isfinite(rec.raw)):
        raise InputError("simulate: the options give readings that are not finite numbers; use smaller values")
    fmt = "%d" if args.counts_per_unit else "%.9g"
    with common.output(args.output) as out:
        out.write("t_s,x,y,z\n")
        np.savetxt(out, np.column_stack([rec.time, rec.raw]), delimiter=",", fmt=["%.3f", fmt, fmt, fmt])
    if args.truth:
        rec.truth.save(args.truth)
    _say(args, f"wrote {len(rec.raw)} readings at {rec.settings['fs']:g} Hz to {args.output}"
         + (f" (the sensor changes: {args.change})" if args.change else "")
         + (f" and the truth to {args.truth}" if args.truth else ""))
    return 0


# options that shape a single-sensor cloud, not the board log (its preset fixes them)
_CLOUD_OPTIONS = {"n": ("-n", None), "coverage": ("--coverage", "full"), "field": ("--field", 1.0),
                  "offset": ("--offset", "0,0,0"), "scale": ("--scale", "1,1,1"), "cross": ("--cross", "0,0,0"),
                  "misalignment": ("--misalignment", "0,0,0"), "noise": ("--noise", 0.005),
                  "counts_per_unit": ("--counts-per-unit", None), "outliers": ("--outliers", 0.0),
                  "cap_angle": ("--cap-angle", 60.0), "band_angle": ("--band-angle", 30.0), "tilt": ("--tilt", 25.0)}


def run_board(args: argparse.Namespace) -> int:
    """Write the combined log of ``--preset board`` (and its truth).

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments of ``simulate`` with ``preset == "board"``.

    Returns
    -------
    int
        The exit code, 0.

    Raises
    ------
    InputError
        An option of the single-sensor cloud given with the board preset (exit 2).
    """
    from ..output import strict_json
    from ..simulate import simulate_board

    given = [flag for key, (flag, default) in _CLOUD_OPTIONS.items() if getattr(args, key) != default]
    if given:
        raise InputError(f"{', '.join(given)}: not an option of --preset board (it takes --poses, --inclination and "
                         "--seed); drop it, or simulate a single-sensor cloud without the preset")
    over = {}
    if args.poses is not None:
        if not 6 <= args.poses <= 2000:
            raise InputError(f"--poses: expected 6 to 2000 poses for a board log (each about 2 s of readings), "
                             f"found {args.poses}")
        over["n_poses"] = args.poses
    if args.inclination is not None:
        over["inclination"] = args.inclination
    sim = simulate_board(seed=args.seed, **over)
    s = sim.settings
    with common.output(args.output) as out:
        out.write(f"Initialization time,{sim.init_time:g}\n")
        out.write("t,ax,ay,az,gx,gy,gz,mx,my,mz\n")
        np.savetxt(out, sim.table(), delimiter=",", fmt=["%.2f"] + ["%d"] * 3 + ["%.5f"] * 3 + ["%.2f"] * 3)
    if args.truth:
        with common.output(args.truth, "--truth") as out:
            out.write(strict_json(sim.truth_dict(), indent=2) + "\n")
    _say(args, f"wrote {len(sim.t)} readings ({s['n_poses']} still poses after {sim.init_time:g} s still, "
          f"{sim.fs:g} Hz) to {args.output}" + (f" and the truth to {args.truth}" if args.truth else ""))
    _say(args, f"  accelerometer counts ({s['lsb_per_g']:g} LSB/g), gyroscope rad/s (bias {s['gyro_bias']}), magnetometer uT "
          f"({s['field_uT']:g} uT at {s['inclination']:g} deg inclination, rotated {s['misalignment']} deg roll, pitch, "
          "yaw from the accelerometer)")
    return 0


def _vehicle(args: argparse.Namespace) -> int:
    """``--vehicle``: a magnetometer and gyroscope log (:func:`spherecal.simulate.simulate_vehicle`)."""
    from ..simulate import simulate_vehicle

    if args.preset is not None:
        raise InputError(f"--preset {args.preset}: not an option of --vehicle (a vehicle's log has its own sensors); "
                         "drop one of them")
    given = [flag for key, (flag, default) in _CLOUD_OPTIONS.items()
             if key != "n" and getattr(args, key) != default]
    given += [flag for flag, value in (("--poses", args.poses), ("--inclination", args.inclination)) if value is not None]
    if given:
        raise InputError(f"{', '.join(given)}: not an option of --vehicle (it takes -n seconds and --seed); drop it, "
                         "or simulate a cloud without --vehicle")
    seconds = 120.0 if args.n is None else float(args.n)
    sim = simulate_vehicle(args.vehicle, seconds=seconds, seed=args.seed)
    with common.output(args.output) as out:
        out.write("t_s,mx,my,mz,gx,gy,gz\n")
        np.savetxt(out, np.column_stack([sim.time, sim.raw, sim.gyro]), delimiter=",", fmt="%.9g")
    if args.truth:
        meta = {"gyro_bias": sim.gyro_bias.tolist(), "mag_to_gyro": sim.mag_to_gyro.tolist(),
                "simulation": sim.settings}
        sim.truth.replace(metadata=meta, gyro_bias=sim.gyro_bias, mag_to_gyro=sim.mag_to_gyro).save(args.truth)
    _say(args, f"wrote {len(sim.raw)} readings ({seconds:g} s of {args.vehicle}) to {args.output}"
          + (f" and the truth to {args.truth}" if args.truth else ""))
    return 0


def _say(args: argparse.Namespace, message: str) -> None:
    """What was written: on standard output, or on standard error when the readings go there
    (``-o /dev/stdout``, a pipe), so that the CSV stays a CSV."""
    from ..output import is_device

    print(message, file=sys.stderr if is_device(args.output) else sys.stdout)
