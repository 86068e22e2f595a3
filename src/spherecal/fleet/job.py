"""One fleet run from start to end: find the units, fit them on the cluster, keep the rows already
in the table (``resume``), check the fleet, write the table, the QA and the report.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from ..errors import InputError
from ..output import atomic_write, check_target, strict_json
from . import engine, inputs, qa as qa_mod, table
from .recording import DEFAULTS, settings as make_settings
from .tasks import fit_batch, settings_text

DISCOVERY_FILES_PER_TASK = 16


@dataclass
class FleetResult:
    """What a fleet run made.

    Attributes
    ----------
    rows : list of dict
        The results table (:mod:`spherecal.fleet.table`), sorted by device and session.
    qa : dict
        The fleet QA (:func:`spherecal.fleet.qa.fleet_qa`).
    outputs : list of str
        The files written (table, QA JSON, QA CSV, report).
    notes : list of str
        What the run chose or left out.
    fitted, resumed : int
        Units fitted in this run, and units kept from the table (``resume``).
    seconds : float
        Wall time of the fitting (submission to the last row).
    workers : int
        Workers of the cluster.
    dashboard : str or None
        The dashboard's address, when one runs.
    """

    rows: list
    qa: dict
    outputs: list = field(default_factory=list)
    notes: list = field(default_factory=list)
    fitted: int = 0
    resumed: int = 0
    seconds: float = 0.0
    workers: int = 0
    dashboard: str | None = None


def qa_paths(output: str) -> tuple[str, str]:
    """The QA files beside a table: ``NAME.qa.json`` and ``NAME.qa.csv``.

    Parameters
    ----------
    output : str

    Returns
    -------
    tuple of str

    Examples
    --------
    >>> qa_paths("out/calibrations.parquet")
    ('out/calibrations.qa.json', 'out/calibrations.qa.csv')
    """
    p = Path(output)
    stem = p.with_suffix("") if p.suffix else p
    return f"{stem}.qa.json", f"{stem}.qa.csv"


def _failed_rows(batch: list, exc: BaseException) -> list:
    name = type(exc).__name__
    why = ("its worker died every time it ran (out of memory, or killed): give the workers more memory or fit "
           "these devices alone" if name == "KilledWorker" else f"{name}: {exc}")
    return [{"device": u.device, "session": u.session, "input": u.input, "status": "error",
             "message": f"the batch failed on the cluster: {why}"} for u in batch]


def _plan(input, device_pattern, device_column, session_column, notes):
    """The units of a folder or glob, or the files and devices of a dataset (before any cluster)."""
    if device_column is None:
        if session_column is not None:
            raise InputError("--session-column: it needs --device-column (a Parquet dataset); for files use "
                             "--device-pattern with a (?P<session>...) group")
        units, more = inputs.file_units(input, device_pattern)
        notes += more
        return units, None, None
    if device_pattern:
        raise InputError("--device-pattern: it is for a folder of recordings; a dataset takes --device-column")
    files, keys = inputs.dataset_files(input, device_column, session_column)
    return None, files, keys


def _dataset_units(client, input, files, keys, device_column, session_column, notes=None):
    """The units of a dataset; when the devices are not partition keys, read from the files on the workers."""
    if keys is None:
        chunks = [files[i:i + DISCOVERY_FILES_PER_TASK] for i in range(0, len(files), DISCOVERY_FILES_PER_TASK)]
        futures = client.map(inputs.devices_in_files, [input] * len(chunks), chunks, [device_column] * len(chunks),
                             [session_column] * len(chunks), pure=False, retries=2)
        keys = {}
        try:
            for part in client.gather(futures):
                keys.update(part)
        except InputError:
            raise
        except Exception as exc:
            raise InputError(f"INPUT: cannot read the device column of {input} ({type(exc).__name__}: {exc})") from None
    units = inputs.dataset_units(input, keys)
    unowned = inputs.unowned_files(keys)
    if unowned and notes is not None:
        notes.append(f"--device-column: {len(unowned)} file(s) of {input} hold rows whose {device_column} is empty "
                     f"(null, NaN or blank; e.g. {unowned[0]}): no device owns them, so they were left out")
    if not units:
        raise InputError(f"--device-column: {input} has no rows with a device id in {device_column}, so no devices")
    return units


def run(input: str, output: str | None = None, *, format: str | None = None, settings: Mapping[str, Any] | None = None,
        settings_table: str | Mapping | None = None, device_pattern: str | None = None, device_column: str | None = None,
        session_column: str | None = None, workers: int | None = None, scheduler: str | None = None,
        client: Any = None, batch: int | None = None, resume: bool = False, previous: str | None = None,
        report: str | None = None, threshold: float = qa_mod.THRESHOLD, progress: bool = False,
        on_batch: Callable[[int, int], None] | None = None, on_start: Callable[[Any], None] | None = None) -> FleetResult:
    """Calibrate every device of a fleet on Dask: one fit per device (and session), a table, the fleet QA.

    Each device is fitted by :func:`spherecal.fleet.recording.fit_file`, the fit of ``spherecal fit``
    (its row equals ``spherecal fit`` on the same file). The rules: inputs
    :mod:`spherecal.fleet.inputs`, cluster and batches :mod:`spherecal.fleet.engine`, outcomes
    :mod:`spherecal.fleet.tasks`, columns :mod:`spherecal.fleet.table`, QA :mod:`spherecal.fleet.qa`.

    Parameters
    ----------
    input : str
        A folder or glob of recordings (one device per file), or with ``device_column`` a Parquet
        dataset (file, folder or fsspec URL, hive-partitioned or not).
    output : str, optional
        The table to write (Parquet, or ``format``); the QA files are written beside it
        (:func:`qa_paths`). None: nothing is written.
    format : {"parquet", "csv", "jsonl"}, optional
        The table's format (default: from the extension of ``output``).
    settings : mapping, optional
        Settings of every fit (keys of :data:`spherecal.fleet.recording.DEFAULTS`: ``field``,
        ``model``, ``sensor``, ``units``, ``location``, ``axes``, ``columns`` ...).
    settings_table : str or mapping, optional
        Per-device settings: a CSV path (:func:`spherecal.fleet.inputs.read_settings_table`) or its
        parsed form ``{(device, session or None): {setting: value}}``.
    device_pattern : str, optional
        Regular expression with named groups ``device`` (and ``session``) searched in each file's path.
    device_column, session_column : str, optional
        The dataset's device and session columns.
    workers : int, optional
        Worker processes of the local cluster (default: the CPU count).
    scheduler : str, optional
        Address of a running scheduler (default: ``DASK_SCHEDULER_ADDRESS``, else a local cluster).
    client : dask.distributed.Client, optional
        A client to use instead (left open).
    batch : int, optional
        Units per task (default: :func:`spherecal.fleet.engine.batch_size`).
    resume : bool
        Keep the rows of ``output`` whose input hash and settings are unchanged (``ok`` and
        ``refused`` rows; ``error`` rows are fitted again).
    previous : str, optional
        The table of a previous run: drift of every device since (QA).
    report : str, optional
        Write an HTML summary (histograms of the parameters, the flagged units marked; needs
        matplotlib).
    threshold : float
        Robust z-score above which a parameter is an outlier of the fleet (default 3.5).
    progress : bool
        Dask's progress bar on standard error.
    on_batch : callable, optional
        ``on_batch(done, total)`` after each batch.
    on_start : callable, optional
        ``on_start(client)`` once connected (the command line prints the dashboard's address).

    Returns
    -------
    FleetResult

    Raises
    ------
    InputError
        Bad input, settings or output; no Dask (``pip install 'spherecal[fleet]'``). A bad device
        is a row, never an exception.
    """
    base = dict(settings or {})
    make_settings(base)  # unknown names fail here, before any work
    fmt = table.format_for(output, format) if output else (format or "parquet")
    if fmt not in table.FORMATS:
        raise InputError(f"--format: expected one of {', '.join(table.FORMATS)}, found {fmt!r}")
    if batch is not None and batch < 1:
        raise InputError(f"--batch: expected 1 or more units per task, found {batch}")
    if report is not None:
        try:
            import matplotlib  # noqa: F401  (checked before the work)
        except ImportError:
            raise InputError("--report: the fleet report draws with matplotlib: pip install 'spherecal[report]'") from None
    targets = [(output, "-o"), *((p, "-o") for p in (qa_paths(output) if output else ())), (report, "--report")]
    for path, what in targets:
        if path is not None:
            check_target(path, what=what, inputs=[input, previous] if previous else [input])
    if resume and output is None:
        raise InputError("--resume: it needs the table to resume (-o)")
    old_rows = table.read_table(output, fmt) if resume and output and Path(output).exists() else []
    prev_rows = table.read_table(previous, None, "--previous") if previous else None
    stable = isinstance(settings_table, Mapping)
    per_device = dict(settings_table) if stable else inputs.read_settings_table(settings_table) if settings_table else {}
    for over in per_device.values():
        make_settings({**base, **over})
    notes: list = []
    units, files, keys = _plan(input, device_pattern, device_column, session_column, notes)
    with engine.connect(scheduler, workers, client) as c:
        if on_start is not None:
            on_start(c)
        if units is None:
            units = _dataset_units(c, input, files, keys, device_column, session_column, notes)
        units, more = inputs.apply_settings(units, per_device)
        notes += more
        known = {(r["device"], r["session"]): (r.get("input_sha256"), r.get("settings")) for r in old_rows
                 if r.get("status") in ("ok", "refused")}
        nw = engine.n_workers(c)
        size = batch or engine.batch_size(len(units), nw)
        batches = [units[i:i + size] for i in range(0, len(units), size)]
        t0 = time.perf_counter()
        rows = engine.map_batches(c, fit_batch, batches, base, known, device_column, session_column,
                                  progress=progress, on_batch=on_batch, on_failure=_failed_rows)
        seconds = time.perf_counter() - t0
        dash = engine.dashboard_link(c)
    old = {(r["device"], r["session"]): r for r in old_rows}
    out, resumed = [], 0
    for r in rows:
        if r.pop("resumed", False):
            out.append(old[(r["device"], r["session"])])
            resumed += 1
        else:
            out.append(r)
    mine = {(r["device"], r["session"]) for r in out}
    kept = [r for k, r in old.items() if k not in mine]
    if kept:
        notes.append(f"{len(kept)} row(s) of the previous table are for units not in this input: kept as they were")
    out = sorted(out + kept, key=lambda r: (r["device"], r["session"]))
    qa = qa_mod.fleet_qa(out, prev_rows, threshold=threshold)
    qa["run"] = {"input": str(input), "units": len(units), "fitted": len(units) - resumed, "resumed": resumed,
                 "workers": nw, "batch": size, "seconds": seconds, "settings": json.loads(settings_text(base))}
    result = FleetResult(out, qa, [], notes, len(units) - resumed, resumed, seconds, nw, dash)
    if output:
        atomic_write(output, table.encode(out, fmt), what="-o")
        qj, qc = qa_paths(output)
        atomic_write(qj, strict_json(qa, indent=1) + "\n", what="-o")
        atomic_write(qc, flags_csv(qa), what="-o")
        result.outputs += [str(output), qj, qc]
    if report:
        from .report import build

        atomic_write(report, build(out, qa), what="--report")
        result.outputs.append(str(report))
    return result


def flags_csv(qa: dict) -> str:
    """The QA flags as CSV: device, session, kind, parameter, value, score, limit, text.

    Parameters
    ----------
    qa : dict

    Returns
    -------
    str
    """
    import csv
    import io as _io

    s = _io.StringIO()
    w = csv.writer(s, lineterminator="\n")
    cols = ["device", "session", "kind", "parameter", "value", "score", "limit", "text"]
    w.writerow(cols)
    for f in qa["flags"]:
        w.writerow(["" if f[c] is None else f[c] for c in cols])
    return s.getvalue()


__all__ = ["run", "FleetResult", "qa_paths", "flags_csv", "DEFAULTS"]
