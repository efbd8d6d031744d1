"""Models whose numbers can be trusted: GP inputs that carry the acceleration, fits that keep the best
optimum within physical bounds, variance scaling, and the calibration counts."""

import math

import numpy as np
import pytest

from rhalc_viz.car import (
    CarParams,
    feature_speed,
    features_p,
    slip_angle,
    step,
    true_increments,
)
from rhalc_viz.models.calibration import (
    LEVELS,
    Coverage,
    HorizonScale,
    VarianceScale,
    expected_coverage,
    horizon_squared,
    pooled,
)
from rhalc_viz.models.dynamics import Dataset, DynamicsModels, fit_bounds
from rhalc_viz.models.gp import GP, GPBounds, GPParams

CAR = CarParams()
DT = 0.2


def random_steps(rng, n):
    """Random states (heading, speed) and admissible inputs, and the true car's increments."""
    theta = rng.uniform(-np.pi, np.pi, n)
    v = rng.uniform(0.0, CAR.v_max, n)
    a = np.clip(rng.uniform(CAR.a_min, CAR.a_max, n), (CAR.v_min - v) / DT, (CAR.v_max - v) / DT)
    alpha = rng.uniform(CAR.steer_min, CAR.steer_max, n)
    x0 = np.column_stack([np.zeros(n), np.zeros(n), theta, v])
    x1 = step(x0, np.column_stack([a, alpha]), DT, CAR, substeps=50)
    return theta, v, a, alpha, x1 - x0


# ----------------------------------------------------------------------------- GP inputs


def test_mid_speed_makes_the_increments_functions_of_the_gp_inputs(rng):
    """dtheta = v_mid dt sin(beta) / l_r exactly; dx, dy as at a = 0 with v = v_mid to ~1e-6 m,
    while leaving the acceleration out (the paper's inputs) misses it by centimetres."""
    theta, v, a, alpha, d = random_steps(rng, 400)
    v_mid = feature_speed(v, a, DT, "mid-speed")
    np.testing.assert_allclose(v_mid, v + 0.5 * DT * a)
    np.testing.assert_allclose(d[:, 2], v_mid * DT * np.sin(slip_angle(alpha, CAR)) / CAR.l_r, atol=1e-12)
    for inputs, small in (("mid-speed", True), ("paper", False)):
        xp = features_p(theta, feature_speed(v, a, DT, inputs), alpha)
        dx, dy, dth = true_increments(xp, DT, CAR, substeps=50)
        err = np.abs(np.column_stack([dx, dy, dth]) - d[:, :3]).max(axis=0)
        if small:
            assert err[0] < 2e-6 and err[1] < 2e-6 and err[2] < 1e-12
        else:
            assert err.min() > 1e-2


def test_dataset_records_its_input_set(tmp_path, rng):
    theta, v, a, alpha, d = random_steps(rng, 5)
    data = Dataset.empty("paper")
    for k in range(5):
        row = data.features(np.array([0.0, 0.0, theta[k], v[k]]), np.array([a[k], alpha[k]]), DT)
        data = data.append(row, *d[k, :3], collected=True)
    np.testing.assert_allclose(data.xp[:, 2], v)
    data.save(tmp_path / "d.npz")
    back = Dataset.load(tmp_path / "d.npz")
    assert back.input_set == "paper" and back.subset([0, 1]).input_set == "paper"
    with np.load(tmp_path / "d.npz") as z:  # the keys keep their meaning
        assert sorted(z.files) == ["collected", "dtheta", "dx", "dy", "inputs", "xa", "xp"]
        np.testing.assert_allclose(z["xa"], z["xp"][:, 2:])
    assert DynamicsModels.fit(back, restarts=0).input_set == "paper"
    with pytest.raises(ValueError, match="mid-speed"):
        Dataset.empty("body")


# ----------------------------------------------------------------------------- fits


def test_a_refit_never_returns_a_lower_likelihood_than_its_warm_start(rng):
    """L-BFGS-B never accepts a step that raises its objective, so a fit ends at or above the
    likelihood of its warm start (up to the rounding of one evaluation). With fresh starts it keeps the
    best start, the warm one included; but two fits are two optimiser runs, which another BLAS kernel
    can round onto paths that stop at different points within L-BFGS-B's tolerance (factr * eps =
    2.2e-9 relative per step; seen: 1.5e-6 apart at an LML of 352). So those two are compared to
    1e-7 relative, not to the last bit."""
    theta, v, a, alpha, d = random_steps(rng, 60)
    X = np.column_stack([v + 0.5 * DT * a, alpha])
    bounds = fit_bounds("gp_theta")
    box = np.exp(bounds.log_box(2))
    for trial in range(8):
        warm = GPParams(np.exp(rng.uniform(np.log(box[:2, 0]), np.log(box[:2, 1]))),
                        float(np.exp(rng.uniform(-6, 2))), float(np.exp(rng.uniform(-16, -4))))
        at_warm = GP(X, d[:, 2], warm).log_marginal_likelihood()
        for restarts in (0, 3):
            fitted = GP.fit(X, d[:, 2], init=warm, bounds=bounds, restarts=restarts, seed=trial)
            assert fitted.log_marginal_likelihood() >= at_warm - 1e-9 * max(1.0, abs(at_warm))
        alone = GP.fit(X, d[:, 2], init=warm, bounds=bounds, restarts=0).log_marginal_likelihood()
        assert fitted.log_marginal_likelihood() >= alone - 1e-7 * max(1.0, abs(alone))


def test_hyperparameters_are_fitted_on_a_bounded_subset_and_conditioned_on_all_rows(rng):
    theta, v, a, alpha, d = random_steps(rng, 80)
    data = Dataset(features_p(theta, v + 0.5 * DT * a, alpha), d[:, 0], d[:, 1], d[:, 2], np.ones(80, bool))
    models = DynamicsModels.fit(data, restarts=1, seed=3, max_rows=30)
    index = np.sort(np.random.default_rng(3).choice(80, 30, replace=False))
    sub = DynamicsModels.fit(data.subset(index), restarts=1, seed=3)
    for gp, gp_sub in zip(models, sub):
        assert gp.n == 80 and gp_sub.n == 30
        np.testing.assert_allclose(gp.params.to_log(), gp_sub.params.to_log())
    assert DynamicsModels.fit(data, restarts=1, seed=3).gp_x.params.to_log().tolist() != \
        models.gp_x.params.to_log().tolist()


def wiggle_data(n: int = 150) -> tuple[np.ndarray, np.ndarray]:
    """GP_theta's data with a wiggle of period 0.25 m/s in v added (an unmodelled effect)."""
    rng = np.random.default_rng(0)
    v, alpha = rng.uniform(0, 2, n), rng.uniform(-np.pi / 4, np.pi / 4, n)
    _, _, dth = true_increments(features_p(np.zeros(n), v, alpha), DT, CAR)
    return np.column_stack([v, alpha]), dth + 0.1 * np.sin(2 * np.pi * v / 0.25) + 1e-3 * rng.normal(size=n)


def test_physical_bounds_exclude_a_planted_noise_interpolating_optimum():
    """A wiggle of period 0.25 m/s in v (an unmodelled effect, like the acceleration that the
    paper's inputs leave out) is interpolated under the default box, with length scale ~0.17 m/s
    and a noise of ~1e-6; the bounds from the input ranges call it noise instead."""
    X, y = wiggle_data()
    planted = GPParams([0.05, 1.0], float(np.var(y)), 1e-6)
    wide = GP.fit(X, y, init=planted, bounds=GPBounds(), restarts=3)
    assert wide.params.length_scales[0] < 0.25 and wide.params.noise_var < 1e-5
    bounded = GP.fit(X, y, init=planted, bounds=fit_bounds("gp_theta"), restarts=3)
    assert bounded.params.length_scales[0] >= 0.2 * CAR.v_max * (1 - 1e-9)
    assert bounded.params.noise_var == pytest.approx(0.1**2 / 2, rel=0.3)  # the wiggle's variance


def test_bounds_per_input_and_their_errors():
    b = GPBounds.for_ranges([2.0, 0.5])
    np.testing.assert_allclose(np.exp(b.log_box(2)[:2]), [[0.4, 200.0], [0.1, 50.0]])
    with pytest.raises(ValueError, match="for 2 inputs, the data have 3"):
        b.log_box(3)
    with pytest.raises(ValueError, match="widths must be positive"):
        GPBounds.for_ranges([1.0, 0.0])
    with pytest.raises(ValueError, match="one such pair per input"):
        GPBounds(length_scale=(1.0, 2.0, 3.0))
    assert fit_bounds("gp_x").log_box(4).shape == (6, 2)


def test_scaled_gp_keeps_the_mean_and_scales_every_variance(rng):
    X = rng.uniform(-1, 1, (30, 3))
    gp = GP(X, np.sin(X).sum(axis=1), GPParams(np.array([0.7, 1.1, 0.9]), 0.5, 1e-3))
    Xs = rng.uniform(-1.5, 1.5, (6, 3))
    big = gp.scaled(2.5)
    direct = GP(X, gp.y, GPParams(gp.params.length_scales, 1.25, 2.5e-3))  # refactorised from scratch
    np.testing.assert_allclose(big.mean(Xs), gp.mean(Xs), rtol=1e-10)
    np.testing.assert_allclose(big.cov(Xs), 2.5 * gp.cov(Xs), rtol=1e-8, atol=1e-14)
    np.testing.assert_allclose(big.cov(Xs), direct.cov(Xs), rtol=1e-8, atol=1e-14)
    assert big.linearize(Xs).entropy == pytest.approx(gp.linearize(Xs).entropy + 6 * math.log(2.5), rel=1e-9)
    assert big.log_marginal_likelihood() == pytest.approx(direct.log_marginal_likelihood(), rel=1e-10)
    with pytest.raises(ValueError, match="variance scale"):
        gp.scaled(0.0)


# ----------------------------------------------------------------------------- calibration


def test_coverage_matches_a_hand_count():
    z = [0.3, -1.2, 2.5, 0.9, -3.4, 1.0, float("nan")]
    c = Coverage(1)
    for x in z:
        c.add(x * x)
    d = c.to_dict()
    # by hand: |z| <= 0.5: 0.3; <= 1: 0.3, 0.9, 1.0; <= 1.5: + 1.2; <= 2, 2.5: + 2.5 only from 2.5; <= 3
    assert d["n"] == 6
    assert d["inside"] == {"0.5": 1, "1": 3, "1.5": 4, "2": 4, "2.5": 5, "3": 5}
    assert d["coverage"]["2"] == pytest.approx(4 / 6)
    assert d["mean_sq"] == pytest.approx(np.mean(np.square(z[:6])))
    assert d["expected"]["2"] == pytest.approx(0.9545, abs=1e-4)
    both = pooled([d, d, Coverage(1).to_dict()])
    assert both["n"] == 12 and both["inside"]["1"] == 6 and both["coverage"]["3"] == pytest.approx(5 / 6)


def test_coverage_of_gaussian_samples_is_the_expected_share(rng):
    for dim in (1, 2):
        c = Coverage(dim)
        for sq in np.sum(rng.normal(size=(20000, dim)) ** 2, axis=1):
            c.add(sq)
        got = c.to_dict()
        for k in LEVELS:
            assert got["coverage"][f"{k:g}"] == pytest.approx(expected_coverage(k, dim), abs=0.012)


def test_horizon_squared_is_the_mahalanobis_distance(rng):
    A = rng.normal(size=(4, 2, 2))
    P = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(2)
    mean, true = rng.normal(size=(4, 2)), rng.normal(size=(4, 2))
    expected = [(t - m) @ np.linalg.inv(p) @ (t - m) for t, m, p in zip(true, mean, P)]
    np.testing.assert_allclose(horizon_squared(true, mean, P), expected, rtol=1e-6)


def test_variance_scale_is_the_prior_weighted_mean_and_never_below_one():
    s = VarianceScale(window=3, prior=2.0)
    assert s.value == 1.0
    for sq in (0.1, 0.2):
        s.add(sq)
    assert s.value == 1.0  # (2 + 0.3) / 4 < 1: variances are never narrowed
    for sq in (9.0, 16.0, 25.0):  # the window keeps the newest three
        s.add(sq)
    assert s.value == pytest.approx((2 + 50) / 5)


def test_horizon_scale_is_each_steps_mean_times_its_miss_tracker():
    """s_k = m_k c_k: m_k the prior-weighted mean of z_k^2 / 2 over the window, both ways, and
    log c_k moved by rate (miss_k - alpha), a miss judged against the 2-sigma ellipse of the scaled
    covariance the plan took; each step on its own errors."""
    alpha = math.exp(-2.0)
    wide, narrow = math.exp(0.5 * (1 - alpha)), math.exp(-0.5 * alpha)
    s = HorizonScale(rate=0.5, window=2, prior=1.0)
    assert s.value == ()
    s.add(np.array([5.0, 1.0, 3.0]))  # at s = 1: outside, inside, inside the 2-sigma ellipse (z^2 <= 4)
    assert s.tracker == pytest.approx((wide, narrow, narrow))
    assert s.value == pytest.approx((3.5 / 2 * wide, 1.5 / 2 * narrow, 2.5 / 2 * narrow))
    s.add(np.array([5.0, 4.0]))  # 5 <= 4 * 2.70: inside; 4 > 4 * 0.70: outside; a shorter horizon
    assert s.tracker == pytest.approx((wide * narrow, narrow * wide, narrow))  # adds to its own steps only
    assert s.value == pytest.approx((6 / 3 * wide * narrow, 3.5 / 3 * narrow * wide, 2.5 / 2 * narrow))
    s.add(np.array([np.nan, np.nan, 100.0]))  # NaN is left out; 100 > 4 * 1.17
    assert s.value[2] == pytest.approx(52.5 / 3 * narrow * wide)  # the window keeps the newest two
    s.add(np.array([2.0, 2.0]))
    assert s.value[:2] == pytest.approx((4.5 / 3 * wide * narrow**2, 4 / 3 * narrow**2 * wide))  # two hits
    with pytest.raises(ValueError, match="rate"):
        HorizonScale(rate=0.0)


def test_a_runs_one_step_coverage_matches_a_recount_from_its_records(tmp_path, rng):
    """Race 30 steps with fixed models and no observation noise, then recount, from the recorded
    states and inputs, how many one-step errors fall inside each GP's 1 and 2 sigma."""
    from rhalc_viz.sim.config import SimConfig
    from rhalc_viz.sim.simulation import Simulation

    theta, v, a, alpha, d = random_steps(rng, 60)
    xp = features_p(theta, feature_speed(v, a, DT, "mid-speed"), alpha)
    Dataset(xp, d[:, 0], d[:, 1], d[:, 2], np.zeros(60, bool)).save(tmp_path / "data.npz")
    sim = Simulation(SimConfig(scenario="race", track="ucb", dataset=tmp_path / "data.npz", noise_std=0.0,
                               recalibrate=False))
    x0 = sim.state.copy()
    sim.run(max_steps=30)
    counts = {g: {"1": 0, "2": 0, "n": 0} for g in ("gp_x", "gp_y", "gp_theta")}
    put_back = False
    for r in sim.records:
        x1 = np.array([r.x, r.y, r.theta, r.v])
        # A crash's record holds the crash point (it is written before the car is put back on the
        # centre line), so the step after a crash starts from a state no record holds: skip it.
        if not put_back:
            row = features_p(x0[2], x0[3] + 0.5 * DT * r.a, r.alpha)
            for g, gp, x, y in zip(counts, sim.models, (row, row, row[2:]), x1[:3] - x0[:3]):
                z = abs(y - gp.mean(x)[0]) / math.sqrt(gp.var(x)[0] + gp.params.noise_var)
                counts[g]["n"] += 1
                counts[g]["1"] += z <= 1
                counts[g]["2"] += z <= 2
        x0, put_back = x1, r.crashed
    got = sim.calibration_summary()["racing"]["one_step"]
    for g, c in counts.items():
        assert c["n"] == got[g]["n"] == 30
        assert (got[g]["inside"]["1"], got[g]["inside"]["2"]) == (c["1"], c["2"])
    assert 0 < counts["gp_x"]["2"] < 30  # a count that can fail both ways


def test_fresh_starts_never_displace_a_better_warm_optimum():
    """A planted case of two optima: a wiggle of period 0.25 m/s in v, which the warm start (near a
    short length scale) resolves at an LML of 411, while the fresh starts from the data's scales end
    near 162 with a long one. A refit with restarts keeps the warm start's optimum."""
    X, y = wiggle_data()
    warm = GPParams([0.05, 1.0], float(np.var(y)), 1e-6)
    alone = GP.fit(X, y, init=warm, bounds=GPBounds(), restarts=0).log_marginal_likelihood()
    fresh = GP.fit(X, y, init=GPParams(X.std(axis=0), float(np.var(y)), 1e-2 * float(np.var(y))),
                   bounds=GPBounds(), restarts=0).log_marginal_likelihood()
    assert alone > fresh + 100  # the planted gap: 411 against 162
    fitted = GP.fit(X, y, init=warm, bounds=GPBounds(), restarts=3).log_marginal_likelihood()
    assert fitted >= alone - 1e-7 * abs(alone)
