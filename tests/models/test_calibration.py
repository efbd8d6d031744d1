"""`HorizonScale` corrects a planted miscalibration and holds the calibrated share of misses whatever
the errors do; `coverage_band`, the band for one run's share of hits, allows for hits correlated over
steps and still flags a miscalibrated forecaster."""

import numpy as np
import pytest
from scipy.signal import lfilter
from scipy.stats import binom

from rhalc_viz.models.calibration import HorizonScale, coverage_band, expected_coverage

P = expected_coverage(2.0, 2)
"""The calibrated share inside the 2-sigma ellipse, 0.865."""


def _hits(rng, n: int, rho: float, scale: float) -> np.ndarray:
    """One run of a forecaster whose 2-D errors are AR(1) with unit marginal variance (consecutive
    steps correlated by rho), `scale` times what it predicts: inside its 2-sigma ellipse or not."""
    noise = rng.normal(size=(n + 100, 2)) * np.sqrt(1.0 - rho**2)
    errors = lfilter([1.0], [1.0, -rho], noise, axis=0)[100:]  # 100 steps of burn-in: stationary
    return np.sum((scale * errors) ** 2, axis=1) <= 4.0


def _rejected(rng, runs: int, n: int, rho: float, scale: float = 1.0) -> tuple[float, float]:
    """The share of runs outside the binomial 99 % band for n independent steps, and outside
    `coverage_band`'s."""
    low, high = binom.interval(0.99, n, P)
    binomial = widened = 0
    for _ in range(runs):
        hits = _hits(rng, n, rho, scale)
        binomial += not low <= hits.sum() <= high
        lo, hi, _ = coverage_band(hits, P)
        widened += not lo <= hits.mean() <= hi
    return binomial / runs, widened / runs


@pytest.mark.parametrize("true_over_predicted", [3.0, 0.3])
def test_the_horizon_scale_corrects_a_planted_miscalibration(true_over_predicted):
    """Covariances 3x too small (0.3x: too large) at every step of a 2-step horizon: the scale finds
    the ratio r (for Gaussian errors the 2-sigma ellipse of s P misses at the rate alpha exactly when
    s = r), and each plan graded under the scale fitted on the plans before it holds 0.865 of the
    positions once the window is full (unscaled: 0.49 and 1.00)."""
    rng = np.random.default_rng(4)
    scale, factors, inside = HorizonScale(), [], []
    for _ in range(300):
        squared = true_over_predicted * np.sum(rng.normal(size=(2, 2)) ** 2, axis=1)  # chi^2_2 times the ratio
        factors.append(np.array(scale.value) if scale.value else np.ones(2))
        inside.append(squared / factors[-1] <= 4.0)
        scale.add(squared)
    # the tracker moves by up to rate = 0.3 in log a plan, so its factor wanders about r
    np.testing.assert_allclose(np.exp(np.mean(np.log(factors[50:]), axis=0)), true_over_predicted, rtol=0.2)
    np.testing.assert_allclose(np.mean(inside[50:], axis=0), P, atol=0.03)


@pytest.mark.parametrize("rate", [0.05, 0.3, 1.0])
def test_each_runs_share_of_misses_is_calibrated_whatever_the_errors_do(rate):
    """The quantile tracker's guarantee, on errors that no fixed scale fits (a spread that drifts
    over two orders of magnitude, heavy tails, a stretch of outliers): over any T plans the share of
    misses is alpha + (log c_T - log c_0) / (rate T); and with the scores under the mean part,
    |log(z^2 / (4 m))| <= B, log c stays within B + rate of 0, so that share is within
    2 (B + rate) / (rate T) of alpha."""
    rng = np.random.default_rng(5)
    T = 2000
    spread = np.exp(np.linspace(-2.5, 2.5, T) + np.sin(np.arange(T) / 40.0))
    squared = spread * rng.standard_t(3, size=T) ** 2 + 1e-3  # heavy-tailed, bounded away from 0
    squared[1700:1760] *= 50.0  # a stretch the model knew nothing about
    scale, missed, means, logs = HorizonScale(rate), [], [], [0.0]
    for sq in squared:
        factor = scale.value[0] if scale.value else 1.0
        missed.append(sq > 4.0 * factor)
        means.append(factor / (scale.tracker[0] if scale.tracker else 1.0))
        scale.add(np.array([sq]))
        logs.append(np.log(scale.tracker[0]))
    missed, logs = np.array(missed), np.array(logs)
    alpha = 1.0 - P
    B = np.max(np.abs(np.log(squared / (4.0 * np.array(means)))))
    assert np.max(np.abs(logs)) <= B + rate
    for t0, t1 in ((0, T), (0, 100), (500, 900), (1500, T)):
        share = np.mean(missed[t0:t1])
        assert share == pytest.approx(alpha + (logs[t1] - logs[t0]) / (rate * (t1 - t0)), abs=1e-12)
        assert abs(share - alpha) <= 2 * (B + rate) / (rate * (t1 - t0))


def test_tau_of_repeated_blocks():
    # each independent hit repeated 5 times: the share varies 5 times more than n independent hits'
    hits = np.repeat(np.random.default_rng(0).random(4000) < P, 5)
    assert coverage_band(hits, P)[2] == pytest.approx(5.0, rel=0.1)


def test_independent_steps_keep_the_binomial_rate():
    binomial, widened = _rejected(np.random.default_rng(1), 600, 200, rho=0.0)
    assert binomial < 0.03 and widened < 0.03  # 1 % expected of each (0.5 and 0.8 % here)


def test_correlated_calibrated_runs_pass():
    # a calibrated forecaster whose errors persist over steps: the binomial band rejects it often
    binomial, widened = _rejected(np.random.default_rng(2), 300, 350, rho=0.9)
    assert widened < 0.06
    assert binomial > 3 * max(widened, 0.02)


@pytest.mark.parametrize("scale", [0.7, 1.4])
def test_correlated_miscalibrated_runs_are_flagged(scale):
    # ellipses too wide (errors 0.7 of the predicted: 98 % inside) or too narrow (1.4: 64 % inside)
    _, widened = _rejected(np.random.default_rng(3), 200, 300, rho=0.9, scale=scale)
    assert widened > 0.5


def test_needs_steps():
    with pytest.raises(ValueError, match="at least one step"):
        coverage_band([], P)


def test_a_coverage_judges_its_own_errors_in_order():
    """`Coverage.to_dict`'s band is `coverage_band` over the 2-sigma hits in the order the errors came,
    for every copy `added` made: a snapshot's copy keeps its own count, and a second copy made from
    the same one does not see the first copy's later errors."""
    from rhalc_viz.models.calibration import Coverage

    squared = np.tile([0.5, 0.5, 9.0, 9.0, 0.5], 16)  # inside, inside, outside, outside, inside, ...
    chain = [Coverage(2)]
    for sq in squared:
        chain.append(chain[-1].added(float(sq)))
    assert squared[40] < 4.0
    branch = chain[40].added(100.0)  # outside where the chain's 41st error was inside
    for n in (40, 80):
        band = chain[n].to_dict()["band"]
        hits = squared[:n] <= 4.0
        low, high, tau = coverage_band(hits, P)
        assert (band["low"], band["high"], band["tau"]) == pytest.approx((low, high, tau))
        assert band["holds"] == (low <= hits.mean() <= high)
    own, the_chains = np.append(squared[:40] <= 4.0, False), squared[:41] <= 4.0
    assert coverage_band(own, P)[2] != pytest.approx(coverage_band(the_chains, P)[2])  # the check can tell
    assert branch.to_dict()["band"]["tau"] == pytest.approx(coverage_band(own, P)[2])
    assert Coverage(2).to_dict()["band"] is None
