"""Posterior quantities of several GPs at once, for GPs that share their training rows.

The dynamics' three GPs are conditioned on the same rows, and GP_theta sees the last two of the
four inputs of GP_x and GP_y (`DynamicsModels`). At the controller's sizes (M = 5..30 query points,
N <= 300 rows) the cost of a GP query is mostly the overhead of its numpy calls, not their
arithmetic, so `GPStack` makes every call once for all the GPs, with a leading GP axis, instead of
once per GP. A GP that sees only some of the stack's input columns gets an inverse length scale of 0
on the others: its kernel ignores them and its derivatives along them are exactly 0.

A single `GP` answers its `linearize`, `entropy_hessian` and `var_hessian` through a stack of one
(`GP.solo`), so these formulas exist once.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from .hyper import _logdet_and_inverse

__all__ = ["GPStack", "KernelArrays", "Linearization", "StackLinearization"]


PANEL_WIDTH = 32
"""Columns per block of the factors' panels (`KernelArrays.Linv_panels`)."""
PANELS_FROM = 160
"""Rows from which the factors are cut into panels; below, one block holds the whole matrix (the
panels' extra products cost more than the zeros they skip, docs/speed.md)."""


def triangular_panels(Linv: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """The nonzero blocks of lower-triangular factors L^-1 (G, N, N) and of L^-T, block column by
    block column (columns j0..j1, `width` wide): L^-1's rows j0..N and L^-T's rows 0..j1, each block
    C-contiguous, one after another, as (G, P) arrays (`KernelArrays.Linv_panels`)."""
    G, N = Linv.shape[:2]
    if width >= N:  # one block: the matrices themselves
        return Linv.reshape(G, N * N), np.swapaxes(Linv, 1, 2).reshape(G, N * N)
    blocks = [(j0, min(j0 + width, N)) for j0 in range(0, N, width)]
    lower = np.empty((G, sum((N - j0) * (j1 - j0) for j0, j1 in blocks)))
    upper = np.empty((G, sum(j1 * (j1 - j0) for j0, j1 in blocks)))
    lo = up = 0
    for j0, j1 in blocks:
        w = j1 - j0
        lower[:, lo:lo + (N - j0) * w].reshape(G, N - j0, w)[...] = Linv[:, j0:, j0:j1]
        upper[:, up:up + j1 * w].reshape(G, j1, w)[...] = np.swapaxes(Linv[:, j0:j1, :j1], 1, 2)
        lo += (N - j0) * w
        up += j1 * w
    return lower, upper


class KernelArrays(NamedTuple):
    """A stack's arrays, C-contiguous float64 with the GP axis first, for compiled code
    (`GPStack.kernel_arrays`): k(x*, x_n) = exp(z* . z_n - |z*|^2 / 2 + c_n), z = x / l. The
    triangular factors come as their nonzero blocks (`triangular_panels`), so that a product with
    one skips the zeros: about half the multiplications of a product with the square matrix."""

    X: np.ndarray
    """(N, d) the common inputs."""
    inv_l: np.ndarray
    """(G, d) inverse length scales, 0 on the columns a GP does not see."""
    Zt: np.ndarray
    """(G, d, N) the inputs over the length scales, transposed."""
    c: np.ndarray
    """(G, N) log sf2 - |z_n|^2 / 2."""
    Linv_panels: np.ndarray
    """(G, P) L^-1's block columns below the diagonal, L = chol(K + sn2 I) (`triangular_panels`)."""
    LinvT_panels: np.ndarray
    """(G, P) L^-T's block columns above the diagonal (`triangular_panels`)."""
    alpha: np.ndarray
    """(G, N) K^-1 y."""
    sf2: np.ndarray
    """(G,) signal variances."""
    noise_var: np.ndarray
    """(G,) noise variances."""
    il2: np.ndarray
    """(G, d) 1 / l^2."""
    panel_width: int
    """Columns per block of the panels (N or more: one block, the whole matrix)."""


@dataclasses.dataclass(frozen=True, eq=False)
class Linearization:
    """Posterior quantities at M inputs X*, from one evaluation of the kernel matrices."""

    mean: np.ndarray
    """Posterior mean mu_i = k_i^T K^-1 y, shape (M,)."""
    mean_grad: np.ndarray
    """d mu_i / d x_i, shape (M, d)."""
    var: np.ndarray
    """Latent posterior variance Sigma_ii, shape (M,)."""
    cov: np.ndarray
    """Latent joint posterior covariance Sigma(X*), shape (M, M); its diagonal is `var`."""
    var_grad: np.ndarray
    """d Sigma_ii / d x_i, shape (M, d)."""
    entropy: float
    """log det(Sigma(X*) + sn2 I), Sigma the latent joint posterior covariance (paper eq. 2b)."""
    entropy_grad: np.ndarray
    """d entropy / d X*_ic for every input coordinate, shape (M, d)."""
    kernels: tuple = dataclasses.field(default=(), repr=False)
    """(X*, K(X*, X), K(X*, X*), K(X*, X) K^-1, (Sigma + sn2 I)^-1), reused by
    `GP.quadratic_form_grad` and the Hessians."""


class StackLinearization:
    """Every GP's posterior quantities at the same M inputs X* (G GPs over d stack columns), from
    one evaluation of the kernel matrices (`GPStack.linearize`). The means, (co)variances and
    entropies are computed at once; the gradients and the matrices only they need on first use, so a
    rollout whose merit is all that is wanted (a rejected SCP step) costs only the first part.
    Gradients are along all d columns (0 where a GP does not look); `lins` gives each GP's own
    `Linearization`. Read-only."""

    def __init__(self, stack: "GPStack", Xs, Ksx, Kss, Vt, A, cov, var, entropy, B=None) -> None:
        self._stack = stack
        self.Xs = Xs
        """(M, d) the query inputs."""
        self.Ksx = Ksx
        """(G, M, N) K(X*, X)."""
        self.Kss = Kss
        """(G, M, M) K(X*, X*)."""
        self.cov = cov
        """(G, M, M) latent joint posterior covariances."""
        self.var = var
        """(G, M) latent posterior variances."""
        self.entropy = entropy
        """(G,) log det(Sigma(X*) + sn2 I) (paper eq. 2b)."""
        self.mean = (Ksx @ stack.alpha)[:, :, 0]
        """(G, M) posterior means."""
        self.dims = stack.dims
        """The stack columns each GP sees."""
        self._Vt, self._A = Vt, A
        if B is not None:
            self.__dict__["B"] = B

    @classmethod
    def of(cls, lin) -> "StackLinearization":
        """One GP's `Linearization` as a stack of one (everything already computed)."""
        Xs, Ksx, Kss, Wt, B = lin.kernels
        out = cls.__new__(cls)
        out._stack, out.dims = None, (np.arange(Xs.shape[1]),)
        out.__dict__.update(Xs=Xs, Ksx=Ksx[None], Kss=Kss[None], Wt=Wt[None], B=B[None], mean=lin.mean[None],
                            cov=lin.cov[None], var=lin.var[None], entropy=np.array([lin.entropy]),
                            mean_grad=lin.mean_grad[None], var_grad=lin.var_grad[None],
                            entropy_grad=lin.entropy_grad[None])
        return out

    @functools.cached_property
    def Wt(self) -> np.ndarray:
        """(G, M, N) K(X*, X) K^-1."""
        return self._Vt @ self._stack.Linv

    @functools.cached_property
    def B(self) -> np.ndarray:
        """(G, M, M) (Sigma + sn2 I)^-1."""
        return np.linalg.inv(self._A)

    @functools.cached_property
    def _Xs_l2(self) -> np.ndarray:
        return self.Xs * self._stack.il2[:, None, :]

    def _weighted_grad(self, P: np.ndarray) -> np.ndarray:
        """T(P, X)_i = sum_n P_in dk(x_i, x_n)/dx_i = (P X - rowsum(P) x_i) / l^2 for weights P
        (..., G, M, N) on k(x_i, x_n)."""
        return P @ self._stack.X_l2 - P.sum(axis=-1)[..., None] * self._Xs_l2

    @functools.cached_property
    def mean_grad(self) -> np.ndarray:
        """(G, M, d) d mu_i / d x_i = T(alpha o k_i, X)."""
        return self._weighted_grad(self._stack.alpha[:, :, 0][:, None, :] * self.Ksx)

    @functools.cached_property
    def var_grad(self) -> np.ndarray:
        """(G, M, d) d Sigma_ii / d x_i = -2 T((K^-1 k_i) o k_i, X)."""
        return -2.0 * self._weighted_grad(self.Wt * self.Ksx)

    @functools.cached_property
    def entropy_grad(self) -> np.ndarray:
        """(G, M, d) d entropy / d X*: with only row/column i of Kss and row i of Ksx depending on
        x_i, dlog|A|/dx_i = tr(B dSigma/dx_i) = 2 T(B o Kss, X*) - 2 T((B K_*x K^-1) o K_*x, X)."""
        BK = self.B * self.Kss
        Gss = BK @ self._Xs_l2 - BK.sum(axis=2)[..., None] * self._Xs_l2
        return 2.0 * (Gss - self._weighted_grad((self.B @ self.Wt) * self.Ksx))

    @functools.cached_property
    def lins(self) -> tuple:
        """Each GP's `Linearization`, over its own input columns."""
        return tuple(
            Linearization(
                mean=self.mean[g],
                mean_grad=self.mean_grad[g][:, cols],
                var=self.var[g],
                cov=self.cov[g],
                var_grad=self.var_grad[g][:, cols],
                entropy=float(self.entropy[g]),
                entropy_grad=self.entropy_grad[g][:, cols],
                kernels=(self.Xs[:, cols], self.Ksx[g], self.Kss[g], self.Wt[g], self.B[g]),
            )
            for g, cols in enumerate(self.dims)
        )


class GPStack:
    """G GPs conditioned on the rows X (N, d) of a common input matrix, GP g on the columns
    `dims[g]` (`gps[g].X` must equal `X[:, dims[g]]`). Immutable, like its GPs."""

    def __init__(self, gps: Sequence, X: np.ndarray, dims: Sequence[Sequence[int]]) -> None:
        X = np.asarray(X, dtype=float)
        self.dims = tuple(np.asarray(c, dtype=int) for c in dims)
        if len(gps) != len(self.dims):
            raise ValueError(f"a GPStack needs a column set per GP, got {len(gps)} GPs and {len(self.dims)} sets")
        for g, (gp, cols) in enumerate(zip(gps, self.dims)):
            if gp.X is not X and not (gp.X.shape == (X.shape[0], cols.size) and np.array_equal(gp.X, X[:, cols])):
                raise ValueError(
                    f"GP {g} of the stack is not conditioned on the stack's rows (columns {cols.tolist()} of "
                    f"the common inputs, shape {X.shape}): condition every GP on the same dataset"
                )
        G, (N, d) = len(gps), X.shape
        self._X = X
        self._inv_l = np.zeros((G, d))
        self._Zt = np.zeros((G, d, N))
        self.X_l2 = np.zeros((G, N, d))
        """(G, N, d) each GP's training inputs over its squared length scales (0 on columns it does not see)."""
        posts = [gp.posterior for gp in gps]
        for g, (post, cols) in enumerate(zip(posts, self.dims)):
            self._inv_l[g, cols] = post.inv_l
            self._Zt[g, cols] = post.Zt
            self.X_l2[g][:, cols] = post.X_l2
        self.il2 = self._inv_l**2
        """(G, d) each GP's 1 / l^2 (0 on columns it does not see)."""
        self._diag_il2 = self.il2[:, None, :] * np.eye(d)  # (G, d, d)
        self._c = np.stack([post.c for post in posts])[:, None, :]  # (G, 1, N)
        self.Linv = np.stack([post.Linv for post in posts])
        """(G, N, N) each GP's L^-1."""
        self._LinvT = np.swapaxes(self.Linv, 1, 2)
        self.alpha = np.stack([post.alpha for post in posts])[:, :, None]
        """(G, N, 1) each GP's (K + sn2 I)^-1 y."""
        self._sf2 = np.array([gp.params.signal_var for gp in gps])[:, None, None]
        self.noise_var = np.array([gp.params.noise_var for gp in gps])
        """(G,) each GP's noise variance sn2."""

    @functools.cached_property
    def kernel_arrays(self) -> KernelArrays:
        """The stack's arrays for compiled code (`KernelArrays`)."""
        N = self._X.shape[0]
        width = PANEL_WIDTH if N >= PANELS_FROM else max(N, 1)
        arrays = (self._X, self._inv_l, self._Zt, self._c[:, 0, :], *triangular_panels(self.Linv, width),
                  self.alpha[:, :, 0], self._sf2[:, 0, 0], self.noise_var, self.il2)
        return KernelArrays(*(np.ascontiguousarray(a, dtype=float) for a in arrays), width)

    def linearize(self, Xs: np.ndarray) -> StackLinearization:
        """Mean, variance, entropy and (on use) their input gradients of every GP at X* (M, d)."""
        if not np.isfinite(Xs).all():
            raise ValueError("query inputs contain NaN or inf")
        m = Xs.shape[0]
        Zs = Xs * self._inv_l[:, None, :]  # (G, M, d)
        # k(x*, x_n) = exp(z* . z_n - |z*|^2/2 + c_n),  c_n = log sf2 - |z_n|^2/2 (`GP._kcross`)
        Ksx = np.exp(Zs @ self._Zt - 0.5 * np.einsum("gmc,gmc->gm", Zs, Zs)[:, :, None] + self._c)
        Vt = Ksx @ self._LinvT  # V^T, V = L^-1 Ksx^T
        diff = Zs[:, :, None, :] - Zs[:, None, :, :]
        Kss = self._sf2 * np.exp(-0.5 * np.einsum("gijc,gijc->gij", diff, diff))
        A = Kss - Vt @ np.swapaxes(Vt, 1, 2)
        cov = A.copy()
        var = np.diagonal(A, axis1=1, axis2=2).copy()
        A += self.noise_var[:, None, None] * np.eye(m)
        try:
            logdet, B = 2.0 * np.log(np.diagonal(np.linalg.cholesky(A), axis1=1, axis2=2)).sum(axis=1), None
        except np.linalg.LinAlgError:  # `_logdet_and_inverse`'s eigenvalue guard, one GP at a time
            pairs = [_logdet_and_inverse(a) for a in A]
            logdet, B = np.array([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
        return StackLinearization(self, Xs, Ksx, Kss, Vt, A, cov, var, logdet, B)

    def quadratic_form_grad(self, lin: StackLinearization, weights: np.ndarray) -> np.ndarray:
        """d (w_r^T Sigma(X*) w_r) / d X* of every GP for each of its weight vectors w_r (`weights`,
        (G, R, M)), shape (G, R, M, d): the input gradient of the variance of sum_i w_ri f(x_i).

        d/dx_i = 2 w_i [sum_j w_j dk(x_i, x_j)/dx_i - sum_n u_n dk(x_i, x_n)/dx_i],  u = K^-1 K(X, X*) w
        (dk(x_i, x_i)/dx_i = 0 for the stationary kernel)."""
        w = weights
        Xs_l2 = (lin.Xs * self.il2[:, None, :])[:, None]  # (G, 1, M, d)
        u = w @ lin.Wt  # (G, R, N): rows of w^T K(X*, X) K^-1
        P_ss = w[..., :, None] * w[..., None, :] * lin.Kss[:, None]
        P_sx = w[..., :, None] * u[..., None, :] * lin.Ksx[:, None]
        G_ss = P_ss @ Xs_l2 - P_ss.sum(axis=3)[..., None] * Xs_l2
        G_sx = P_sx @ self.X_l2[:, None] - P_sx.sum(axis=3)[..., None] * Xs_l2
        return 2.0 * (G_ss - G_sx)

    def _second_derivatives(self, lin: StackLinearization):
        """The pieces of the input Hessians at X* (M, d), per GP: Rs[i, j] = (x_i - x_j) / l^2;
        D[i, c] = d k(x_i, X) / d x_ic (N,); DKD = D K^-1 D^T (M, d, M, d); and `weighted_d2k(w)` =
        sum_n w_in d^2 k(x_i, x_n) / dx_i^2, shape (M, d, d); each with the leading GP axis."""
        Xs, Ksx = lin.Xs, lin.Ksx
        G, m, N = Ksx.shape
        d = Xs.shape[1]
        Rt = (Xs[:, :, None] - self._X.T[None]) * self.il2[:, None, :, None]  # (G, M, d, N): (x_i - x_n) / l^2
        D = -Ksx[:, :, None, :] * Rt  # (G, M, d, N)
        E = D.reshape(G, m * d, N) @ self._LinvT
        DKD = (E @ np.swapaxes(E, 1, 2)).reshape(G, m, d, m, d)

        def weighted_d2k(w):  # sum_n w_in k(x_i, x_n) (r r^T - diag(1/l^2))_cc',  r = (x_i - x_n) / l^2
            wk = w * Ksx
            return (Rt * wk[:, :, None, :]) @ np.swapaxes(Rt, 2, 3) - wk.sum(axis=2)[:, :, None, None] * self._diag_il2[:, None]

        Rs = (Xs[:, None, :] - Xs[None, :, :]) * self.il2[:, None, None, :]  # (G, M, M, d)
        return Rs, D, DKD, weighted_d2k

    def entropy_hessian(self, lin: StackLinearization) -> np.ndarray:
        """d^2 log det(Sigma(X*) + sn2 I) / dX*^2 of every GP, shape (G, M, d, M, d).

        With A = Sigma + sn2 I, B = A^-1 and dA/dx_ic = e_i a^T + a e_i^T (only row and column i
        depend on x_i), d^2 log|A| = tr(B d^2 A) - tr(B dA_p B dA_q), where
        tr(B dA_p B dA_q) = 2 [(B a_p)_j (B a_q)_i + B_ij a_p^T B a_q]  for p = (i, c), q = (j, c')."""
        Kss, Wt, B = lin.Kss, lin.Wt, lin.B
        G, m, _ = Kss.shape
        d = lin.Xs.shape[1]
        idx = np.arange(m)
        Rs, D, DKD, weighted_d2k = self._second_derivatives(lin)
        # a_(ic)_j = d Kss_ij / d x_ic - D_ic^T K^-1 k_j
        a = -np.swapaxes(Kss[..., None] * Rs, 2, 3) - (D.reshape(G, m * d, -1) @ np.swapaxes(Wt, 1, 2)).reshape(G, m, d, m)
        Ba = a @ B[:, None]  # (G, M, d, M): (B a_(ic))_k
        aBa = (a.reshape(G, m * d, m) @ np.swapaxes(Ba.reshape(G, m * d, m), 1, 2)).reshape(G, m, d, m, d)
        Bg = B[:, :, None, :, None]
        second = Ba[..., None] * np.transpose(Ba, (0, 3, 1, 2))[:, :, None] + Bg * aBa
        # tr(B d^2 A): the cross terms d^2 A_ij / dx_ic dx_jc' (i != j), k(x_i, x_j) (1/l^2 - r r^T) ...
        RR = Rs[..., :, None] * Rs[..., None, :]  # (G, M, M, d, d)
        cross = Kss[..., None, None] * (self._diag_il2[:, None, None] - RR)
        cross[:, idx, idx] = 0.0
        first = 2.0 * Bg * (np.transpose(cross, (0, 1, 3, 2, 4)) - DKD)
        # ... and the blocks d^2 A_il / dx_i^2 of each row i: k(x_i, x_l) (r r^T - 1/l^2) and the posterior part
        BK = B * Kss
        BK[:, idx, idx] = 0.0
        kss_d2 = (BK[:, :, None, :] @ RR.reshape(G, m, m, d * d)).reshape(G, m, d, d)
        kss_d2 -= BK.sum(axis=2)[:, :, None, None] * self._diag_il2[:, None]
        block = 2.0 * (kss_d2 - weighted_d2k(B @ Wt))  # (G, M, d, d), on the diagonal blocks i = j
        first += np.eye(m)[:, None, :, None] * block[:, :, :, None, :]
        return first - 2.0 * second

    def var_hessian(self, lin: StackLinearization) -> np.ndarray:
        """d^2 Sigma_ii / dx_i^2 of every GP at each input, shape (G, M, d, d):
        -2 [sum_n (K^-1 k_i)_n d^2 k(x_i, x_n) / dx_i^2 + D_i^T K^-1 D_i]."""
        idx = np.arange(lin.Xs.shape[0])
        _, _, DKD, weighted_d2k = self._second_derivatives(lin)
        return -2.0 * (weighted_d2k(lin.Wt) + np.swapaxes(DKD[:, idx, :, idx, :], 0, 1))
