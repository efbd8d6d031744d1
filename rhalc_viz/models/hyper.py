"""Hyperparameters of the squared-exponential ARD kernel and their fit (docs/modelling.md,
"Hyperparameter fits").

    k(x, x') = sf2 * exp(-0.5 * sum_c ((x_c - x'_c) / l_c)^2),   y = f(x) + e,  e ~ N(0, sn2)

Hyperparameters live in log space, theta = [log l_1 .. log l_d, log sf2, log sn2], and are fitted
by maximising the log marginal likelihood (RW2006 eq. 5.8) with its analytic gradient (eq. 5.9).
The factorisations are LAPACK's own triangular routines (`scipy.linalg.lapack`: dpotrf, dpotrs,
dpotri, dtrtri), which do a third to a half of the work of a general inverse. Calls that mix them
with numpy's products run under `one_blas_thread`: numpy's and scipy's separate OpenBLAS pools, each
at two threads, contended 10-30x slower on 2 cores.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.optimize
from scipy.linalg import lapack

from ..threads import one_blas_thread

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
        scale on which the modelled function can vary (docs/modelling.md, "Hyperparameter fits")."""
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


def se_kernel(r2, signal_var, exp=np.exp):
    """The SE kernel as a function of the squared scaled distance r2 = sum_c ((x_c - x'_c) / l_c)^2:

        k = sf2 * exp(-r2 / 2)

    Works on whatever `exp` works on: numpy arrays by default, CasADi expressions with
    `exp=casadi.exp` (the benchmark's IPOPT peer, rhalc_viz/experiments/bench/ipopt.py)."""
    return signal_var * exp(-0.5 * r2)


def sq_dist(Za: np.ndarray, Zb: np.ndarray) -> np.ndarray:
    """r2[i, j] = |a_i - b_j|^2 for rows already divided by the length scales, by the expansion
    |a|^2 - 2 a.b + |b|^2 (5x faster than differences at N = 150), clipped at 0 against roundoff."""
    a = np.einsum("ic,ic->i", Za, Za)
    b = np.einsum("ic,ic->i", Zb, Zb)
    return np.maximum(a[:, None] - 2.0 * (Za @ Zb.T) + b[None, :], 0.0)


def _sq_dist_direct(Za: np.ndarray, Zb: np.ndarray) -> np.ndarray:
    """`sq_dist` by direct differences: exact zeros on the diagonal (the small M x M query blocks)."""
    D = Za[:, None, :] - Zb[None, :, :]
    return np.einsum("ijc,ijc->ij", D, D)


def _tril_inv(L: np.ndarray) -> np.ndarray:
    """L^-1 for lower-triangular L with a nonzero diagonal (LAPACK dtrtri, N^3/3 flops)."""
    if L.size == 0:
        return L.copy()
    Linv, info = lapack.dtrtri(L, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"triangular inverse failed (dtrtri info {info})")
    return Linv


def _cholesky(A: np.ndarray) -> np.ndarray | None:
    """The lower Cholesky factor of SPD A (upper triangle zero), or None where A is not numerically
    positive definite."""
    L, info = lapack.dpotrf(A, lower=1, clean=1)
    return L if info == 0 else None


def _jittered_cholesky(Kf: np.ndarray, sn2: float, sf2: float) -> tuple[np.ndarray, float]:
    """Lower Cholesky factor of Kf + (sn2 + jitter) I with the smallest jitter of the ladder."""
    n = Kf.shape[0]
    for rel in _JITTER_LADDER:
        jitter = rel * sf2
        K = Kf.copy()
        K.flat[:: n + 1] += sn2 + jitter
        L = _cholesky(K)
        if L is not None:
            return L, jitter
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


@one_blas_thread
def log_marginal_likelihood(theta, X, y) -> tuple[float, np.ndarray]:
    """log p(y | X, theta) and its gradient w.r.t. theta = `GPParams.to_log()`.

    LML = -1/2 y^T K^-1 y - 1/2 log|K| - N/2 log 2 pi                    (RW2006 eq. 5.8)
    dLML/dtheta_j = 1/2 tr((alpha alpha^T - K^-1) dK/dtheta_j)           (RW2006 eq. 5.9)
    If K is not numerically positive definite the smallest jitter of the ladder is added and held
    constant; if none works `GPNumericalError` is raised.
    """
    params = GPParams.from_log(theta)
    X, y = _check_data(X, y, params.dim)
    return _lml(params.length_scales, params.signal_var, params.noise_var, X, y)


def _lml(length_scales: np.ndarray, sf2: float, sn2: float, X: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray]:
    """`log_marginal_likelihood` on checked data, at hyperparameters taken as valid (the fit's inner
    loop stays in its box): K^-1 from the Cholesky factor (dpotri), no other inverse."""
    n = X.shape[0]
    Z = X / length_scales
    Kf = se_kernel(sq_dist(Z, Z), sf2)
    L, _ = _jittered_cholesky(Kf, sn2, sf2)
    alpha, _ = lapack.dpotrs(L, y, lower=1)
    Kinv, info = lapack.dpotri(L, lower=1)
    if info != 0:
        raise GPNumericalError(f"the inverse of K from its Cholesky factor failed (dpotri info {info}); {_FIX_HINT}.")
    # dpotri fills the lower triangle and leaves the upper one as L's (zero): add the transpose and
    # halve the doubled diagonal (exact in binary)
    Kinv = Kinv + Kinv.T
    Kinv.flat[:: n + 1] *= 0.5
    lml = -0.5 * float(y @ alpha) - float(np.log(L.diagonal()).sum()) - 0.5 * n * _LOG_2PI
    R = np.outer(alpha, alpha)
    R -= Kinv
    R *= Kf
    # dKf/dlog l_c = Kf o (z_nc - z_mc)^2; sum_nm R_nm (z_nc - z_mc)^2 = 2 (rs . z_c^2 - z_c . R z_c)
    grad_l = R.sum(axis=1) @ (Z * Z) - np.einsum("nc,nc->c", Z, R @ Z)
    grad_sf2 = 0.5 * R.sum()
    grad_sn2 = 0.5 * sn2 * (float(alpha @ alpha) - np.trace(Kinv))
    return lml, np.concatenate([grad_l, [grad_sf2, grad_sn2]])


def _fit_data(X, y) -> tuple[np.ndarray, np.ndarray]:
    """Validated training data of a fit (at least one row)."""
    X = _as_float_array(X, "X")
    if X.ndim != 2:
        raise ValueError(f"X must have shape (N, d), got shape {X.shape}")
    X, y = _check_data(X, y, X.shape[1])
    if X.shape[0] == 0:
        raise ValueError("GP.fit needs at least one training point, got N=0")
    return X, y


@one_blas_thread
def fit_params(X, y, *, init: GPParams | None = None, bounds: GPBounds = GPBounds(), restarts: int = 3,
               seed: int = 0) -> GPParams:
    """The hyperparameters of highest LML (RW2006 §5.4.1) found by L-BFGS-B in log space within
    `bounds`, from the starts `GP.fit` describes."""
    X, y = _fit_data(X, y)
    dim = X.shape[1]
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
            lml, grad = _lml(np.exp(theta[:-2]), float(np.exp(theta[-2])), float(np.exp(theta[-1])), X, y)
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
    return GPParams.from_log(best.x)
