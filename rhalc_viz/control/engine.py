"""Which code runs the SCP iteration (`ControllerConfig.engine`): compiled kernels (`_kernels`, by
numba) or the numpy reference (`Controller._rollout_numpy`, `Controller._linear_model`), which stays
the definition that the kernels are tested against (tests/control/test_engine.py).

numba compiles on the first call and caches the machine code on disk, beside the package (or, where
that folder is read-only, in a user-wide cache folder that numba picks; `NUMBA_CACHE_DIR` sets
another). `compile_kernels` compiles them all before the first call, on two cores where it can. Where
numba cannot be imported, the numpy engine runs, with a one-line warning.
"""

from __future__ import annotations

import functools
import importlib
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Literal

from ..threads import usable_cores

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


HELPER_KERNELS = ("evaluate", "track_reference", "half_planes", "pursuit_inputs", "qp_assemble")
"""What a second process compiles while the cache is empty: about half of the work (docs/speed.md,
"Cold start")."""


def compile_kernels() -> None:
    """Compile every kernel for the types the controller passes (`_kernels.signatures`), or load it
    from numba's cache. numba compiles under one lock per process, so with an empty cache and a second
    core a second Python process compiles `HELPER_KERNELS` into the cache meanwhile, and this one then
    loads them. The machine code is the same whichever process compiled it."""
    k = kernels()
    if k is None or not hasattr(k.kkt_ok, "compile"):  # no numba, or its JIT disabled (NUMBA_DISABLE_JIT)
        return
    k.compile_kernels(["kkt_ok"])  # the smallest kernel: whether the cache holds this version's kernels
    cold = not k.kkt_ok.stats.cache_hits and not k.evaluate.signatures  # nor compiled here before
    helper = None
    if cold and usable_cores() > 1 and sys.executable:
        root = str(Path(__file__).resolve().parents[2])  # this package's folder, first, whatever the cwd
        code = (f"import sys; sys.path.insert(0, {root!r}); from {__package__}._kernels import compile_kernels; "
                f"compile_kernels({list(HELPER_KERNELS)!r})")
        helper = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.DEVNULL,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        k.compile_kernels([name for name in k.signatures() if name not in HELPER_KERNELS])
        if helper is not None:
            helper.wait()
    finally:
        if helper is not None and helper.poll() is None:  # interrupted here: the helper goes too
            helper.kill()
            helper.wait()
    k.compile_kernels(HELPER_KERNELS)  # from the cache the helper filled, or compiled here if it failed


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

