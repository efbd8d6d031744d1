"""Which code runs the SCP iteration (`ControllerConfig.engine`): compiled kernels (`_kernels`, by
numba) or the numpy reference (`Controller._evaluate`, `Controller._linear_model`), which stays the
definition that the kernels are tested against.

numba compiles on the first call and caches the machine code on disk, beside the package (or, where
that folder is read-only, in a user-wide cache folder that numba picks; `NUMBA_CACHE_DIR` sets
another). Where numba cannot be imported, the numpy engine runs, with a one-line warning.
"""

from __future__ import annotations

import functools
import importlib
import warnings
from typing import Literal

Engine = Literal["compiled", "numpy"]


@functools.lru_cache(maxsize=1)
def kernels():
    """The compiled kernels' module, or None where numba cannot be imported (warned once)."""
    try:
        return importlib.import_module(f"{__package__}._kernels")
    except ImportError as exc:  # e.g. a Python release that numba does not support yet
        warnings.warn(f"rhalc_viz: numba cannot be imported ({exc}); the controller runs its numpy engine",
                      RuntimeWarning, stacklevel=2)
        return None


class KernelLinearization:
    """The GP quantities of a compiled rollout: the fields of `StackLinearization` that the plan and
    the margins read (mean, var, cov, entropy, mean_grad), and the kernel matrices the QP data are
    built from."""

    __slots__ = ("Xs", "Ksx", "Vt", "Kss", "cov", "LA", "var", "mean", "entropy", "mean_grad")

    def __init__(self, Xs, Ksx, Vt, Kss, cov, LA, var, mean, entropy, mean_grad) -> None:
        self.Xs, self.Ksx, self.Vt, self.Kss, self.cov, self.LA = Xs, Ksx, Vt, Kss, cov, LA
        """(M, d) X*; (G, M, N) K(X*, X) and K(X*, X) L^-T; (G, M, M) K(X*, X*), the latent
        covariance and the Cholesky factor of cov + sn2 I."""
        self.var, self.mean, self.entropy, self.mean_grad = var, mean, entropy, mean_grad
        """(G, M) variances and means, (G,) log det(cov + sn2 I), (G, M, d) d mu_i / d x_i."""


def warm_up(notify=None, after: float = 1.0) -> float:
    """Compile the kernels, or load them from numba's cache, with one small OED plan (its types are
    every mode's and objective's, so nothing compiles later). `notify(message)` is called once if this
    takes longer than `after` seconds, which only a compile does (a cached load takes well under a
    second). Returns the seconds taken; 0 where numba cannot be imported."""
    if kernels() is None:
        return 0.0
    import threading
    import time

    import numpy as np

    from ..models.dynamics import GP_NAMES, DynamicsModels, random_dataset
    from ..models.gp import GPParams
    from .config import ControllerConfig
    from .controller import Controller

    params = {name: GPParams.default(2 if name == "gp_theta" else 4) for name in GP_NAMES}
    models = DynamicsModels.with_params(random_dataset(np.random.default_rng(0), 8), params)
    timer = threading.Timer(after, notify, ("compiling the controller, first run only (about 20 s)",)) if notify else None
    t0 = time.perf_counter()
    if timer is not None:
        timer.daemon = True
        timer.start()
    try:
        Controller().plan(np.array([0.0, 0.0, 0.0, 0.5]), models, ControllerConfig(mode="oed"))
    finally:
        if timer is not None:
            timer.cancel()
    return time.perf_counter() - t0

