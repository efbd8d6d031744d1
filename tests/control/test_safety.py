"""Uncertainty-aware track margins (kappa) and the safety counts of a run."""

import dataclasses
import math

import numpy as np
import pytest

import rhalc_viz.control.margins as margins_module
from rhalc_viz.car import (
    CarParams,
    feature_speed,
    features_a,
    features_p,
    step,
    true_increments,
)
from rhalc_viz.control import (
    MAX_TIGHTENING,
    Controller,
    ControllerConfig,
    SCPParams,
    position_covariance,
)
from rhalc_viz.control.margins import penalised_rows
from rhalc_viz.control.sampling import sample_positions
from rhalc_viz.models.dynamics import Dataset, DynamicsModels
from rhalc_viz.sim.config import SimConfig
from rhalc_viz.sim.simulation import Simulation
from rhalc_viz.track import Track

CAR = CarParams()


def weak_models(n: int = 30, seed: int = 0) -> DynamicsModels:
    """GPs from weakly exciting data (slow, almost straight), so that the horizon below is uncertain."""
    rng = np.random.default_rng(seed)
    xp = features_p(rng.uniform(-0.5, 0.5, n), rng.uniform(0.2, 1.0, n), rng.uniform(-0.1, 0.1, n))
    dx, dy, dth = true_increments(xp, 0.2, CAR)
    noise = 1e-3 * rng.normal(size=(3, n))
    return DynamicsModels.fit(Dataset(xp, dx + noise[0], dy + noise[1], dth + noise[2], np.zeros(n, bool)), seed=seed)


@pytest.fixture(scope="module")
def models() -> DynamicsModels:
    return weak_models()


def start_state(track: Track, s: float = 1.0, v: float = 0.8) -> np.ndarray:
    f = track.frame(s)
    return np.array([f.point[0], f.point[1], math.atan2(f.tangent[1], f.tangent[0]), v])


U_TURN = np.column_stack([np.full(5, 0.6), np.linspace(0.2, 0.45, 5)])
"""Speeding up into a turn: inputs beyond the weak data."""


def prepare(models, track, kappa, U=U_TURN, state=None, config=None):
    """The controller's start at inputs U: (rollout, rows, untightened half-planes, tightened ones)."""
    start, _ = start_and_problem(models, track, kappa, U, state, config)
    ev, planes = start.rollout, start.planes
    tight = planes if ev.tightening is None else planes.tightened(ev.tightening)
    return ev, start.rows, planes, tight


def start_and_problem(models, track, kappa, U=U_TURN, state=None, config=None):
    ctrl = Controller()
    cfg = config or ControllerConfig(mode="rhalc", kappa=kappa, engine="numpy")  # the kernels': tests/control/test_engine.py
    state = start_state(track) if state is None else state
    problem = ctrl.problem(state, models, cfg, track, track.project(state[:2]).s)
    return ctrl.start_at(problem, ctrl.rollout(problem, U)), problem


def test_position_covariance_matches_a_finite_difference_jacobian(models, rng):
    """Independent check: perturb each GP increment of the rollout by w and difference the positions;
    Cov(p) = J blockdiag(Sigma_x, Sigma_y, Sigma_theta) J^T."""
    ctrl = Controller()
    cfg = ControllerConfig(mode="oed", engine="numpy")
    state = np.array([0.1, -0.3, 0.7, 0.6])
    U = np.column_stack([rng.uniform(-1, 1, 5), rng.uniform(-0.4, 0.4, 5)])
    ev = ctrl.rollout(ctrl.problem(state, models, cfg), U)
    H = 5
    v = feature_speed(ev.v[:-1], U[:, 0], cfg.dt, models.input_set)  # the GPs' speed input

    def rollout(w):  # w: (3, H) added to the GP means of dx, dy, dtheta
        x, y, th = state[0], state[1], state[2]
        out = []
        for k in range(H):
            dth = models.gp_theta.mean(features_a(v[k:k + 1], U[k:k + 1, 1]))[0] + w[2, k]
            zp = features_p(np.array([th]), v[k:k + 1], U[k:k + 1, 1])
            x += models.gp_x.mean(zp)[0] + w[0, k]
            y += models.gp_y.mean(zp)[0] + w[1, k]
            th += dth
            out.append((x, y))
        return np.array(out).ravel()

    h = 1e-6
    J = np.empty((2 * H, 3 * H))
    for i in range(3 * H):
        e = np.zeros(3 * H)
        e[i] = h
        J[:, i] = (rollout(e.reshape(3, H)) - rollout(-e.reshape(3, H))) / (2 * h)
    S = np.zeros((3 * H, 3 * H))
    for g, lin in enumerate(ev.lin.lins):
        S[g * H:(g + 1) * H, g * H:(g + 1) * H] = lin.cov
    full = J @ S @ J.T
    expected = np.array([full[2 * k:2 * k + 2, 2 * k:2 * k + 2] for k in range(H)])
    np.testing.assert_allclose(position_covariance(ev.lin, ev.theta), expected, rtol=1e-5, atol=1e-12)


def _sampled_moments(models, state, U, samples=20000):
    P = sample_positions(models, state, U, 0.2, samples, np.random.default_rng(0))
    D = P - P.mean(axis=0)
    return P.mean(axis=0), np.einsum("shi,shj->hij", D, D) / (samples - 1)


def test_position_covariance_matches_monte_carlo_rollouts_of_sampled_gp_functions(models, rng):
    """Independent check of the propagation: joint draws of the three GPs' posterior functions, each
    rolled out with its own errors fed through the later inputs (`control.sampling`). Where the
    rollout is nearly linear in the GP errors (these models: position std up to 2 cm) the first order
    is the exact mean and covariance, to the sampling error (std 0.5 % of itself at 20000 draws)."""
    ctrl = Controller()
    cfg = ControllerConfig(mode="oed", engine="numpy")
    state = np.array([0.1, -0.3, 0.7, 0.6])
    U = np.column_stack([rng.uniform(-1, 1, 5), rng.uniform(-0.4, 0.4, 5)])
    ev = ctrl.rollout(ctrl.problem(state, models, cfg), U)
    first = position_covariance(ev.lin, ev.theta)
    mean, cov = _sampled_moments(models, state, U)
    var, var_mc = np.diagonal(first, axis1=1, axis2=2), np.diagonal(cov, axis1=1, axis2=2)
    assert np.all(np.abs(mean - ev.pos[1:]) <= 4 * np.sqrt(var / 20000))
    np.testing.assert_allclose(np.sqrt(var_mc / var), 1.0, atol=0.03)
    corr = first[:, 0, 1] / np.sqrt(var.prod(axis=1))
    np.testing.assert_allclose(cov[:, 0, 1] / np.sqrt(var_mc.prod(axis=1)), corr, atol=0.03)
    # Far from linear (heading errors of radians) the sampled spread is no longer the first order's:
    # the draws' own headings turn their later increments, which a linearisation cannot follow.
    wild = models.scaled([1.0, 1.0, 1e4])
    ev = ctrl.rollout(ctrl.problem(state, wild, cfg), U)
    _, cov = _sampled_moments(wild, state, U, samples=4000)
    ratio = np.sqrt(np.diagonal(cov, axis1=1, axis2=2) / np.diagonal(position_covariance(ev.lin, ev.theta), axis1=1, axis2=2))
    assert np.abs(ratio[-1] - 1).max() > 0.5


def test_tightened_half_planes_lie_inside_the_untightened(models, ucb):
    ev0, _, plain, same = prepare(models, ucb, 0.0)
    assert ev0.tightening is None and same is plain
    for kappa in (0.5, 2.0, 50.0):
        ev, _, planes, tight = prepare(models, ucb, kappa)
        np.testing.assert_array_equal(planes.lower, plain.lower)
        np.testing.assert_array_equal(tight.normal, plain.normal)
        assert np.all(tight.lower >= plain.lower) and np.all(tight.upper <= plain.upper)
        by = ev.tightening
        assert np.all(by > 0)
        np.testing.assert_allclose(tight.lower - plain.lower, by, atol=1e-12)
        np.testing.assert_allclose(plain.upper - tight.upper, by, atol=1e-12)
        # sigma from the error weights = sqrt(n^T P n) from the (finite-difference checked) covariance
        cov = position_covariance(ev.lin, ev.theta)
        std = np.sqrt(np.einsum("ki,kij,kj->k", plain.normal, cov, plain.normal))
        room = 0.5 * (plain.upper - plain.lower)
        np.testing.assert_allclose(by, np.minimum(kappa * std, MAX_TIGHTENING * room), rtol=1e-9)
        assert np.all(tight.upper - tight.lower >= 2 * (1 - MAX_TIGHTENING) * room - 1e-12)  # never crossed
    ev, _, _, _ = prepare(models, ucb, 50.0)
    assert np.any(np.isclose(ev.tightening, MAX_TIGHTENING * 0.3, rtol=1e-12))  # ucb: 0.4 m - the car's 0.1 m


def test_margins_shrink_as_data_are_added_at_the_horizon_inputs(models, ucb):
    kappa = 1.0
    state = start_state(ucb)
    ev, _, _, _ = prepare(models, ucb, kappa, state=state)
    # the true car's increments at the horizon's inputs (the nominal states and planned inputs)
    states = np.column_stack([ev.pos, ev.theta, ev.v])[:-1]
    xp = features_p(states[:, 2], feature_speed(states[:, 3], U_TURN[:, 0], 0.2, models.input_set), U_TURN[:, 1])
    increments = [step(x, u, 0.2, CAR) - x for x, u in zip(states, U_TURN)]
    dx, dy, dth = np.array(increments)[:, :3].T
    learned = models
    margins = [ev.tightening]
    for k in range(5):
        learned = learned.condition_on(xp[k], dx[k], dy[k], dth[k])
        margins.append(prepare(learned, ucb, kappa, state=state)[0].tightening)
    for earlier, later in zip(margins, margins[1:]):
        assert np.all(later <= earlier * (1 + 1e-9))
    assert np.all(margins[-1] < 0.5 * margins[0])


@pytest.mark.parametrize("scale", [0.5, 1.0])
def test_margin_jacobian_matches_finite_differences(models, ucb, scale):
    """The QP's rows carry d (kappa sigma) / d u: the H excess rows always, the border rows where the
    margin is below its cap. Only the heading-error lever (d mu / d theta) is held fixed, which costs
    a few per cent here."""
    ctrl = Controller()
    U = scale * U_TURN
    kappa = 1.0
    start, problem = start_and_problem(models, ucb, kappa, U=U)
    ev, constraints, planes = start.rollout, start.rows, start.planes
    with_margin, _ = ctrl.quadratic_model(problem, ev, constraints)
    plain, _ = ctrl.quadratic_model(problem, ev, penalised_rows(ControllerConfig(kappa=0.0), ctrl.car, planes))
    J = with_margin["G"][-5:]
    active = (kappa * ev.margins.std < constraints.cap)[:, None]
    border = with_margin["G"][:-5] - plain["G"]
    np.testing.assert_allclose(border[-10:], np.tile(np.where(active, J, 0.0), (2, 1)), atol=1e-15)
    assert np.all(border[:-10] == 0)  # the speed rows
    h = 1e-6
    F = np.empty((5, 10))
    for i in range(10):
        E = np.zeros(10)
        E[i] = h
        E = E.reshape(5, 2)
        up = ctrl.rollout(problem, U + E, constraints).margins.std
        down = ctrl.rollout(problem, U - E, constraints).margins.std
        F[:, i] = kappa * (up - down) / (2 * h)
    assert np.linalg.norm(J - F) < 0.1 * np.linalg.norm(F)


def test_kappa_zero_is_the_untightened_plan_exactly(models, ucb, monkeypatch):
    """kappa = 0 plans on the plain half-planes with no margin rows; and kappa enters only through the
    margins: with the position std forced to zero a kappa > 0 plan is the kappa = 0 plan (in the
    numpy engine, whose margins can be patched; tests/control/test_engine.py ties the kernels to it)."""
    state = start_state(ucb)
    plan0 = Controller().plan(state, models, ControllerConfig(mode="rhalc", kappa=0.0, engine="numpy"), track=ucb, s_hint=1.0)
    assert plan0.status != "fallback" and np.all(plan0.tightening == 0)
    ev, constraints, plain, _ = prepare(models, ucb, 0.0, U=np.zeros((5, 2)), state=state)
    assert not constraints.tightens and constraints.e.size == 4 * 5  # speed and border rows only
    planned = Controller().plan(state, models, ControllerConfig(mode="rhalc", kappa=2.0, engine="numpy"), track=ucb, s_hint=1.0)
    assert np.any(planned.tightening > 0)
    width = planned.half_planes.upper - planned.half_planes.lower
    assert np.all(width < plan0.half_planes.upper - plan0.half_planes.lower)
    monkeypatch.setattr(margins_module, "normal_error_weights", lambda Q, normal: np.zeros((3, 5, 5)))
    blind = Controller().plan(state, models, ControllerConfig(mode="rhalc", kappa=2.0, engine="numpy"), track=ucb, s_hint=1.0)
    assert np.all(blind.tightening == 0)
    # The margin rows of zero weight leave each subproblem's optimum where it was but change the QP's
    # size, so its last bits: one iteration agrees to the QP's polish (du to ~1e-8), and the converged
    # plans to the SCP's tolerance (both stop with a predicted decrease below eps), not bit for bit.
    one = ControllerConfig(mode="rhalc", scp=SCPParams(j_max=1), engine="numpy")
    first0 = Controller().plan(state, models, dataclasses.replace(one, kappa=0.0), track=ucb, s_hint=1.0)
    first = Controller().plan(state, models, dataclasses.replace(one, kappa=2.0), track=ucb, s_hint=1.0)
    assert first0.accepted == first.accepted == 1
    np.testing.assert_allclose(first.inputs, first0.inputs, atol=1e-7)
    assert plan0.status == blind.status == "converged"
    assert abs(blind.merit - plan0.merit) <= 2 * SCPParams().eps
    np.testing.assert_allclose(blind.inputs, plan0.inputs, atol=1e-3)
    np.testing.assert_array_equal(blind.half_planes.lower, plan0.half_planes.lower)
    np.testing.assert_array_equal(blind.half_planes.upper, plan0.half_planes.upper)


@pytest.mark.parametrize("engine", ["numpy", "compiled"])
def test_a_horizon_scale_widens_each_steps_margin_by_its_root(models, ucb, engine):
    """s_k multiplies step k's position covariance, so sigma_k by sqrt(s_k): the margins below their
    cap move by that factor, the excess rows too; the plan's position_cov is scaled by s_k."""
    kappa, scale = 0.5, (4.0, 1.0, 0.25)
    plain_cfg = ControllerConfig(mode="rhalc", kappa=kappa, engine=engine)
    ev, rows, _, _ = prepare(models, ucb, kappa, U=0.5 * U_TURN, config=plain_cfg)
    scaled_cfg = dataclasses.replace(plain_cfg, horizon_scale=scale)
    evs, rows_s, _, _ = prepare(models, ucb, kappa, U=0.5 * U_TURN, config=scaled_cfg)
    root = np.sqrt([4.0, 1.0, 0.25, 1.0, 1.0])  # the steps beyond the scale keep 1
    np.testing.assert_allclose(rows_s.kappa, kappa * root)
    free = kappa * root * ev.margins.std < rows.cap
    assert free.sum() >= 3
    np.testing.assert_allclose(evs.margins.tightening[free], (kappa * root * ev.margins.std)[free], rtol=1e-12)
    excess = rows_s.excess_rows  # kappa_k sigma_k - allowed_k, allowed_k the cap without a baseline
    np.testing.assert_allclose(evs.violation[excess] + rows_s.e[excess], kappa * root * ev.margins.std, rtol=1e-9)
    plan = Controller().plan(start_state(ucb), models, scaled_cfg, track=ucb, s_hint=1.0)
    unscaled = position_covariance_of(plan, models, ucb)
    np.testing.assert_allclose(plan.position_cov, unscaled * np.square(root)[:, None, None], rtol=1e-9)
    with pytest.raises(ValueError, match="horizon_scale"):
        ControllerConfig(horizon_scale=(1.0, -2.0))


def position_covariance_of(plan, models, track):
    """The first-order position covariance of the plan's own inputs (`position_covariance`)."""
    ctrl = Controller()
    cfg = ControllerConfig(mode="rhalc", engine="numpy")
    problem = ctrl.problem(plan.states[0], models, cfg, track, track.project(plan.states[0, :2]).s)
    ev = ctrl.rollout(problem, plan.inputs)
    return margins_module.position_covariance(ev.lin, ev.theta)


def test_kappa_is_validated():
    with pytest.raises(ValueError, match="kappa"):
        ControllerConfig(kappa=-1.0)
    with pytest.raises(ValueError, match="--kappa"):
        SimConfig(kappa=float("nan"))


def test_safety_counts_match_the_trajectory(ucb):
    """Crashes and steps with the body over a border, per phase, recounted from the step records."""
    sim = Simulation(SimConfig(scenario="online-al", track="ucb", steps=40, kappa=0.0, seed=3))
    sim.run(max_steps=90)
    sim.post("learning", True)
    counted: dict[str, dict] = {}
    for r in sim.records:
        st = counted.setdefault(r.phase, {"steps": 0, "crashes": 0, "steps_body_outside": 0, "min_clearance": math.inf})
        w_left, w_right = ucb.half_widths(r.s)
        clearance = w_left - r.lateral if r.lateral >= 0 else w_right + r.lateral
        st["steps"] += 1
        st["crashes"] += int(r.crashed)
        st["steps_body_outside"] += int(clearance < CAR.width / 2)
        st["min_clearance"] = min(st["min_clearance"], clearance)
        assert r.crashed == (clearance < 0)
    assert set(counted) == set(sim.safety) >= {"initial", "learning"}
    for phase, st in counted.items():
        got = sim.safety[phase]
        assert {k: got[k] for k in ("steps", "crashes", "steps_body_outside")} == {
            k: st[k] for k in ("steps", "crashes", "steps_body_outside")}
        assert got["min_clearance"] == pytest.approx(st["min_clearance"], abs=1e-12)
    assert sim.metrics().learning_crashes == counted["learning"]["crashes"]


def test_the_margins_allow_the_uncertainty_of_a_slower_pilot(models, ucb, monkeypatch):
    """With allowance_speed < 1 the excess rows spare only the uncertainty of a pure-pursuit rollout
    at that fraction of v_ref; from speed 0.8 into a turn, beyond the slow, straight data, that rollout
    meets less uncertainty than the one at v_ref, so less is allowed."""
    from rhalc_viz.control import controller as controller_module
    from rhalc_viz.control.margins import normal_std
    from rhalc_viz.control.pilot import pursuit_inputs

    seen = []
    real = controller_module.penalised_rows
    monkeypatch.setattr(controller_module, "penalised_rows",
                        lambda config, car, planes, baseline=None: seen.append(baseline) or real(config, car, planes, baseline))
    state = start_state(ucb, s=14.0)
    allowed = {}
    for fraction in (1.0, 0.5):
        seen.clear()
        cfg = ControllerConfig(mode="rhalc", kappa=4.0, allowance_speed=fraction, second_start="both")
        Controller().plan(state, models, cfg, track=ucb, s_hint=14.0)
        expected = pursuit_inputs(state, ucb, 14.0, fraction * cfg.v_ref, cfg.dt, cfg.horizon, CAR)
        np.testing.assert_allclose(seen[0].U, np.clip(expected, CAR.u_min, CAR.u_max))
        planes = ucb.half_planes(seen[0].pos[1:], cfg.margin, 14.0)
        allowed[fraction] = normal_std(seen[0], planes.normal)[1]
    assert np.all(allowed[0.5] <= allowed[1.0] + 1e-12) and np.any(allowed[0.5] < 0.9 * allowed[1.0])
