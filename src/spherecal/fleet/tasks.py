"""What a Dask worker runs: read a batch of units (on the worker: the client never holds the
readings), fit each with :func:`spherecal.fleet.recording.fit_file` (the fit of ``spherecal fit``),
and return one row each. One bad unit is a row with its error, never the end of the batch.

Outcome rule: :class:`~spherecal.errors.InsufficientDataError` is ``refused`` (the readings
cannot support a calibration: the message says what to record instead);
:class:`~spherecal.errors.InputError`, an unreadable file, a memory error or any other exception is
``error`` (an exception that is not one of spherecal's is marked ``internal error``: a bug to
report). A unit whose input hash and settings equal those of the row already in the table (``known``)
is not fitted again: its row says ``resumed``.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import os
import socket
import time
import warnings
from typing import Any

import numpy as np

from ..calibration import Calibration
from ..errors import InputError, InsufficientDataError
from ..io import Recording
from ..version import __version__
from .inputs import Unit, dataset_columns, open_dataset
from .recording import DEFAULTS, fit_file, fit_readings, settings


def calibration_row(cal: Calibration) -> dict:
    """The table columns of a calibration (:mod:`spherecal.fleet.table`).

    Parameters
    ----------
    cal : Calibration

    Returns
    -------
    dict
    """
    row = {"sensor": cal.sensor, "field": float(cal.field), "units": cal.units, "calibrated_units": cal.calibrated_units,
           "model": cal.model, "method": cal.method}
    row.update({f"offset_{a}": float(v) for a, v in zip("xyz", cal.offset)})
    row.update({f"matrix_{i}{j}": float(cal.matrix[i, j]) for i in range(3) for j in range(3)})
    q = cal.quality
    if q is not None:
        row.update(residual_percent=q.residual_rms_percent, residual_cv_percent=q.residual_rms_cv_percent,
                   coverage_percent=q.coverage_percent, predicted_norm_error_percent=q.predicted_norm_error_percent,
                   predicted_norm_error_max_percent=q.predicted_norm_error_max_percent,
                   predicted_direction_error_deg=q.predicted_direction_error_deg,
                   predicted_heading_error_deg=q.predicted_heading_error_deg, warnings=list(q.warnings),
                   n_readings=q.n_samples, n_outliers=q.n_outliers)
        if q.offset_std and len(q.offset_std) == 3:
            row.update({f"offset_std_{a}": float(v) for a, v in zip("xyz", q.offset_std)})
        if q.matrix_std and len(q.matrix_std) == 3:
            row.update({f"matrix_std_{i}{j}": float(q.matrix_std[i][j]) for i in range(3) for j in range(3)})
    return row


def settings_text(values: dict) -> str:
    """JSON of the settings that differ from :data:`~spherecal.fleet.recording.DEFAULTS` (keys sorted).

    Parameters
    ----------
    values : dict

    Returns
    -------
    str
    """
    return json.dumps({k: v for k, v in sorted(values.items()) if DEFAULTS.get(k) != v}, sort_keys=True)


def read_dataset_unit(unit: Unit, s: Any, device_column: str, session_column: str | None) -> tuple[Recording, str]:
    """One unit's readings of a Parquet dataset, and their SHA-256.

    Parameters
    ----------
    unit : Unit
        With its files and filter values.
    s : object
        Settings (``columns``, ``sensor``, ``axes``).
    device_column, session_column : str

    Returns
    -------
    tuple
        ``(Recording, sha256 of the x, y, z and time readings as float64)``.

    Raises
    ------
    InputError
        The columns cannot be found, or the files cannot be read.
    """
    import pyarrow.dataset as pds

    from .. import axes as axes_mod

    ds, _, _ = open_dataset(unit.input, list(unit.files))
    cols, tcol = dataset_columns(ds.schema.names, s, (device_column, session_column))
    dev, sess = unit.filter
    filt = pds.field(device_column) == dev
    if session_column:
        filt = filt & (pds.field(session_column).is_null() if sess is None else pds.field(session_column) == sess)
    try:
        t = ds.to_table(columns=cols + ([tcol] if tcol else []), filter=filt)
        xyz = np.column_stack([t.column(c).to_numpy().astype(float) for c in cols]) if t.num_rows else np.zeros((0, 3))
        tm = t.column(tcol).to_numpy().astype(float) if tcol else None
    except (OSError, ValueError, TypeError) as exc:
        raise InputError(f"{unit.input}: cannot read device {unit.device!r} ({type(exc).__name__}: {exc})") from None
    h = hashlib.sha256(np.ascontiguousarray(xyz, dtype="<f8").tobytes())
    if tm is not None:
        h.update(np.ascontiguousarray(tm, dtype="<f8").tobytes())
    where = f"{unit.input} [{device_column}={unit.device}" + (f", {session_column}={unit.session}]" if session_column else "]")
    rec = Recording(xyz, tm, where, "parquet", cols, {"_time_column": tcol} if tcol else {})
    if s.axes:
        rec.xyz = axes_mod.remap(rec.xyz, s.axes)
        rec.axes = axes_mod.canonical(s.axes)
    return rec, h.hexdigest()


def file_sha256(path: str) -> str:
    """The SHA-256 of a recording (:func:`spherecal.io.sha256`), an unreadable one as an InputError."""
    from .. import io

    try:
        return io.sha256(path)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from None


def fit_unit(unit: Unit, base: dict, known: tuple | None = None, device_column: str | None = None,
             session_column: str | None = None) -> dict:
    """Read and fit one unit on this worker; its row of the table.

    Parameters
    ----------
    unit : Unit
    base : dict
        The run's settings (the unit's overrides are applied over them).
    known : tuple, optional
        ``(input_sha256, settings)`` of the unit's row already in the table (``--resume``).
    device_column, session_column : str, optional
        For a dataset unit.

    Returns
    -------
    dict
        The row (:mod:`spherecal.fleet.table`); ``{"resumed": True, ...}`` when ``known`` matches.
    """
    t0 = time.perf_counter()
    values = {**base, **unit.overrides}
    row = {"device": unit.device, "session": unit.session, "input": unit.input, "spherecal_version": __version__,
           "settings": settings_text(values), "worker": f"{socket.gethostname()}:{os.getpid()}",
           "sensor": values.get("sensor")}
    caught: list = []
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            s = settings(values)
            if unit.files:
                rec, row["input_sha256"] = read_dataset_unit(unit, s, device_column, session_column)
            else:
                row["input_sha256"] = file_sha256(unit.input)
            if known is not None and tuple(known) == (row["input_sha256"], row["settings"]):
                return {**row, "resumed": True}
            if unit.files:
                row["n_readings"] = len(rec.xyz)
                source = {"path": unit.input, "name": rec.path, "format": "parquet", "columns": list(rec.columns),
                          "sha256": row["input_sha256"], "rows": int(len(rec.xyz))}
                cal = fit_readings(rec, s, source=source)
            else:
                cal = fit_file(unit.input, s)
        row.update(calibration_row(cal), status="ok", message="", reasons=[],
                   changes=[c.describe() for c in (cal.quality.changes if cal.quality is not None else ())])
    except InsufficientDataError as exc:
        row.update(status="refused", message=str(exc), reasons=list(exc.reasons),
                   changes=[c.describe() for c in exc.changes])
    except InputError as exc:
        row.update(status="error", message=str(exc))
    except MemoryError:
        row.update(status="error", message="out of memory on the worker: give the workers more memory, or fit this "
                                           "device with --stream")
    except OSError as exc:
        row.update(status="error", message=f"cannot read {unit.input}: {exc.strerror or exc}")
    except Exception as exc:  # a bug: the row says so, the job goes on
        row.update(status="error", message=f"internal error: {type(exc).__name__}: {exc}; this is a bug in spherecal: "
                                           "please report it")
    extra = [str(w.message) for w in caught if str(w.message) not in (row.get("warnings") or [])]
    if extra:
        row["warnings"] = list(row.get("warnings") or []) + extra
    row["seconds"] = time.perf_counter() - t0
    row["finished_at"] = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    return row


def fit_batch(units: list, base: dict, known: dict, device_column: str | None = None,
              session_column: str | None = None) -> list[dict]:
    """Fit a batch of units on this worker, one after the other (memory: one unit at a time).

    Parameters
    ----------
    units : list of Unit
    base : dict
        The run's settings.
    known : dict
        ``{(device, session): (input_sha256, settings)}`` of the rows already in the table.
    device_column, session_column : str, optional
        For a dataset.

    Returns
    -------
    list of dict
        One row per unit, in order.
    """
    return [fit_unit(u, base, known.get(u.key), device_column, session_column) for u in units]
