"""Fleets and production lines: one calibration per device (and session) on Dask, a results table
with provenance, and checks across the fleet.

>>> from spherecal import fleet
>>> result = fleet.run("recordings/", "calibrations.parquet", workers=2)   # doctest: +SKIP
>>> result.qa["flags"]                                                      # doctest: +SKIP

The job is an independent fit per unit: each is read *on a worker* and fitted by
:func:`spherecal.fleet.recording.fit_file`, the very fit ``spherecal fit`` runs, so a row equals
``spherecal fit`` on the same file. The modules state their rules once: what a unit is and where it
comes from (:mod:`~spherecal.fleet.inputs`), the cluster and the batches
(:mod:`~spherecal.fleet.engine`), the outcome of a unit (:mod:`~spherecal.fleet.tasks`), the
columns (:mod:`~spherecal.fleet.table`) and the fleet QA with its equations
(:mod:`~spherecal.fleet.qa`). Dask, pyarrow and fsspec are optional (``pip install
'spherecal[fleet]'``) and imported only when a run needs them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

__all__ = ["run", "FleetResult", "qa_paths"]

if TYPE_CHECKING:
    from .job import FleetResult, qa_paths, run


def __getattr__(name: str):
    # the job (its engine, inputs, tasks, QA and table modules) is imported when first asked for:
    # ``spherecal fit`` imports :mod:`spherecal.fleet.recording` (the fit it shares with the fleet), and
    # with it this package, on every run
    if name in __all__:
        from . import job

        return getattr(job, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
