"""Zero-mean GP regression with a squared-exponential ARD kernel (`hyper` has the kernel, its
hyperparameters and their fit).

At these sizes (N <= ~300 training points, M = 5..20 query points) Python call overhead dominates,
so `GP` factorises once and the query methods use a handful of numpy calls each; `linearize` and
the Hessians are `stack`'s, for a stack of one GP (the controller queries the three dynamics GPs as
one stack).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from ..threads import one_blas_thread
from .hyper import (  # noqa: F401 (re-exported: the GP's public types)
    GPBounds,
    GPNumericalError,
    GPParams,
    _LOG_2PI,
    _check_data,
    _jittered_cholesky,
    _logdet_and_inverse,
    _sq_dist_direct,
    _tril_inv,
    fit_params,
    log_marginal_likelihood,
    se_kernel,
    sq_dist,
)
from .stack import GPStack, Linearization, StackLinearization

__all__ = [
    "GP",
    "GPBounds",
    "GPNumericalError",
    "GPParams",
    "Linearization",
    "log_marginal_likelihood",
    "se_kernel",
    "sq_dist",
]


# ----------------------------------------------------------------------------- GP


@dataclasses.dataclass(frozen=True, eq=False)
class Posterior:
    """The arrays of a conditioned GP that a query reads: k(x*, x_n) = exp(z* . z_n - |z*|^2 / 2 + c_n)
    with z = x / l, the mean K(X*, X) alpha and the covariance through L^-1 (RW2006 Alg. 2.1)."""

    inv_l: np.ndarray
    """(d,) 1 / length scales."""
    Zt: np.ndarray
    """(d, N) the scaled inputs z_n as columns."""
    X_l2: np.ndarray
    """(N, d) x_n / l^2."""
    c: np.ndarray
    """(N,) log sf2 - |z_n|^2 / 2."""
    Linv: np.ndarray
    """(N, N) L^-1, L the Cholesky factor of K + sn2 I."""
    alpha: np.ndarray
    """(N,) (K + sn2 I)^-1 y."""


class GP:
    """Immutable: a GP conditioned on data with fixed hyperparameters.

    Stores L^-1 and alpha = K^-1 y, L = chol(K + (sn2 + jitter) I) (RW2006 Alg. 2.1, lines 2-3), and
    of L itself only its diagonal (for log det K; nothing else reads L, and a block update of L^-1 needs
    only L^-1); never K^-1 itself. Query inputs may be (M, d) or a single point (d,).
    """

    def __init__(self, X, y, params: GPParams):
        if not isinstance(params, GPParams):
            raise ValueError(f"params must be a GPParams, got {type(params).__name__}")
        X, y = _check_data(X, y, params.dim)
        Z = X / params.length_scales
        K = se_kernel(sq_dist(Z, Z), params.signal_var)
        L, jitter = _jittered_cholesky(K, params.noise_var, params.signal_var)
        self._setup(X, y, params, L.diagonal().copy(), _tril_inv(L), jitter)

    def _setup(self, X, y, params, L_diag, Linv, jitter) -> None:
        self._X, self._y, self._params, self._jitter = X, y, params, float(jitter)
        self._L_diag, self._Linv = L_diag, Linv
        beta = Linv @ y
        self._alpha = Linv.T @ beta  # RW2006 Alg. 2.1 line 3
        half_log_det = float(np.log(L_diag).sum())
        self._lml = -0.5 * float(beta @ beta) - half_log_det - 0.5 * X.shape[0] * _LOG_2PI  # Alg. 2.1 line 7
        self._inv_l = 1.0 / params.length_scales
        self._inv_l2 = self._inv_l**2
        self._Z = X * self._inv_l
        self._Zt = np.ascontiguousarray(self._Z.T)
        # k(x*, x_n) = exp(z* . z_n - |z*|^2/2 + c_n),  c_n = log sf2 - |z_n|^2/2
        self._c = np.log(params.signal_var) - 0.5 * np.einsum("nc,nc->n", self._Z, self._Z)
        self._X_l2 = X * self._inv_l2
        for a in (L_diag, Linv, self._alpha):
            a.setflags(write=False)
        self.posterior = Posterior(self._inv_l, self._Zt, self._X_l2, self._c, Linv, self._alpha)
        """The arrays a query of this GP reads (a `GPStack` stacks them)."""

    @classmethod
    def _from_factor(cls, X, y, params, L_diag, Linv, jitter) -> GP:
        gp = cls.__new__(cls)
        gp._setup(X, y, params, L_diag, Linv, jitter)
        return gp

    # -- properties

    @property
    def X(self) -> np.ndarray:
        """Training inputs, shape (N, d), read-only."""
        return self._X

    @property
    def y(self) -> np.ndarray:
        """Training targets, shape (N,), read-only."""
        return self._y

    @property
    def params(self) -> GPParams:
        return self._params

    @property
    def dim(self) -> int:
        return self._params.dim

    @property
    def n(self) -> int:
        return self._X.shape[0]

    @property
    def jitter(self) -> float:
        """Diagonal jitter actually added to K + sn2 I (0.0 if none was needed)."""
        return self._jitter

    def __repr__(self) -> str:
        p = self._params
        ls = np.array2string(p.length_scales, precision=3)
        return (
            f"GP(n={self.n}, dim={self.dim}, length_scales={ls}, signal_var={p.signal_var:.3g}, "
            f"noise_var={p.noise_var:.3g}, jitter={self._jitter:.1g})"
        )

    # -- constructors

    @classmethod
    @one_blas_thread
    def fit(
        cls,
        X,
        y,
        *,
        init: GPParams | None = None,
        bounds: GPBounds = GPBounds(),
        restarts: int = 3,
        seed: int = 0,
    ) -> GP:
        """Maximise the LML (RW2006 §5.4.1) by L-BFGS-B in log space within `bounds`.

        Starts, all clipped into the box: `init` (the warm start; default `GPParams.default`),
        then `restarts` fresh ones: the data's own scales (l_c = std of input c, sf2 = var y,
        sn2 = 1e-2 var y), then that point perturbed by N(0, 1) in every log coordinate, drawn from
        `np.random.default_rng(seed)`. The start of the highest finite LML wins, so the result is
        never worse than the warm start's own optimum.
        """
        return cls(X, y, fit_params(X, y, init=init, bounds=bounds, restarts=restarts, seed=seed))

    def condition_on(self, X_new, y_new) -> GP:
        """The same GP with (X_new, y_new) appended, by a block Cholesky update (O(N^2 m)).

        The factor is [[L, 0], [S^T, L22]] with S = L^-1 K12 and L22 = chol(K22 - S^T S), so its inverse
        is [[L^-1, 0], [-L22^-1 S^T L^-1, L22^-1]]; falls back to a full factorisation (possibly with a
        larger jitter) if the Schur complement is not numerically PD.
        """
        Xn, yn = _check_data(X_new, y_new, self.dim)
        X_all = np.concatenate([self._X, Xn])
        y_all = np.concatenate([self._y, yn])
        m, n = Xn.shape[0], self.n
        if m == 0:
            return self
        if n == 0:
            return GP(X_all, y_all, self._params)
        p = self._params
        Zn = Xn * self._inv_l
        K12 = se_kernel(sq_dist(self._Z, Zn), p.signal_var)
        C = se_kernel(sq_dist(Zn, Zn), p.signal_var)
        S = self._Linv @ K12
        C -= S.T @ S
        C.flat[:: m + 1] += p.noise_var + self._jitter
        try:
            L22 = np.linalg.cholesky(C)
        except np.linalg.LinAlgError:
            return GP(X_all, y_all, p)
        L22inv = _tril_inv(L22)
        Linv = np.zeros((n + m, n + m))
        Linv[:n, :n], Linv[n:, n:] = self._Linv, L22inv
        Linv[n:, :n] = -L22inv @ (S.T @ self._Linv)
        for a in (X_all, y_all):
            a.setflags(write=False)
        return GP._from_factor(X_all, y_all, p, np.concatenate([self._L_diag, L22.diagonal()]), Linv, self._jitter)

    def with_params(self, params: GPParams) -> GP:
        """The same data conditioned under other hyperparameters (a full refactorisation)."""
        return GP(self._X, self._y, params)

    def scaled(self, c: float) -> GP:
        """The GP with signal and noise variance both times c > 0: the same posterior mean, every
        posterior (co)variance times c. O(N^2): chol(c K) = sqrt(c) L."""
        c = float(c)
        if not (np.isfinite(c) and c > 0):
            raise ValueError(f"the variance scale must be finite and > 0, got {c}")
        p = self._params
        params = GPParams(p.length_scales, c * p.signal_var, c * p.noise_var)
        root = np.sqrt(c)
        return GP._from_factor(self._X, self._y, params, self._L_diag * root, self._Linv / root, c * self._jitter)

    # -- queries

    def log_marginal_likelihood(self) -> float:
        """log p(y | X, params) (RW2006 eq. 2.30), including any jitter used."""
        return self._lml

    def _inputs(self, Xs) -> np.ndarray:
        Xs = np.asarray(Xs, dtype=float)
        if Xs.ndim == 1:
            Xs = Xs[None, :]
        if Xs.ndim != 2 or Xs.shape[1] != self._params.dim:
            raise ValueError(
                f"query inputs must have shape (M, {self.dim}) or ({self.dim},), got {np.shape(Xs)}"
            )
        if not np.isfinite(Xs).all():
            raise ValueError("query inputs contain NaN or inf")
        return Xs

    def _kcross(self, Zs: np.ndarray) -> np.ndarray:
        """K(X*, X), shape (M, N): `se_kernel` of `sq_dist`, with log sf2 folded into the exponent's
        constant c_n (one exp per entry on the hot path; it rounds differently from sf2 * exp, so it
        stays in this form to keep the GP's numbers)."""
        return np.exp(Zs @ self._Zt - 0.5 * np.einsum("mc,mc->m", Zs, Zs)[:, None] + self._c)

    def cross_kernel(self, Xs) -> np.ndarray:
        """K(X*, X), shape (M, N)."""
        return self._kcross(self._inputs(Xs) * self._inv_l)

    def mean(self, Xs) -> np.ndarray:
        """mu(X*) = K(X*, X) alpha (RW2006 eq. 2.25), shape (M,)."""
        Xs = self._inputs(Xs)
        return self._kcross(Xs * self._inv_l) @ self._alpha

    def grid_mean(self, *blocks) -> np.ndarray:
        """mu on the Cartesian product of `blocks`, shape (n_1, ..., n_B): block b is an (n_b, d_b)
        array of values of the next d_b inputs, in input order (d_1 + ... + d_B = d). The SE kernel
        is a product over inputs, so K(x*, X) is a product of one small kernel matrix per block and
        the mean a contraction of those (Kronecker structure, Saatci 2012, ch. 5): about n_1 ... n_B
        N multiplications instead of the n_1 ... n_B x N exponentials of `mean` on the whole grid."""
        parts, start = [], 0
        for b in blocks:
            b = np.atleast_1d(np.asarray(b, dtype=float))
            b = b[:, None] if b.ndim == 1 else b
            stop = start + b.shape[1]
            if b.ndim != 2 or stop > self.dim or not np.isfinite(b).all():
                raise ValueError(f"blocks must be finite (n_b, d_b) arrays of the next inputs, got shape "
                                 f"{np.shape(b)} for inputs {start}..{stop - 1} of {self.dim}")
            parts.append(se_kernel(sq_dist(b * self._inv_l[start:stop], self._Z[:, start:stop]), 1.0))
            start = stop
        if start != self.dim:
            raise ValueError(f"blocks cover {start} of the GP's {self.dim} inputs")
        rows = parts[0] * (self._params.signal_var * self._alpha)
        for part in parts[1:-1]:
            rows = (rows[:, None, :] * part[None, :, :]).reshape(-1, self.n)
        out = rows @ parts[-1].T if len(parts) > 1 else rows.sum(axis=1)
        return out.reshape([len(p) for p in parts])

    def mean_grad(self, Xs) -> np.ndarray:
        """d mu(x_i) / d x_i = sum_n alpha_n k(x_i, x_n) (x_n - x_i) / l^2, shape (M, d)."""
        Xs = self._inputs(Xs)
        W = self._kcross(Xs * self._inv_l) * self._alpha
        return W @ self._X_l2 - W.sum(axis=1)[:, None] * (Xs * self._inv_l2)

    def cov(self, Xs) -> np.ndarray:
        """Latent posterior covariance Kss - V^T V, V = L^-1 K(X, X*) (RW2006 Alg. 2.1), shape (M, M)."""
        Xs = self._inputs(Xs)
        Zs = Xs * self._inv_l
        Vt = self._kcross(Zs) @ self._Linv.T
        S = se_kernel(_sq_dist_direct(Zs, Zs), self._params.signal_var) - Vt @ Vt.T
        return 0.5 * (S + S.T)

    def var(self, Xs) -> np.ndarray:
        """Latent posterior variance sf2 - |v_i|^2 (RW2006 Alg. 2.1 line 6), shape (M,)."""
        Xs = self._inputs(Xs)
        Vt = self._kcross(Xs * self._inv_l) @ self._Linv.T
        return self._params.signal_var - np.einsum("mn,mn->m", Vt, Vt)

    def quadratic_form_grad(self, Xs, weights, lin: Linearization | None = None) -> np.ndarray:
        """d (w_r^T Sigma(X*) w_r) / d X* for each weight vector w_r (rows of `weights`, (R, M)),
        shape (R, M, d): the input gradient of the variance of sum_i w_ri f(x_i)
        (`GPStack.quadratic_form_grad`). `lin`, this GP's `linearize(Xs)`, saves recomputing it."""
        if lin is None or not lin.kernels:
            lin = self.linearize(Xs)
        w = np.atleast_2d(np.asarray(weights, dtype=float))
        if w.shape[1] != lin.mean.shape[0]:
            raise ValueError(f"weights must have shape (R, {lin.mean.shape[0]}), got {w.shape}")
        return self.solo.quadratic_form_grad(StackLinearization.of(lin), w[None])[0]

    def entropy(self, Xs) -> float:
        """log det(Sigma(X*) + sn2 I) (paper eq. 2b)."""
        A = self.cov(Xs)
        A.flat[:: A.shape[0] + 1] += self._params.noise_var
        try:
            return 2.0 * float(np.log(np.linalg.cholesky(A).diagonal()).sum())
        except np.linalg.LinAlgError:
            return _logdet_and_inverse(A)[0]

    @functools.cached_property
    def solo(self) -> GPStack:
        """This GP as a stack of one (`stack`), which answers `linearize` and the Hessians."""
        return GPStack((self,), self._X, (range(self.dim),))

    def linearize(self, Xs) -> Linearization:
        """Mean, variance, entropy and their input gradients at X*, sharing one K(X*, X)
        (`GPStack.linearize`)."""
        return self.solo.linearize(self._inputs(Xs)).lins[0]

    def entropy_hessian(self, lin: Linearization) -> np.ndarray:
        """d^2 log det(Sigma(X*) + sn2 I) / dX*^2 at the linearisation's inputs, shape (M, d, M, d)
        (`GPStack.entropy_hessian`)."""
        return self.solo.entropy_hessian(StackLinearization.of(lin))[0]

    def var_hessian(self, lin: Linearization) -> np.ndarray:
        """d^2 Sigma_ii / dx_i^2 at each linearisation input, shape (M, d, d) (`GPStack.var_hessian`)."""
        return self.solo.var_hessian(StackLinearization.of(lin))[0]
