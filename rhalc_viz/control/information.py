"""The information terms of the controller's objective (`ControllerConfig.objective`), one class each:
its value at the horizon's GP inputs, its gradient in those inputs and its Hessian in the inputs
du, from the three GPs' `StackLinearization` (`models.stack`).

A term with a `kernel_code` also runs in the compiled engine (`_kernels`, which has it written out
once more and is tested against it); a term without one (a new objective) runs in the numpy engine.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from ..models.stack import GPStack, StackLinearization
from .engine import LOGDET, MARGINAL, NONE, VARIANCE


class InformationTerm(Protocol):
    """What the SCP needs of an information term."""

    kernel_code: int | None
    """Its code in the compiled kernels (`engine.LOGDET` ...), or None: numpy engine only."""

    def value(self, stack: GPStack, lin: StackLinearization) -> float:
        """The term at the horizon inputs (summed over the three GPs)."""

    def gradient(self, stack: GPStack, lin: StackLinearization) -> np.ndarray:
        """Its gradient (H, d) in the GP inputs x_p."""

    def hessian(self, stack: GPStack, lin: StackLinearization, Dxp: np.ndarray) -> np.ndarray:
        """Its Hessian (2H, 2H) in du, D^T (d^2 info / dx_p^2) D through the rollout's first-order
        map D of the GP inputs (H, d, 2H): the rollout's own second derivatives are left out."""


class LogDet:
    """The paper's exact joint entropy: sum over the GPs of log det(Sigma(X*) + sn2 I) (eq. 2b)."""

    kernel_code = LOGDET

    def value(self, stack, lin):
        return float(lin.entropy.sum())

    def gradient(self, stack, lin):
        return lin.entropy_grad.sum(axis=0)

    def hessian(self, stack, lin, Dxp):
        m, d, n = Dxp.shape
        Df = Dxp.reshape(m * d, n)
        return Df.T @ stack.entropy_hessian(lin).sum(axis=0).reshape(m * d, m * d) @ Df


class Marginal:
    """sum_k log(var_k + sn2): the per-step marginal entropies, Hadamard's upper bound of the log det."""

    kernel_code = MARGINAL

    def value(self, stack, lin):
        return float(np.log(lin.var + stack.noise_var[:, None]).sum())

    def gradient(self, stack, lin):
        return (lin.var_grad / (lin.var + stack.noise_var[:, None])[..., None]).sum(axis=0)

    def hessian(self, stack, lin, Dxp):
        denom = (lin.var + stack.noise_var[:, None])[..., None, None]
        g = lin.var_grad
        h = (stack.var_hessian(lin) / denom - g[..., :, None] * g[..., None, :] / denom**2).sum(axis=0)
        return np.einsum("icn,ice,iem->nm", Dxp, h, Dxp)


class Variance:
    """The sum of the latent predictive variances."""

    kernel_code = VARIANCE

    def value(self, stack, lin):
        return float(lin.var.sum())

    def gradient(self, stack, lin):
        return lin.var_grad.sum(axis=0)

    def hessian(self, stack, lin, Dxp):
        return np.einsum("icn,ice,iem->nm", Dxp, stack.var_hessian(lin).sum(axis=0), Dxp)


class NoInformation:
    """No information term: the controller tracks (or, in OED, holds still)."""

    kernel_code = NONE

    def value(self, stack, lin):
        return 0.0

    def gradient(self, stack, lin):
        return np.zeros(lin.Xs.shape)

    def hessian(self, stack, lin, Dxp):
        n = Dxp.shape[2]
        return np.zeros((n, n))


INFORMATION_TERMS: dict[str, InformationTerm] = {
    "logdet": LogDet(), "marginal": Marginal(), "variance": Variance(), "none": NoInformation(),
}
"""The term of each `ControllerConfig.objective`."""
