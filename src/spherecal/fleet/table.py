"""The results table of a fleet run: one row per device and session, its columns, and the Parquet,
CSV and JSON-lines files it is written to and read back from (``--resume``, ``--previous``).

Columns (:data:`COLUMNS`; a figure the fit did not give is null):

* identity: ``device``, ``session``, ``sensor``;
* outcome: ``status`` (``ok``, ``refused``: the readings cannot support a calibration, ``error``: the
  input or the settings are wrong, or the worker failed), ``message`` (why, and what to do),
  ``reasons`` (list: the refusal rules that held, e.g. ``changed``), ``changes`` (list: each change of the
  calibration found along the recording, in words; empty on a stationary one);
* calibration (``calibrated = matrix @ (raw - offset)``): ``offset_x`` ... ``offset_z``,
  ``matrix_00`` ... ``matrix_22`` (row, column), ``field``, ``units``, ``calibrated_units``, ``model``,
  ``method``;
* quality: ``residual_percent``, ``residual_cv_percent``, ``coverage_percent``,
  ``predicted_norm_error_percent``, ``predicted_norm_error_max_percent``,
  ``predicted_direction_error_deg``, ``predicted_heading_error_deg``, the standard deviations
  ``offset_std_x`` ... ``offset_std_z`` and ``matrix_std_00`` ... ``matrix_std_22``, ``warnings`` (list),
  ``n_readings``, ``n_outliers``;
* provenance: ``input`` (path or dataset URL), ``input_sha256`` (of the file; of the device's
  readings, x y z and time as float64, for a dataset), ``settings`` (JSON of the settings that differ
  from the defaults), ``spherecal_version``, ``seconds`` (fit time on the worker), ``finished_at``
  (UTC, ISO 8601), ``worker``;
* fleet QA: ``qa_flags`` (list; see :mod:`spherecal.fleet.qa`).

In CSV the lists are JSON text; in every format a missing number is empty / null, never ``nan``.
"""

from __future__ import annotations

import csv
import io as _io
import json
import math
from pathlib import Path
from typing import Iterable

from ..errors import InputError

OFFSET = ["offset_x", "offset_y", "offset_z"]
MATRIX = [f"matrix_{i}{j}" for i in range(3) for j in range(3)]
STD = [f"offset_std_{a}" for a in "xyz"] + [f"matrix_std_{i}{j}" for i in range(3) for j in range(3)]
QUALITY = ["residual_percent", "residual_cv_percent", "coverage_percent", "predicted_norm_error_percent",
           "predicted_norm_error_max_percent", "predicted_direction_error_deg", "predicted_heading_error_deg"]
# column -> pyarrow type name ("string", "float64", "int64", "list")
COLUMNS = {"device": "string", "session": "string", "sensor": "string", "status": "string", "message": "string",
           "reasons": "list", "changes": "list",
           **{c: "float64" for c in OFFSET + MATRIX}, "field": "float64", "units": "string",
           "calibrated_units": "string", "model": "string", "method": "string",
           **{c: "float64" for c in QUALITY + STD}, "warnings": "list", "n_readings": "int64", "n_outliers": "int64",
           "input": "string", "input_sha256": "string", "settings": "string", "spherecal_version": "string",
           "seconds": "float64", "finished_at": "string", "worker": "string", "qa_flags": "list"}
FORMATS = ("parquet", "csv", "jsonl")
STATUSES = ("ok", "refused", "error")


def format_for(path: str, given: str | None = None) -> str:
    """The table format of an output path: ``given``, else from the extension (default parquet).

    Parameters
    ----------
    path : str
    given : {"parquet", "csv", "jsonl"}, optional

    Returns
    -------
    str

    Examples
    --------
    >>> format_for("out.jsonl")
    'jsonl'
    """
    if given:
        return given
    ext = Path(str(path)).suffix.lower()
    return {".csv": "csv", ".jsonl": "jsonl", ".json": "jsonl", ".ndjson": "jsonl"}.get(ext, "parquet")


def _clean(row: dict) -> dict:
    out = {}
    for c, kind in COLUMNS.items():
        v = row.get(c)
        if kind == "float64":
            v = None if v is None or not math.isfinite(float(v)) else float(v)
        elif kind == "int64":
            v = None if v is None else int(v)
        elif kind == "list":
            v = [str(x) for x in (v or [])]
        else:
            v = None if v is None else str(v)
        out[c] = v
    return out


def encode(rows: Iterable[dict], fmt: str) -> bytes:
    """The table's bytes in one format.

    Parameters
    ----------
    rows : iterable of dict
        Rows with the keys of :data:`COLUMNS` (missing keys are null).
    fmt : {"parquet", "csv", "jsonl"}

    Returns
    -------
    bytes
    """
    rows = [_clean(r) for r in rows]
    if fmt == "parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        types = {"string": pa.string(), "float64": pa.float64(), "int64": pa.int64(), "list": pa.list_(pa.string())}
        schema = pa.schema([(c, types[k]) for c, k in COLUMNS.items()])
        table = pa.Table.from_pylist(rows, schema=schema)
        buf = pa.BufferOutputStream()
        pq.write_table(table, buf)
        return buf.getvalue().to_pybytes()
    if fmt == "csv":
        s = _io.StringIO()
        w = csv.DictWriter(s, fieldnames=list(COLUMNS), lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({c: (json.dumps(v) if COLUMNS[c] == "list" else "" if v is None else
                            repr(v) if isinstance(v, float) else v) for c, v in r.items()})
        return s.getvalue().encode()
    if fmt == "jsonl":
        return "".join(json.dumps(r, allow_nan=False) + "\n" for r in rows).encode()
    raise InputError(f"--format: expected one of {', '.join(FORMATS)}, found {fmt!r}")


def read_table(path: str, fmt: str | None = None, what: str = "--resume") -> list[dict]:
    """Read a results table back (any format :func:`encode` writes).

    Parameters
    ----------
    path : str
    fmt : str, optional
        Default: from the extension.
    what : str
        The option the table came from, for the messages.

    Returns
    -------
    list of dict
        The rows, columns as in :data:`COLUMNS`.

    Raises
    ------
    InputError
        Not readable, or not a table of ``spherecal fleet`` (no device / status columns).
    """
    fmt = format_for(path, fmt)
    try:
        if fmt == "parquet":
            import pyarrow.parquet as pq

            rows = pq.read_table(path).to_pylist()
        elif fmt == "csv":
            with open(path, newline="", encoding="utf-8") as fh:
                rows = []
                for r in csv.DictReader(fh):
                    d = {}
                    for c, v in r.items():
                        kind = COLUMNS.get(c, "string")
                        d[c] = (json.loads(v) if v else []) if kind == "list" else (
                            None if v == "" else float(v) if kind == "float64" else int(v) if kind == "int64" else v)
                    rows.append(d)
        else:
            with open(path, encoding="utf-8") as fh:
                rows = [json.loads(line) for line in fh if line.strip()]
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"{what}: cannot read {path} as a {fmt} table of spherecal fleet "
                         f"({type(exc).__name__}: {exc})") from None
    if rows and not {"device", "status", "input_sha256"} <= set(rows[0]):
        raise InputError(f"{what}: {path} is not a table of spherecal fleet (no device, status and input_sha256 "
                         "columns)")
    for r in rows:
        r["session"] = r.get("session") or ""
    return rows
