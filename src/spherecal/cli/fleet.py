"""``spherecal fleet``: calibrate every device of a folder, glob or Parquet dataset on Dask; write the
results table, the fleet QA beside it, and optionally an HTML report (:mod:`spherecal.fleet`).
"""

from __future__ import annotations

import argparse
import os
import sys

from .. import io
from . import options
from .common import Subparsers, positive, whole


def add_parser(subparsers: Subparsers) -> argparse.ArgumentParser:
    """Add ``fleet`` to the subcommands.

    Parameters
    ----------
    subparsers : Subparsers
        What :meth:`argparse.ArgumentParser.add_subparsers` returned.

    Returns
    -------
    argparse.ArgumentParser
        The command's parser (its ``run`` default is :func:`run`).
    """
    p = subparsers.add_parser(
        "fleet", conflict_handler="resolve", help="calibrate many devices on Dask: a results table and fleet QA",
        description="Calibrate every device of a folder or glob of recordings, or of a Parquet dataset, on a Dask "
                    "cluster (local by default): one row per device and session, the fleet QA beside the table.")
    p.add_argument("input", help="folder or glob of recordings (one device per file), or a Parquet dataset / fsspec URL "
                                 "with --device-column")
    p.add_argument("-o", "--output", required=True, help="results table (.parquet, .csv or .jsonl)")
    g = p.add_argument_group("devices")
    g.add_argument("--device-pattern", help="regular expression with named groups device (and session) searched in "
                                            "each file's path, e.g. '(?P<device>[^/]+)/(?P<session>[^/]+)\\.csv$'")
    g.add_argument("--device-column", help="the dataset's device column (INPUT is then a Parquet dataset)")
    g.add_argument("--session-column", help="the dataset's session column")
    g.add_argument("--settings", dest="settings_table",
                   help="CSV of per-device settings: device[,session] and any of field, location, date, axes, units, "
                        "sensor, columns, model...")
    e = p.add_argument_group("cluster")
    e.add_argument("--scheduler", help="tcp://HOST:PORT of a running Dask scheduler, or the file it wrote with "
                                       "--scheduler-file (default: DASK_SCHEDULER_ADDRESS, else a local cluster)")
    e.add_argument("--workers", type=whole(1), help="worker processes of the local cluster (default: the CPU count)")
    e.add_argument("--batch", type=whole(1), help="devices per task (default: automatic)")
    q = p.add_argument_group("table and QA")
    q.add_argument("--resume", action="store_true", help="keep the rows of -o whose input hash and settings are unchanged")
    q.add_argument("--previous", help="table of a previous run: drift of every device since")
    q.add_argument("--report", help="write an HTML summary of the fleet (needs matplotlib)")
    q.add_argument("--threshold", type=positive(), default=3.5,
                   help="robust z-score above which a parameter is an outlier of the fleet (default 3.5)")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no summary")
    options.add_input_options(p)
    options.add_fit_options(p)
    # --format is the table's (as for the other outputs); the recordings' format is --input-format
    p.add_argument("--format", dest="table_format", choices=("parquet", "csv", "jsonl"),
                   help="table format (default: from the extension of -o, else parquet)")
    p.add_argument("--input-format", dest="format", choices=io.FORMATS,
                   help="format of the recordings (default: found from each file's content)")
    p.set_defaults(run=run)
    return p


def settings_of(args: argparse.Namespace) -> dict:
    """The fit settings of the parsed options (:data:`spherecal.fleet.recording.DEFAULTS`).

    Parameters
    ----------
    args : argparse.Namespace

    Returns
    -------
    dict
    """
    from ..fleet.recording import DEFAULTS

    return {k: getattr(args, k) for k in DEFAULTS}


def run(args: argparse.Namespace) -> int:
    """Run the fleet, write the table and the QA, print the summary.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments of ``fleet``.

    Returns
    -------
    int
        0 when the job ran (bad devices are rows of the table, never a failed job).

    Raises
    ------
    InputError
        Bad input, option or output (exit 2).
    """
    from .. import fleet
    from ..fleet.qa import summary_text

    show = not args.quiet
    bar = show and sys.stderr.isatty()

    def started(client):
        if show:
            link = fleet.engine.dashboard_link(client)
            n = len(client.scheduler_info().get("workers", {}))
            where = (("joined the Dask scheduler " if args.scheduler or os.environ.get("DASK_SCHEDULER_ADDRESS")
                      else "a local Dask cluster, scheduler ") + str(client.scheduler.address)
                     + f" ({n} worker{'s' if n != 1 else ''})")
            print(f"spherecal fleet: {where}" + (f", dashboard {link}" if link else ""), file=sys.stderr)

    result = fleet.run(args.input, args.output, format=args.table_format, settings=settings_of(args),
                       settings_table=args.settings_table, device_pattern=args.device_pattern,
                       device_column=args.device_column, session_column=args.session_column, workers=args.workers,
                       scheduler=args.scheduler, batch=args.batch, resume=args.resume, previous=args.previous,
                       report=args.report, threshold=args.threshold, progress=bar, on_start=started)
    if show:
        for n in result.notes:
            print(f"note: {n}", file=sys.stderr)
        rate = result.fitted / result.seconds if result.seconds > 0 else float("nan")
        print(f"{len(result.rows)} unit(s): {result.fitted} fitted on {result.workers} worker(s) in "
              f"{result.seconds:.1f} s ({rate:.1f} per s), {result.resumed} kept from the table")
        print(summary_text(result.qa))
        print("wrote " + ", ".join(os.fspath(p) for p in result.outputs))
    return 0
