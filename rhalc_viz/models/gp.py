"""Zero-mean GP regression with a squared-exponential ARD kernel (`hyper` has the kernel, its
hyperparameters and their fit).

At these sizes (N <= ~300 training points, M = 5..20 query points) Python call overhead dominates,
so `GP` factorises once and the query methods use a handful of numpy calls each.
"""

from __future__ import annotations

import dataclasses

import numpy as np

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



# ----------------------------------------------------------------------------- GP


class GP:
    """Immutable: a GP conditioned on data with fixed hyperparameters.

    Stores L = chol(K + (sn2 + jitter) I), L^-1 and alpha = K^-1 y (RW2006 Alg. 2.1, lines 2-3);
    never K^-1 itself. Query inputs may be (M, d) or a single point (d,).
    """

    def __init__(self, X, y, params: GPParams):
        if not isinstance(params, GPParams):
            raise ValueError(f"params must be a GPParams, got {type(params).__name__}")
        X, y = _check_data(X, y, params.dim)
        Z = X / params.length_scales
        K = se_kernel(sq_dist(Z, Z), params.signal_var)
        L, jitter = _jittered_cholesky(K, params.noise_var, params.signal_var)
        self._setup(X, y, params, L, _tril_inv(L), jitter)

    def _setup(self, X, y, params, L, Linv, jitter) -> None:
        self._X, self._y, self._params, self._jitter = X, y, params, float(jitter)
        self._L, self._Linv = L, Linv
        beta = Linv @ y
        self._alpha = Linv.T @ beta  # RW2006 Alg. 2.1 line 3
        half_log_det = float(np.log(L.diagonal()).sum())
        self._lml = -0.5 * float(beta @ beta) - half_log_det - 0.5 * X.shape[0] * _LOG_2PI  # Alg. 2.1 line 7
        self._inv_l = 1.0 / params.length_scales
        self._inv_l2 = self._inv_l**2
        self._Z = X * self._inv_l
        self._Zt = np.ascontiguousarray(self._Z.T)
        # k(x*, x_n) = exp(z* . z_n - |z*|^2/2 + c_n),  c_n = log sf2 - |z_n|^2/2
        self._c = np.log(params.signal_var) - 0.5 * np.einsum("nc,nc->n", self._Z, self._Z)
        self._X_l2 = X * self._inv_l2
        for a in (L, Linv, self._alpha):
            a.setflags(write=False)

    @classmethod
    def _from_factor(cls, X, y, params, L, Linv, jitter) -> GP:
        gp = cls.__new__(cls)
        gp._setup(X, y, params, L, Linv, jitter)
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

        [[L, 0], [S^T, L22]] with S = L^-1 K12 and L22 = chol(K22 - S^T S); falls back to a full
        factorisation (possibly with a larger jitter) if the Schur complement is not numerically PD.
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
        L = np.zeros((n + m, n + m))
        L[:n, :n], L[n:, :n], L[n:, n:] = self._L, S.T, L22
        Linv = np.zeros((n + m, n + m))
        Linv[:n, :n], Linv[n:, n:] = self._Linv, L22inv
        Linv[n:, :n] = -L22inv @ (S.T @ self._Linv)
        for a in (X_all, y_all):
            a.setflags(write=False)
        return GP._from_factor(X_all, y_all, p, L, Linv, self._jitter)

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
        return GP._from_factor(self._X, self._y, params, self._L * root, self._Linv / root, c * self._jitter)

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

    def mean(self, Xs) -> np.ndarray:
        """mu(X*) = K(X*, X) alpha (RW2006 eq. 2.25), shape (M,)."""
        Xs = self._inputs(Xs)
        return self._kcross(Xs * self._inv_l) @ self._alpha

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
        shape (R, M, d): the input gradient of the variance of sum_i w_ri f(x_i). `lin`, this GP's
        `linearize(Xs)`, saves recomputing the kernel matrices.

        d/dx_i = 2 w_i [sum_j w_j dk(x_i, x_j)/dx_i - sum_n u_n dk(x_i, x_n)/dx_i],  u = K^-1 K(X, X*) w
        (dk(x_i, x_i)/dx_i = 0 for the stationary kernel).
        """
        if lin is not None and lin.kernels:
            Xs, Ksx, Kss, Wt = lin.kernels[:4]
        else:
            Xs = self._inputs(Xs)
            Zs = Xs * self._inv_l
            Ksx = self._kcross(Zs)
            Kss = se_kernel(_sq_dist_direct(Zs, Zs), self._params.signal_var)
            Wt = Ksx @ self._Linv.T @ self._Linv
        w = np.atleast_2d(np.asarray(weights, dtype=float))
        if w.shape[1] != Xs.shape[0]:
            raise ValueError(f"weights must have shape (R, {Xs.shape[0]}), got {w.shape}")
        u = w @ Wt  # (R, N): rows of w^T K(X*, X) K^-1
        Xs_l2 = Xs * self._inv_l2
        P_ss = w[:, :, None] * w[:, None, :] * Kss
        P_sx = w[:, :, None] * u[:, None, :] * Ksx
        G_ss = P_ss @ Xs_l2 - P_ss.sum(axis=2)[:, :, None] * Xs_l2
        G_sx = P_sx @ self._X_l2 - P_sx.sum(axis=2)[:, :, None] * Xs_l2
        return 2.0 * (G_ss - G_sx)

    def entropy(self, Xs) -> float:
        """log det(Sigma(X*) + sn2 I) (paper eq. 2b)."""
        A = self.cov(Xs)
        A.flat[:: A.shape[0] + 1] += self._params.noise_var
        try:
            return 2.0 * float(np.log(np.linalg.cholesky(A).diagonal()).sum())
        except np.linalg.LinAlgError:
            return _logdet_and_inverse(A)[0]

    def linearize(self, Xs) -> Linearization:
        """Mean, variance, entropy and their input gradients at X*, sharing one K(X*, X).

        For weights w_in on k(x_i, x_n):  T(w, X)_i = sum_n w_in dk(x_i, x_n)/dx_i
                                                    = (w X - rowsum(w) x_i) / l^2.
        dmu_i = T(alpha o k_i, X);   dSigma_ii = -2 T((K^-1 k_i) o k_i, X);
        with A = Sigma + sn2 I, B = A^-1 and only row/column i of Kss and row i of Ksx depending on x_i,
        dlog|A|/dx_i = tr(B dSigma/dx_i) = 2 T(B o Kss, X*) - 2 T((B K_*x K^-1) o K_*x, X).
        """
        Xs = self._inputs(Xs)
        sf2, sn2 = self._params.signal_var, self._params.noise_var
        m = Xs.shape[0]
        Zs = Xs * self._inv_l
        Ksx = self._kcross(Zs)
        Vt = Ksx @ self._Linv.T  # V^T, V = L^-1 Ksx^T
        Wt = Vt @ self._Linv  # Ksx K^-1
        Kss = se_kernel(_sq_dist_direct(Zs, Zs), sf2)
        A = Kss - Vt @ Vt.T
        cov = A.copy()
        var = A.diagonal().copy()
        A.flat[:: m + 1] += sn2
        logdet, B = _logdet_and_inverse(A)
        P = np.empty((3,) + Ksx.shape)  # weights on k(x_i, x_n): alpha, K^-1 k_i, (B Ksx K^-1)_i
        P[0] = self._alpha
        P[1] = Wt
        np.matmul(B, Wt, out=P[2])
        P *= Ksx
        Xs_l2 = Xs * self._inv_l2
        G = P @ self._X_l2 - P.sum(axis=2)[:, :, None] * Xs_l2
        BK = B * Kss
        Gss = BK @ Xs_l2 - BK.sum(axis=1)[:, None] * Xs_l2
        return Linearization(
            mean=Ksx @ self._alpha,
            mean_grad=G[0],
            var=var,
            cov=cov,
            var_grad=-2.0 * G[1],
            entropy=logdet,
            entropy_grad=2.0 * (Gss - G[2]),
            kernels=(Xs, Ksx, Kss, Wt, B),
        )

    def _second_derivatives(self, lin: Linearization):
        """The pieces of the input Hessians at the linearisation's inputs X* (M, d):
        Rs[i, j] = (x_i - x_j) / l^2; D[i, c] = d k(x_i, X) / d x_ic (N,); DKD = D K^-1 D^T (M, d, M, d);
        and `weighted_d2k(w)` = sum_n w_in d^2 k(x_i, x_n) / dx_i^2, shape (M, d, d)."""
        Xs, Ksx = lin.kernels[:2]
        il2 = self._inv_l2
        m, d = Xs.shape
        R = (Xs[:, None, :] - self._X[None, :, :]) * il2  # (M, N, d)
        KR = Ksx[:, :, None] * R
        D = -np.transpose(KR, (0, 2, 1))  # (M, d, N)
        E = D.reshape(m * d, -1) @ self._Linv.T
        DKD = (E @ E.T).reshape(m, d, m, d)
        Rt = np.transpose(R, (0, 2, 1))

        def weighted_d2k(w):  # sum_n w_in k(x_i, x_n) (r r^T - diag(1/l^2))_cc',  r = (x_i - x_n) / l^2
            return Rt @ (w[:, :, None] * KR) - (w * Ksx).sum(axis=1)[:, None, None] * np.diag(il2)

        Rs = (Xs[:, None, :] - Xs[None, :, :]) * il2  # (M, M, d)
        return Rs, D, DKD, weighted_d2k

    def entropy_hessian(self, lin: Linearization) -> np.ndarray:
        """d^2 log det(Sigma(X*) + sn2 I) / dX*^2 at the linearisation's inputs, shape (M, d, M, d).

        With A = Sigma + sn2 I, B = A^-1 and dA/dx_ic = e_i a^T + a e_i^T (only row and column i
        depend on x_i), d^2 log|A| = tr(B d^2 A) - tr(B dA_p B dA_q), where
        tr(B dA_p B dA_q) = 2 [(B a_p)_j (B a_q)_i + B_ij a_p^T B a_q]  for p = (i, c), q = (j, c')."""
        Xs, Ksx, Kss, Wt, B = lin.kernels
        il2 = self._inv_l2
        m, d = Xs.shape
        idx = np.arange(m)
        Rs, D, DKD, weighted_d2k = self._second_derivatives(lin)
        # a_(ic)_j = d Kss_ij / d x_ic - D_ic^T K^-1 k_j
        a = -np.transpose(Kss[:, :, None] * Rs, (0, 2, 1)) - (D.reshape(m * d, -1) @ Wt.T).reshape(m, d, m)
        Ba = a @ B  # (M, d, M): (B a_(ic))_k
        aBa = (a.reshape(m * d, m) @ Ba.reshape(m * d, m).T).reshape(m, d, m, d)
        second = Ba[:, :, :, None] * np.transpose(Ba, (2, 0, 1))[:, None, :, :] + B[:, None, :, None] * aBa
        # tr(B d^2 A): the cross terms d^2 A_ij / dx_ic dx_jc' (i != j), k(x_i, x_j) (1/l^2 - r r^T) ...
        RR = Rs[:, :, :, None] * Rs[:, :, None, :]  # (M, M, d, d)
        cross = Kss[:, :, None, None] * (np.diag(il2) - RR)
        cross[idx, idx] = 0.0
        first = 2.0 * B[:, None, :, None] * (np.transpose(cross, (0, 2, 1, 3)) - DKD)
        # ... and the blocks d^2 A_il / dx_i^2 of each row i: k(x_i, x_l) (r r^T - 1/l^2) and the posterior part
        BK = B * Kss
        BK[idx, idx] = 0.0
        kss_d2 = np.tensordot(BK, RR, axes=([1], [1]))[idx, idx] - BK.sum(axis=1)[:, None, None] * np.diag(il2)
        first[idx, :, idx, :] += 2.0 * kss_d2 - 2.0 * weighted_d2k(B @ Wt)
        return first - 2.0 * second

    def var_hessian(self, lin: Linearization) -> np.ndarray:
        """d^2 Sigma_ii / dx_i^2 at each linearisation input, shape (M, d, d):
        -2 [sum_n (K^-1 k_i)_n d^2 k(x_i, x_n) / dx_i^2 + D_i^T K^-1 D_i]."""
        m = lin.mean.shape[0]
        _, _, DKD, weighted_d2k = self._second_derivatives(lin)
        return -2.0 * (weighted_d2k(lin.kernels[3]) + DKD[np.arange(m), :, np.arange(m), :])
