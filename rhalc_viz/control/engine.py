"""Which code runs the SCP iteration (`ControllerConfig.engine`): compiled kernels (`_kernels`, by
numba) or the numpy reference (`Controller._rollout_numpy`, `Controller._linear_model`), which stays
the definition that the kernels are tested against (tests/control/test_engine.py).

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

LOGDET, MARGINAL, VARIANCE, NONE = 0, 1, 2, 3
"""The information terms' codes in the compiled kernels (`InformationTerm.kernel_code`)."""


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

