"""Calibration of the learned models: do prediction errors fall inside the predicted k-sigma regions
as often as a Gaussian says they should?

Two checks, counted per phase of a run (`Simulation`):
- one-step errors of each GP, z = (y - mu) / sqrt(var + sn2) at the applied step's inputs, with
  y the observed (noisy) increment; inside k sigma when |z| <= k, expected P = erf(k / sqrt 2);
- the propagated position uncertainty over the horizon: the true car driven open loop with the
  plan's inputs lands at p_k; with the plan's prediction mu_k and first-order covariance P_k
  (`position_covariance`), inside the k-sigma ellipse when (p_k - mu_k)^T P_k^-1 (p_k - mu_k) <= k^2,
  expected P = 1 - exp(-k^2 / 2) in two dimensions.
"""

from __future__ import annotations

import collections
import copy
import math
from statistics import NormalDist

import numpy as np

LEVELS = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)
"""The k of the k-sigma regions counted (the reliability plot's points)."""
BAND_SIGMA = 2.0
"""The region whose share `Coverage.to_dict` judges against `coverage_band`: 2 sigma."""


def expected_coverage(k: float, dim: int) -> float:
    """P(|z| <= k) for z ~ N(0, 1) (dim 1), or P(|z|^2 <= k^2) for z ~ N(0, I_2) (dim 2)."""
    if dim == 1:
        return math.erf(k / math.sqrt(2.0))
    if dim == 2:
        return 1.0 - math.exp(-0.5 * k * k)
    raise ValueError(f"dim must be 1 or 2, got {dim}")


class Coverage:
    """Counts of standardised errors inside each k-sigma region, for errors of dimension 1 or 2.

    `add` takes the squared standardised error: z^2 in one dimension, the squared Mahalanobis
    distance in two."""

    def __init__(self, dim: int) -> None:
        expected_coverage(1.0, dim)  # validates dim
        self.dim = dim
        self.n = 0
        self.inside = np.zeros(len(LEVELS), dtype=int)
        self.sum_sq = 0.0
        self._hits: list[bool] = []
        """Inside the BAND_SIGMA region, error by error; the copies `added` makes share the list and
        each reads its first n."""

    def add(self, squared: float) -> None:
        if not math.isfinite(squared):
            return
        if len(self._hits) != self.n:  # another copy of this one has counted more errors
            self._hits = self._hits[: self.n]
        self.n += 1
        self.inside += squared <= np.square(LEVELS)
        self.sum_sq += squared
        self._hits.append(squared <= BAND_SIGMA**2)

    def added(self, squared: float) -> "Coverage":
        """A copy that has counted one more error (this one may be shared, e.g. by a snapshot)."""
        new = copy.copy(self)
        new.inside = self.inside.copy()
        new.add(squared)
        return new

    def to_dict(self) -> dict:
        """{"n", "inside": {k: count}, "coverage": {k: share}, "expected": {k: share}, "mean_sq",
        "band"}; mean_sq is the mean squared standardised error, `dim` when calibrated; band judges
        the share inside BAND_SIGMA: {"sigma", "low", "high", "tau", "holds"} (`coverage_band` at
        99 %, the steps' correlation allowed for), None before the first error."""
        keys = [f"{k:g}" for k in LEVELS]
        band = None
        if self.n:
            low, high, tau = coverage_band(self._hits[: self.n], expected_coverage(BAND_SIGMA, self.dim))
            share = self.inside[LEVELS.index(BAND_SIGMA)] / self.n
            band = {"sigma": BAND_SIGMA, "low": low, "high": high, "tau": tau, "holds": bool(low <= share <= high)}
        return {
            "n": self.n,
            "inside": dict(zip(keys, self.inside.tolist())),
            "coverage": {k: (c / self.n if self.n else None) for k, c in zip(keys, self.inside.tolist())},
            "expected": {k: expected_coverage(level, self.dim) for k, level in zip(keys, LEVELS)},
            "mean_sq": self.sum_sq / self.n if self.n else None,
            "band": band,
        }


class VarianceScale:
    """Prequential recalibration of one GP's predictive variances (Dawid 1984: judge a forecaster by
    the forecasts it made before seeing each outcome).

    The maximum-likelihood hyperparameters are fitted to the data seen so far, and a GP fitted to
    weakly exciting data is overconfident where the car goes next. Every observed step gives the
    squared standardised error z^2 of a prediction the model made before it saw that step; under a
    calibrated model E z^2 = 1. The scale c is the posterior-mean-like estimate
    (prior + sum z^2 / dim) / (prior + n) over the last `window` steps, with `prior`
    pseudo-observations at 1 (dim: the errors' dimension, E z^2 = dim when calibrated), and with
    `widen_only` never below 1: the variances are only ever widened."""

    def __init__(self, window: int = 50, prior: float = 3.0, dim: int = 1, widen_only: bool = True) -> None:
        self.prior = float(prior)
        self.dim, self.widen_only = dim, widen_only
        self._squared: collections.deque = collections.deque(maxlen=window)

    def add(self, squared: float) -> None:
        """One z^2, standardised by the unscaled model's predictive variance."""
        if math.isfinite(squared):
            self._squared.append(float(squared))

    @property
    def value(self) -> float:
        c = (self.prior + sum(self._squared) / self.dim) / (self.prior + len(self._squared))
        return max(1.0, c) if self.widen_only else c


class HorizonScale:
    """Prequential recalibration of the horizon's position covariances, one factor per horizon step
    (docs/modelling.md, "Calibration"). A plan predicts p_k with the first-order covariance P_k and
    takes s_k P_k; the true car, driven open loop with the plan's inputs, gives z_k^2, the squared
    Mahalanobis distance of where it lands under P_k. The factor s_k = m_k c_k has two parts:

    - m_k = (prior + sum z_k^2 / 2) / (prior + n) over the last `window` plans, with `prior`
      pseudo-observations at 1 (E z_k^2 = 2 when P_k is right): it follows the errors' size within a
      few plans, e.g. when the first plans of a run find P_k several times too small;
    - c_k, a quantile tracker on the errors under m_k P_k: after each plan
      log c_k <- log c_k + rate (miss_k - alpha), a miss being a position outside the 2-sigma
      ellipse of s_k P_k and alpha = exp(-2) = 0.135 the calibrated share of misses (adaptive
      conformal inference: Gibbs and Candes 2021, "Adaptive conformal inference under distribution
      shift"; Angelopoulos, Candes and Tibshirani 2023, "Conformal PID control for time series
      prediction"). The errors are heavy-tailed, so m_k alone, which makes their mean right, leaves
      too many outside the ellipse.

    Summing c_k's updates, the share of misses over any T plans is
    alpha + (log c_k after them - log c_k before) / (rate T), whatever the errors do (m_k only
    rescales them, from earlier plans): each run's own ellipses hold at the calibrated rate, not only
    the pool of many runs'. s_k absorbs what the first-order propagation leaves out: errors that stay
    correlated over the steps, the inputs the true car clips and the second-order terms."""

    ALPHA = 1.0 - expected_coverage(BAND_SIGMA, 2)
    """The calibrated share of misses of the BAND_SIGMA ellipse, exp(-2)."""

    def __init__(self, rate: float = 0.3, window: int = 50, prior: float = 3.0) -> None:
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"rate must be a finite number > 0, got {rate}")
        self.rate = float(rate)
        self._window, self._prior = window, prior
        self._means: list[VarianceScale] = []
        self._log_c: list[float] = []

    def add(self, squared: np.ndarray) -> None:
        """One plan's z_k^2, k = 1..H, under the unscaled covariances P_k (NaN: not graded)."""
        for k, sq in enumerate(np.asarray(squared, dtype=float)):
            if k == len(self._means):
                self._means.append(VarianceScale(self._window, self._prior, dim=2, widen_only=False))
                self._log_c.append(0.0)
            if math.isfinite(sq):
                miss = sq > BAND_SIGMA**2 * self._factor(k)
                self._log_c[k] += self.rate * (miss - self.ALPHA)
                self._means[k].add(sq)

    def _factor(self, k: int) -> float:
        return self._means[k].value * math.exp(self._log_c[k])

    @property
    def value(self) -> tuple[float, ...]:
        """s_1, s_2, ... up to the longest horizon seen (none before the first plan)."""
        return tuple(self._factor(k) for k in range(len(self._means)))

    @property
    def tracker(self) -> tuple[float, ...]:
        """c_1, c_2, ...: the quantile tracker's part of each factor."""
        return tuple(math.exp(c) for c in self._log_c)


def step_factors(scale: tuple[float, ...], horizon: int) -> np.ndarray:
    """(horizon,) the factors `scale` (a `HorizonScale.value`) on each horizon step, 1 beyond them."""
    out = np.ones(horizon)
    n = min(horizon, len(scale))
    out[:n] = scale[:n]
    return out


def coverage_band(hits, p: float, level: float = 0.99) -> tuple[float, float, float]:
    """(low, high, tau): the `level` band around the calibrated share `p` for the share of hits (1 =
    inside the region) in one run's sequence of steps, and the variance inflation tau it allows for.

    Consecutive plans share most of their horizon and meet the same model errors, so their hits are
    correlated and the share varies tau times more than n independent steps' would (a binomial band
    for n steps is too narrow by sqrt(tau)): tau = 1 + 2 sum_l rho_l over the hits' autocorrelations
    rho_1, rho_2, ... up to the first that is not positive (Geyer 1992, Practical Markov Chain Monte
    Carlo: the initial positive sequence), at lags below n / 4. A run whose hits do not vary (all
    inside or all outside) shows no correlation: tau = 1. The band is p +- z sqrt(p (1 - p) tau / n),
    z the normal quantile of (1 + level) / 2."""
    h = np.asarray(hits, dtype=float).reshape(-1)
    n = h.size
    if n == 0:
        raise ValueError("coverage_band needs at least one step")
    d = h - h.mean()
    var = float(d @ d)
    tau = 1.0
    if var > 0:
        for lag in range(1, n // 4):
            rho = float(d[:-lag] @ d[lag:]) / var
            if rho <= 0:
                break
            tau += 2.0 * rho
    half = NormalDist().inv_cdf(0.5 + 0.5 * level) * math.sqrt(p * (1.0 - p) * tau / n)
    return p - half, p + half, tau


def one_step_squared(models, xp: np.ndarray, observed) -> dict[str, float]:
    """{gp name: z^2} of one step: the observed increments (dx, dy, dtheta) against each GP's
    prediction at the step's x_p row (GP_theta reads its x_a columns), noise included."""
    out = {}
    for name, gp, x, y in zip(("gp_x", "gp_y", "gp_theta"), models, (xp, xp, xp[2:]), observed):
        var = float(gp.var(x)[0]) + gp.params.noise_var
        out[name] = (float(y) - float(gp.mean(x)[0])) ** 2 / max(var, 1e-300)
    return out


def horizon_squared(true_positions: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """(H,) squared Mahalanobis distances of the true positions (H, 2) from the predicted ones
    (H, 2) under the covariances (H, 2, 2); a singular covariance is regularised by 1e-12 m^2."""
    e = np.asarray(true_positions, float) - np.asarray(mean, float)
    P = np.asarray(cov, float) + 1e-12 * np.eye(2)
    return np.einsum("ki,ki->k", e, np.linalg.solve(P, e[..., None])[..., 0])


def pooled(blocks: list[dict]) -> dict | None:
    """Pool `Coverage.to_dict` results (e.g. over seeds): summed counts, their shares, the expected
    shares; None when there is nothing."""
    blocks = [b for b in blocks if b and b.get("n")]
    if not blocks:
        return None
    n = sum(b["n"] for b in blocks)
    keys = list(blocks[0]["inside"])
    inside = {k: sum(b["inside"][k] for b in blocks) for k in keys}
    return {
        "n": n,
        "inside": inside,
        "coverage": {k: inside[k] / n for k in keys},
        "expected": blocks[0]["expected"],
        "mean_sq": sum(b["mean_sq"] * b["n"] for b in blocks) / n,
    }
