"""One BLAS thread inside the estimator.

Every matrix the fit multiplies is small — (n, 3) by (3, 3), normal equations of at most 13 x 13 —
and a multi-threaded BLAS spends far more starting threads than computing: measured on this
project's 2-core machine, ``(65536, 3) @ (3, 3).T`` takes 18 ms with OpenBLAS's threads against
0.5 ms with one. :func:`single_blas_thread` limits the BLAS libraries to one thread for the
duration of a fit (``threadpoolctl``; a no-op when it is missing) and leaves the caller's setting
as it was afterwards.
"""

from __future__ import annotations

from contextlib import contextmanager, nullcontext
from typing import Iterator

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
