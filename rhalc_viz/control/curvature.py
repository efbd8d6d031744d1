"""The curvature of the information term in the SCP subproblem.

The subproblem's objective ||W du + w0||^2 + c^T du + tau 1^T s (`qp`) has the Gauss-Newton model
2 W^T W of the tracking cost J as its curvature, but the information term -gamma * info enters
only through its gradient in c. Along the directions that only the information term sees the
model is linear, so its minimiser lies on the trust region's border and Algorithm 1 spends most
of its iterations growing and shrinking the radius. With `SCPParams.curvature` "hessian" the
objective gets du^T B du / 2 more, where B is the Hessian of -gamma * info in the GPs' inputs
(`GPStack.entropy_hessian`, `GPStack.var_hessian`), mapped through the rollout's first-order
sensitivities D (D^T H D: the rollout's own second derivatives are left out) and projected onto the
PSD cone.
It enters as 2H more rows of W, a factor L with L^T L = B / 2, and zeros in w0, so both backends
(and cvxpy's DPP problem, where W is a parameter) take it without another form of the QP.

A damped BFGS model (Powell's damping, carried from iteration to iteration and shifted from step
to step) was measured against it and dropped: on the benchmark's problems it needed more SCP
iterations than no curvature at all (docs/modelling.md, "The controller").
"""

from __future__ import annotations

from typing import Literal

import numpy as np

Curvature = Literal["hessian", "none"]
"""The SCP subproblem's curvature model of the information term (`SCPParams.curvature`)."""


def psd_factor(H: np.ndarray) -> np.ndarray:
    """L with L^T L = P / 2, where P is the PSD matrix nearest to the symmetric part of H in the
    Frobenius norm (its negative eigenvalues set to zero): ||L du||^2 = du^T P du / 2."""
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    return (V * np.sqrt(0.5 * np.maximum(w, 0.0))).T
