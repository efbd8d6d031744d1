"""BLAS threads, limited at run time (``OPENBLAS_NUM_THREADS`` works only before numpy loads BLAS)."""

from __future__ import annotations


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
