"""Zero-mean GP regression with a squared-exponential ARD kernel (DESIGN §2).

    k(x, x') = sf2 * exp(-0.5 * sum_c ((x_c - x'_c) / l_c)^2),   y = f(x) + e,  e ~ N(0, sn2)

Hyperparameters live in log space, theta = [log l_1 .. log l_d, log sf2, log sn2], and are fitted
by maximising the log marginal likelihood (RW2006 eq. 5.8) with its analytic gradient (eq. 5.9).
At these sizes (N <= ~300 training points, M = 5..20 query points) Python call overhead dominates,
so `GP` factorises once and the query methods use a handful of numpy calls each (DESIGN §7).
Only numpy.linalg is used: alternating calls into numpy's and scipy's separate OpenBLAS thread
pools (e.g. np.linalg.cholesky then scipy.linalg.solve_triangular) ran ~10-30x slower on 2 cores.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.optimize

__all__ = [
    "GP",
    "GPBounds",
    "GPNumericalError",
    "GPParams",
    "Linearization",
    "log_marginal_likelihood",
]

_LOG_2PI = float(np.log(2.0 * np.pi))
# Jitter ladder, relative to sf2: exact first, then 1e-10 .. 1e-4 (RW2006 §A.4 / sklearn's "alpha").
_JITTER_LADDER = (0.0,) + tuple(10.0**k for k in range(-10, -3))

_FIX_HINT = (
    "raise the noise_var lower bound (GPBounds.noise_var or GPParams.noise_var), remove duplicate "
    "inputs, or rescale the data (inputs to unit range, outputs to unit variance)"
)


class GPNumericalError(RuntimeError):
    """The kernel matrix could not be factorised, or no hyperparameter fit succeeded."""


@dataclasses.dataclass(frozen=True, eq=False)
class GPParams:
    """Hyperparameters of the SE-ARD kernel plus Gaussian noise, in natural (not log) units."""

    length_scales: np.ndarray
    """Length scale per input dimension, shape (d,), all > 0."""
    signal_var: float
    """Signal variance sf2 = k(x, x), > 0."""
    noise_var: float
    """Observation noise variance sn2, > 0."""

    def __post_init__(self) -> None:
        ls = np.array(self.length_scales, dtype=float).reshape(-1)
        if ls.size == 0 or not np.all(np.isfinite(ls)) or np.any(ls <= 0):
            raise ValueError(
                f"GPParams: length_scales must be a non-empty vector of finite positive numbers, "
                f"got {self.length_scales!r}"
            )
        for name in ("signal_var", "noise_var"):
            val = float(getattr(self, name))
            if not (np.isfinite(val) and val > 0):
                raise ValueError(f"GPParams: {name} must be finite and > 0, got {val}")
            object.__setattr__(self, name, val)
        ls.setflags(write=False)
        object.__setattr__(self, "length_scales", ls)

    @property
    def dim(self) -> int:
        """Input dimension d."""
        return self.length_scales.size

    def to_log(self) -> np.ndarray:
        """theta = [log l_1 .. log l_d, log sf2, log sn2]."""
        return np.concatenate([np.log(self.length_scales), [np.log(self.signal_var), np.log(self.noise_var)]])

    @classmethod
    def from_log(cls, theta) -> GPParams:
        """Inverse of `to_log`."""
        theta = np.asarray(theta, dtype=float).reshape(-1)
        if theta.size < 3:
            raise ValueError(f"GPParams.from_log: theta needs d + 2 >= 3 entries, got {theta.size}")
        return cls(np.exp(theta[:-2]), float(np.exp(theta[-2])), float(np.exp(theta[-1])))

    @classmethod
    def default(cls, dim: int) -> GPParams:
        """Start for a fit on inputs of unit scale: l = 1, sf2 = 0.1, sn2 = 1e-4."""
        return cls(np.ones(int(dim)), 0.1, 1e-4)


@dataclasses.dataclass(frozen=True)
class GPBounds:
    """Box for the hyperparameter fit, in natural units; the optimiser works on their logs."""

    length_scale: tuple = (1e-2, 1e2)
    """(low, high) for every length scale (default 1e-2 .. 1e2: inputs of roughly unit range), or
    one (low, high) pair per input dimension (`for_ranges`)."""
    signal_var: tuple[float, float] = (1e-6, 1e2)
    """(low, high) for sf2: 1e-6 .. 1e2, outputs of up to ~10 in standard deviation."""
    noise_var: tuple[float, float] = (1e-8, 1e-1)
    """(low, high) for sn2: the floor of 1e-8 keeps K + sn2 I factorisable."""

    def __post_init__(self) -> None:
        ls = np.array(self.length_scale, dtype=float)
        if not (ls.shape == (2,) or (ls.ndim == 2 and ls.shape[1] == 2 and len(ls) > 0)):
            raise ValueError(
                f"GPBounds: length_scale must be (low, high) or one such pair per input, got {self.length_scale!r}"
            )
        object.__setattr__(self, "length_scale", tuple(map(tuple, ls.tolist())) if ls.ndim == 2 else tuple(ls.tolist()))
        rows = [("length_scale", r) for r in ls.reshape(-1, 2)] + [("signal_var", self.signal_var), ("noise_var", self.noise_var)]
        for name, (lo, hi) in rows:
            lo, hi = float(lo), float(hi)
            if not (0 < lo <= hi < np.inf):
                raise ValueError(
                    f"GPBounds: {name} must be (low, high) with 0 < low <= high < inf, got {(lo, hi)}"
                )

    @classmethod
    def for_ranges(cls, widths, shortest: float = 0.2, longest: float = 100.0, **kwargs) -> GPBounds:
        """Length scales between `shortest` and `longest` times each input's range `widths`.

        The floor rules out optima that interpolate the noise with wiggles much shorter than the
        scale on which the modelled function can vary (docs/modelling.md, "Hyperparameter bounds")."""
        widths = np.asarray(widths, dtype=float).reshape(-1)
        if widths.size == 0 or not np.all(np.isfinite(widths)) or np.any(widths <= 0):
            raise ValueError(f"GPBounds.for_ranges: widths must be positive and finite, got {widths!r}")
        return cls(tuple((shortest * w, longest * w) for w in widths), **kwargs)

    def log_box(self, dim: int) -> np.ndarray:
        """Bounds on theta, shape (d + 2, 2)."""
        per_dim = np.ndim(self.length_scale) == 2
        if per_dim and len(self.length_scale) != dim:
            raise ValueError(f"GPBounds has length-scale bounds for {len(self.length_scale)} inputs, the data have {dim}")
        rows = list(self.length_scale) if per_dim else [self.length_scale] * dim
        return np.log(np.array(rows + [self.signal_var, self.noise_var], dtype=float))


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
    """(X*, K(X*, X), K(X*, X*), K(X*, X) K^-1), reused by `GP.quadratic_form_grad`."""


# ----------------------------------------------------------------------------- helpers


def _as_float_array(a, name: str) -> np.ndarray:
    try:
        return np.asarray(a, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric, got {type(a).__name__}: {exc}") from None


def _check_data(X, y, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Validated copies of training data: X (N, d), y (N,)."""
    X = _as_float_array(X, "X")
    y = _as_float_array(y, "y")
    if X.ndim != 2 or X.shape[1] != dim:
        raise ValueError(f"X must have shape (N, {dim}) to match {dim} length scales, got shape {X.shape}")
    if y.ndim == 2 and y.shape[1] == 1:
        y = y[:, 0]
    if y.ndim != 1:
        raise ValueError(f"y must have shape (N,), got shape {y.shape}")
    if X.shape[0] != y.shape[0]:
        raise ValueError(
            f"X and y have mismatched lengths: X has {X.shape[0]} rows, y has {y.shape[0]} entries"
        )
    if not np.all(np.isfinite(X)):
        bad = np.flatnonzero(~np.isfinite(X).all(axis=1))
        raise ValueError(f"X contains NaN or inf (rows {bad.tolist()[:5]})")
    if not np.all(np.isfinite(y)):
        raise ValueError(f"y contains NaN or inf (entries {np.flatnonzero(~np.isfinite(y)).tolist()[:5]})")
    X, y = X.copy(), y.copy()
    X.setflags(write=False)
    y.setflags(write=False)
    return X, y


def _se(Za: np.ndarray, Zb: np.ndarray, sf2: float) -> np.ndarray:
    """SE kernel on inputs already divided by the length scales, by direct differences (small M)."""
    D = Za[:, None, :] - Zb[None, :, :]
    return sf2 * np.exp(-0.5 * np.einsum("ijc,ijc->ij", D, D))


def _se_gram(Za: np.ndarray, Zb: np.ndarray, sf2: float) -> np.ndarray:
    """SE kernel on scaled inputs via |a - b|^2 = |a|^2 + |b|^2 - 2 a.b (5x faster at N = 150)."""
    a = np.einsum("ic,ic->i", Za, Za)
    b = np.einsum("ic,ic->i", Zb, Zb)
    return sf2 * np.exp(np.minimum(Za @ Zb.T - 0.5 * a[:, None] - 0.5 * b[None, :], 0.0))


def _tril_inv(L: np.ndarray) -> np.ndarray:
    """L^-1 for lower-triangular L (numpy has no triangular solver; see the module docstring)."""
    return np.tril(np.linalg.inv(L))


def _jittered_cholesky(Kf: np.ndarray, sn2: float, sf2: float) -> tuple[np.ndarray, float]:
    """Lower Cholesky factor of Kf + (sn2 + jitter) I with the smallest jitter of the ladder."""
    n = Kf.shape[0]
    for rel in _JITTER_LADDER:
        jitter = rel * sf2
        K = Kf.copy()
        K.flat[:: n + 1] += sn2 + jitter
        try:
            return np.linalg.cholesky(K), jitter
        except np.linalg.LinAlgError:
            continue
    raise GPNumericalError(
        f"Cholesky of K + noise_var*I failed even with jitter {_JITTER_LADDER[-1]:g}*signal_var "
        f"(N={n}, signal_var={sf2:.3g}, noise_var={sn2:.3g}); {_FIX_HINT}."
    )


def _logdet_and_inverse(A: np.ndarray) -> tuple[float, np.ndarray]:
    """log det A and A^-1 for a small SPD matrix, via Cholesky (eigh with clipping as roundoff guard)."""
    try:
        Lc = np.linalg.cholesky(A)
    except np.linalg.LinAlgError:
        w, Q = np.linalg.eigh(A)
        w = np.maximum(w, np.finfo(float).eps * max(np.abs(w).max(), np.finfo(float).tiny))
        return float(np.log(w).sum()), (Q / w) @ Q.T
    return 2.0 * float(np.log(Lc.diagonal()).sum()), np.linalg.inv(A)


# ----------------------------------------------------------------------------- LML


def log_marginal_likelihood(theta, X, y) -> tuple[float, np.ndarray]:
    """log p(y | X, theta) and its gradient w.r.t. theta = `GPParams.to_log()`.

    LML = -1/2 y^T K^-1 y - 1/2 log|K| - N/2 log 2 pi                    (RW2006 eq. 5.8)
    dLML/dtheta_j = 1/2 tr((alpha alpha^T - K^-1) dK/dtheta_j)           (RW2006 eq. 5.9)
    If K is not numerically positive definite the smallest jitter of the ladder is added and held
    constant; if none works `GPNumericalError` is raised.
    """
    params = GPParams.from_log(theta)
    X, y = _check_data(X, y, params.dim)
    n = X.shape[0]
    sf2, sn2 = params.signal_var, params.noise_var
    Z = X / params.length_scales
    Kf = _se_gram(Z, Z, sf2)
    L, _ = _jittered_cholesky(Kf, sn2, sf2)
    Linv = _tril_inv(L)
    Kinv = Linv.T @ Linv
    alpha = Kinv @ y
    lml = -0.5 * float(y @ alpha) - float(np.log(L.diagonal()).sum()) - 0.5 * n * _LOG_2PI
    R = (np.outer(alpha, alpha) - Kinv) * Kf
    # dKf/dlog l_c = Kf o (z_nc - z_mc)^2; sum_nm R_nm (z_nc - z_mc)^2 = 2 (rs . z_c^2 - z_c . R z_c)
    grad_l = R.sum(axis=1) @ (Z * Z) - np.einsum("nc,nc->c", Z, R @ Z)
    grad_sf2 = 0.5 * R.sum()
    grad_sn2 = 0.5 * sn2 * (float(alpha @ alpha) - np.trace(Kinv))
    return lml, np.concatenate([grad_l, [grad_sf2, grad_sn2]])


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
        L, jitter = _jittered_cholesky(_se_gram(Z, Z, params.signal_var), params.noise_var, params.signal_var)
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
        X = _as_float_array(X, "X")
        if X.ndim != 2:
            raise ValueError(f"X must have shape (N, d), got shape {X.shape}")
        dim = X.shape[1]
        X, y = _check_data(X, y, dim)
        if X.shape[0] == 0:
            raise ValueError("GP.fit needs at least one training point, got N=0")
        if restarts < 0:
            raise ValueError(f"restarts must be >= 0, got {restarts}")
        init = GPParams.default(dim) if init is None else init
        if init.dim != dim:
            raise ValueError(f"init has {init.dim} length scales but X has {dim} columns")
        box = bounds.log_box(dim)
        rng = np.random.default_rng(seed)
        y_var = max(float(np.var(y)), 1e-12)
        fresh = np.concatenate([np.log(np.maximum(X.std(axis=0), 1e-6)), [np.log(y_var), np.log(1e-2 * y_var)]])
        starts = [init.to_log()]
        if restarts:
            starts += [fresh, *(fresh + rng.normal(size=(restarts - 1, dim + 2)))]
        starts = [np.clip(x0, box[:, 0], box[:, 1]) for x0 in starts]

        def neg_lml(theta):
            try:
                lml, grad = log_marginal_likelihood(theta, X, y)
            except GPNumericalError:
                return np.inf, np.zeros_like(theta)
            return -lml, -grad

        best, failures = None, []
        for x0 in starts:
            try:
                res = scipy.optimize.minimize(neg_lml, x0, jac=True, method="L-BFGS-B", bounds=box)
            except (ValueError, np.linalg.LinAlgError, FloatingPointError) as exc:
                failures.append(repr(exc))
                continue
            if np.isfinite(res.fun) and np.all(np.isfinite(res.x)) and (best is None or res.fun < best.fun):
                best = res
            elif not np.isfinite(res.fun):
                failures.append(res.message)
        if best is None:
            raise GPNumericalError(
                f"GP.fit: all {len(starts)} starts failed (N={X.shape[0]}, d={dim}): {failures[:3]}; "
                f"{_FIX_HINT}."
            )
        return cls(X, y, GPParams.from_log(best.x))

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
        K12 = _se_gram(self._Z, Zn, p.signal_var)
        C = _se_gram(Zn, Zn, p.signal_var)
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
        """K(X*, X), shape (M, N), by the expansion |a - b|^2 = |a|^2 + |b|^2 - 2 a.b."""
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
        S = _se(Zs, Zs, self._params.signal_var) - Vt @ Vt.T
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
            Xs, Ksx, Kss, Wt = lin.kernels
        else:
            Xs = self._inputs(Xs)
            Zs = Xs * self._inv_l
            Ksx = self._kcross(Zs)
            Kss = _se(Zs, Zs, self._params.signal_var)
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
        Kss = _se(Zs, Zs, sf2)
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
            kernels=(Xs, Ksx, Kss, Wt),
        )
