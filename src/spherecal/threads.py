"""Threads: one BLAS thread inside the estimator, and reading ahead of a consumer.

Every matrix the fit multiplies is small — (n, 3) by (3, 3), normal equations of at most 13 x 13 —
and a multi-threaded BLAS spends far more starting threads than computing: measured on this
project's 2-core machine, ``(65536, 3) @ (3, 3).T`` takes 18 ms with OpenBLAS's threads against
0.5 ms with one. :func:`single_blas_thread` limits the BLAS libraries to one thread for the
duration of a fit (``threadpoolctl``; a no-op when it is missing) and leaves the caller's setting
as it was afterwards.

:func:`read_ahead` runs a block source (a file parser, say) one or two blocks ahead of its
consumer in a background thread: numpy's parsing and the fit's arithmetic release the GIL for most
of their time, so on two cores the parse of the next block overlaps the fit of this one. Memory is
bounded by ``depth`` blocks; an error in the source is raised in the consumer; a consumer that stops
early stops the thread.
"""

from __future__ import annotations

import queue
import threading
from contextlib import contextmanager, nullcontext
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")

_controller = None


@contextmanager
def single_blas_thread() -> Iterator[None]:
    """Run the block with the BLAS libraries limited to one thread (nested uses are free)."""
    global _controller
    if _controller is None:
        try:
            from threadpoolctl import ThreadpoolController
        except ImportError:  # optional: without it the fit is only slower on some machines
            _controller = False
        else:
            _controller = ThreadpoolController()
    ctx = _controller.limit(limits=1, user_api="blas") if _controller else nullcontext()
    with ctx:
        yield


_POLL = 0.05  # seconds between the worker's looks at the stop flag while the queue is full


def read_ahead(items: Iterable[T], depth: int = 2) -> Iterator[T]:
    """Iterate ``items`` in a background thread, at most ``depth`` items ahead of the caller.

    Parameters
    ----------
    items : iterable
        The source; it is consumed in the background thread only.
    depth : int
        Items produced ahead of the consumer (memory: ``depth`` items).

    Yields
    ------
    object
        The items of ``items``, in order. An exception raised by the source is raised here, after
        the items before it.
    """
    q: queue.Queue = queue.Queue(maxsize=max(1, int(depth)))
    stop = threading.Event()

    def put(entry) -> bool:
        while not stop.is_set():
            try:
                q.put(entry, timeout=_POLL)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for item in items:
                if not put((True, item)):
                    return
        except BaseException as exc:  # handed to the consumer, raised there
            put((False, exc))
            return
        put((False, None))

    worker = threading.Thread(target=work, name="spherecal-read-ahead", daemon=True)
    worker.start()
    try:
        while True:
            ok, item = q.get()
            if ok:
                yield item
            elif item is None:
                return
            else:
                raise item
    finally:
        stop.set()
        worker.join(timeout=5.0)  # it sees the flag after its current item
