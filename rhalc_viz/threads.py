"""BLAS threads, limited at run time (``OPENBLAS_NUM_THREADS`` works only before numpy loads BLAS).

The commands limit the whole process (`limit_blas_threads`); the library's own heavy calls (fitting,
planning, a simulation's steps) limit themselves for their duration (`one_blas_thread`), as
scikit-learn does, so that a program or notebook that imports the package gets the commands' speed
and their numbers without changing anything global: importing this package changes nothing.
"""

from __future__ import annotations

import functools
import os
import threading
from typing import Callable, TypeVar

F = TypeVar("F", bound=Callable)


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the system has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def limit_blas_threads(n: int = 1) -> None:
    """Limit every BLAS library loaded in this process to n threads, from now on.

    At this package's matrix sizes (Gram matrices of a few hundred rows, QPs of tens of variables)
    on 2 cores, BLAS threads only contend: one thread measured 0-25 % faster than the default for
    the controller alone, and a whole online-AL learning run (`run --learning-only`, its refits
    included) 3x faster (9 s against 27 s). Rounding differs with the thread count, so every
    command limits it to one (`run`, `serve`, `sweep` and `reproduce` workers, `bench`, `replay`)
    and the same seed gives the same run under each.
    ``threadpoolctl`` changes the limit of libraries already loaded, so this works after
    ``import numpy`` too (a notebook); it loads numpy's and scipy's BLAS (separate libraries in
    their wheels) first so that both are limited. The limit is per process: call it in each
    worker of a process pool as well.
    """
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"n = {n!r}; expected a whole number of threads >= 1")
    import numpy  # noqa: F401  (loads numpy's BLAS)
    import scipy.linalg  # noqa: F401  (loads scipy's BLAS)
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=int(n), user_api="blas")


@functools.cache
def _blas_pools():
    """One `ThreadpoolController` for the process, made at the first limited call: a fresh
    `threadpool_limits` looks every library up again (0.2-0.9 ms), a kept controller's `limit` costs
    microseconds. numpy's and scipy's BLAS (separate libraries in their wheels) are loaded first so
    that it sees both."""
    import numpy  # noqa: F401  (loads numpy's BLAS)
    import scipy.linalg  # noqa: F401  (loads scipy's BLAS)
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


class _OneThread:
    """The one-thread limit, held while any thread is inside a limited call: the first to enter sets
    it, the last to leave gives the caller's limit back. (A limit per call would not do with a refit
    running in a worker thread: OpenBLAS's thread count is one per process, and a call that ended on
    the loop's thread would lift the limit under the refit, whose rounding would then depend on
    timing.)"""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._inside = 0
        self._limiter = None

    def __enter__(self) -> None:
        with self._lock:
            if self._inside == 0:
                self._limiter = _blas_pools().limit(limits=1, user_api="blas")
            self._inside += 1

    def __exit__(self, *exc) -> None:
        with self._lock:
            self._inside -= 1
            if self._inside == 0:
                self._limiter.restore_original_limits()
                self._limiter = None


_ONE_THREAD = _OneThread()


def one_blas_thread(func: F) -> F:
    """Run `func` with every BLAS at one thread, and give the caller's limit back afterwards.

    At this package's sizes BLAS threads only contend (see `limit_blas_threads`): fitting the three
    GPs to 150 rows took 3.7 s with the default two OpenBLAS threads against 0.7 s with one, and 35 s
    against 0.8 s on a loaded machine. One thread is also what every command uses, so a library call
    gives the numbers the commands give. Calls nest (a plan inside a simulation step), from any
    thread: the outermost costs about 20 µs (the limit set and given back on both BLAS libraries),
    a nested one about 1 µs.
    """

    @functools.wraps(func)
    def limited(*args, **kwargs):
        with _ONE_THREAD:
            return func(*args, **kwargs)

    return limited  # type: ignore[return-value]
