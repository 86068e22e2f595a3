"""The Dask side of a fleet run: which cluster, how the units are batched, and how the results come
back.

Rules stated once here:

* **Cluster**: an existing one when an address is given (``scheduler``, else the environment's
  ``DASK_SCHEDULER_ADDRESS``); otherwise a :class:`dask.distributed.LocalCluster` of worker
  *processes* with one thread each (the fit is CPU-bound numpy holding the GIL), as many as
  ``workers`` or the machine's CPUs. A cluster the run started is closed when it ends. Its workers
  start without Dask's ``MALLOC_TRIM_THRESHOLD_=65536`` (``distributed.nanny.pre-spawn-environ``):
  setting the variable turns off glibc's dynamic mmap threshold, and the fit's many short-lived
  arrays then cost about 10 % more CPU (measured on this machine: 58-61 ms against 65-69 ms per fit
  of 1500 readings in one process, bench/fleet.py's cloud); the memory it would give back is small
  here (one device at a time). Dask's statistical profiler of the workers (a thread sampling the
  stacks every 10 ms, for the dashboard's profile page) is off for the same reason: 44-48 ms against
  50-53 ms of CPU per fit (``distributed.worker.profile.enabled``; a cluster of your own keeps its
  settings).
* **Batches**: the units are sent in batches of :func:`batch_size` (so the scheduler's cost, about
  a millisecond per task, is shared by many devices) that still give every worker
  :data:`BATCHES_PER_WORKER` batches or more (so the work balances and a lost worker costs little).
* **Failures**: every batch is submitted with ``retries=2`` (an exception outside the per-unit
  handling is retried); a worker that dies has its batches re-run elsewhere by the scheduler (up to
  ``distributed.scheduler.allowed-failures`` times); a batch that still fails becomes one ``error``
  row per unit with the reason, and the run goes on.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import sys
import time
import uuid
import warnings
from typing import Any, Callable

from ..errors import InputError

BATCHES_PER_WORKER = 8
MAX_BATCH = 200
WAIT_SECONDS = 30.0  # for a scheduler file to appear, and for a first worker to join


def batch_size(n_units: int, n_workers: int) -> int:
    """Units per task (module docstring).

    Parameters
    ----------
    n_units, n_workers : int

    Returns
    -------
    int
        Between 1 and :data:`MAX_BATCH`.

    Examples
    --------
    >>> batch_size(10000, 2), batch_size(20, 2)
    (200, 2)
    """
    return max(1, min(MAX_BATCH, math.ceil(n_units / (BATCHES_PER_WORKER * max(1, n_workers)))))


def need_dask():
    """Import dask.distributed, or say how to install it."""
    try:
        import distributed
    except ImportError:
        raise InputError("spherecal fleet runs on Dask: pip install 'spherecal[fleet]' (dask[distributed], pyarrow, "
                         "fsspec)") from None
    return distributed


@contextlib.contextmanager
def connect(scheduler: str | None = None, workers: int | None = None, client: Any = None, quiet: bool = True):
    """A dask.distributed client for the run (module docstring); the cluster it started is closed after.

    Parameters
    ----------
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a running scheduler, or the scheduler file it wrote (``dask scheduler
        --scheduler-file FILE``: waited for, up to 30 s; default: ``DASK_SCHEDULER_ADDRESS``, else a
        local cluster). A scheduler without workers is waited for until one joins (30 s).
    workers : int, optional
        Worker processes of the local cluster (default: the CPU count).
    client : dask.distributed.Client, optional
        A client the caller already holds: used as it is, left open.
    quiet : bool
        Silence the cluster's log lines.

    Yields
    ------
    dask.distributed.Client

    Raises
    ------
    InputError
        The scheduler cannot be reached, or ``workers`` is below 1.
    """
    if client is not None:
        yield client
        return
    distributed = need_dask()
    address = scheduler or os.environ.get("DASK_SCHEDULER_ADDRESS")
    if address:
        is_file = "://" not in address and (address.endswith(".json") or os.path.exists(address))
        try:
            if is_file:
                t0 = time.time()
                while not os.path.exists(address) and time.time() - t0 < WAIT_SECONDS:
                    time.sleep(0.2)
                if not os.path.exists(address):
                    raise InputError(f"--scheduler: no scheduler file {address} after {WAIT_SECONDS:g} s; start the "
                                     f"scheduler with dask scheduler --scheduler-file {address}")
                c = distributed.Client(scheduler_file=address, timeout="10s")
            else:
                c = distributed.Client(address, timeout="5s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise InputError(f"--scheduler: cannot reach a Dask scheduler at {address} ({exc}); start one "
                             "(dask scheduler --scheduler-file FILE, then dask worker --scheduler-file FILE) or leave "
                             "--scheduler out for a local cluster") from None
        with c:
            try:
                c.wait_for_workers(1, timeout=WAIT_SECONDS)
            except (TimeoutError, OSError):
                raise InputError(f"--scheduler: the scheduler at {c.scheduler.address} has no workers after "
                                 f"{WAIT_SECONDS:g} s; start some (dask worker {c.scheduler.address})") from None
            yield c
        return
    n = workers if workers is not None else (os.cpu_count() or 1)
    if n < 1:
        raise InputError(f"--workers: expected 1 or more worker processes, found {n}")
    try:
        import bokeh  # noqa: F401  (the dashboard needs it)
        dashboard = ":0"
    except ImportError:
        dashboard = None
    import dask

    env = {k: v for k, v in (dask.config.get("distributed.nanny.pre-spawn-environ", None) or {}).items()
           if k != "MALLOC_TRIM_THRESHOLD_"}
    with dask.config.set({"distributed.nanny.pre-spawn-environ": env, "distributed.worker.profile.enabled": False}), \
            warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "port 8787 is already in use": another port is taken, as it says
        cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                           dashboard_address=dashboard,
                                           silence_logs=logging.ERROR if quiet else logging.WARNING)
    try:
        with distributed.Client(cluster) as c:
            yield c
    finally:
        cluster.close()


def dashboard_link(client: Any) -> str | None:
    """The dashboard's address when one runs, else None.

    A local cluster runs one when bokeh is installed (``pip install bokeh``); a remote scheduler's
    address is given as it reports it.

    Parameters
    ----------
    client : dask.distributed.Client

    Returns
    -------
    str or None
    """
    try:
        if "dashboard" not in client.scheduler_info().get("services", {}):
            return None
        if getattr(client, "cluster", None) is not None:
            import importlib.util

            if importlib.util.find_spec("bokeh") is None:  # the HTTP server runs, the dashboard's pages do not
                return None
        return client.dashboard_link
    except Exception:
        return None


def n_workers(client: Any) -> int:
    """Workers connected now (at least 1, for the batch size)."""
    try:
        return max(1, len(client.scheduler_info().get("workers", {})))
    except Exception:
        return 1


def map_batches(client: Any, func: Callable, batches: list, *args: Any, progress: bool = False,
                on_batch: Callable[[int, int], None] | None = None, on_failure: Callable[[list, BaseException], list]
                ) -> list:
    """Run ``func(batch, *args)`` for every batch on the cluster; the concatenated results in batch order.

    Parameters
    ----------
    client : dask.distributed.Client
    func : callable
        Returns a list for a batch.
    batches : list of list
    *args
        Passed to ``func`` after the batch (sent once to the cluster).
    progress : bool
        Show Dask's progress bar on standard error.
    on_batch : callable, optional
        Called as ``on_batch(done, total)`` after each batch comes back.
    on_failure : callable
        ``on_failure(batch, exception)`` gives the results of a batch that failed for good.

    Returns
    -------
    list
    """
    distributed = need_dask()
    token = uuid.uuid4().hex[:8]
    shared = [client.scatter(a, broadcast=False) if isinstance(a, dict) and len(a) > 1000 else a for a in args]
    futures = [client.submit(func, b, *shared, key=f"spherecal-fleet-{token}-{i}", retries=2, pure=False)
               for i, b in enumerate(batches)]
    index = {f.key: i for i, f in enumerate(futures)}
    if progress and futures:
        with contextlib.redirect_stdout(sys.stderr):
            distributed.progress(futures)
            print(file=sys.stderr)
    results: list = [None] * len(futures)
    done = 0
    for fut in distributed.as_completed(futures):
        i = index[fut.key]
        try:
            results[i] = fut.result()
        except Exception as exc:  # killed too often, or an unpicklable failure: rows say so
            results[i] = on_failure(batches[i], exc)
        done += 1
        if on_batch is not None:
            on_batch(done, len(futures))
        fut.release()
    return [r for part in results for r in part]
