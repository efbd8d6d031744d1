
import numpy as np
import pytest
from helpers import dense_models, start_state

from rhalc_viz.car import CarParams, step
from rhalc_viz.control import Controller, ControllerConfig, SCPParams, trust_update
from rhalc_viz.control.controller import rejected_radius
from rhalc_viz.control.engine import kernels
from rhalc_viz.control.margins import penalised_rows
from rhalc_viz.control.pilot import drive_off_inputs, pursuit_inputs
from rhalc_viz.control.qp import QPResult
from rhalc_viz.models.dynamics import DynamicsModels

CAR = CarParams()


@pytest.fixture(scope="module")
def models() -> DynamicsModels:
    return dense_models(150)


def test_linearised_rollout_matches_finite_differences(models, rng, ucb):
    ctrl = Controller()
    cfg = ControllerConfig(mode="rhalc", engine="numpy")  # the reference's own sensitivities (tests/control/test_engine.py: the kernels')
    state = np.array([0.3, -0.2, 0.4, 0.8])
    U = np.column_stack([rng.uniform(-1, 1, 5), rng.uniform(-0.5, 0.5, 5)])
    problem = ctrl.problem(state, models, cfg, ucb, 0.0)
    ev = ctrl.rollout(problem, U)
    rows = penalised_rows(cfg, ctrl.car, ucb.half_planes(ev.pos[1:], cfg.margin, 0.0))
    ev = ctrl.rollout(problem, U, rows)
    base, _ = ctrl.quadratic_model(problem, ev, rows)
    sens = ctrl.sensitivities(problem, ev)
    Dv, Dth, Dp = sens.Dv, sens.Dth, sens.Dp
    h = 1e-3  # the fitted GPs are ill-conditioned (noise_var ~1e-6): smaller steps drown in roundoff
    for i in range(10):
        dU = np.zeros(10)
        dU[i] = h
        plus = ctrl.rollout(problem, U + dU.reshape(5, 2))
        minus = ctrl.rollout(problem, U - dU.reshape(5, 2))
        fd_pos = (plus.pos[1:] - minus.pos[1:]) / (2 * h)
        fd_th = (plus.theta - minus.theta) / (2 * h)
        fd_v = (plus.v - minus.v) / (2 * h)
        np.testing.assert_allclose(Dp[:, :, i], fd_pos, rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(Dth[:, i], fd_th, rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(Dv[:, i], fd_v, rtol=1e-4, atol=1e-6)
        # The linear term of the QP is the gradient of -gamma * info.
        fd_info = (plus.info - minus.info) / (2 * h)
        assert base["c"][i] == pytest.approx(-cfg.gamma * fd_info, rel=1e-3, abs=1e-5)


def test_trust_radius_follows_algorithm_1():
    p = SCPParams()
    rho = p.rho0
    script = [(0.005, 0.5), (0.05, 0.5), (0.2, 1.0), (0.9, 2.0), (-3.0, 0.5), (0.3, 2.0), (0.1, 1.0)]
    for ratio, factor in script:
        new = trust_update(rho, ratio, p)
        assert new == pytest.approx(rho * factor), (ratio, rho, new)
        rho = new


def test_a_rejected_step_shrinks_the_radius_from_its_own_length():
    p = SCPParams()
    T = np.array([[1.0, 1.0], [0.0, 1.0]])
    # On the boundary in du: Algorithm 1's beta_fail * rho.
    assert rejected_radius(0.4, np.array([0.4, -0.1]), np.zeros((2, 2)), p) == pytest.approx(0.2)
    # Inside the region (stopped at an input bound or at the model's minimum): half the step's length,
    # so the next subproblem cannot return the same step.
    assert rejected_radius(6.4, np.array([1.42, -0.3]), np.zeros((2, 2)), p) == pytest.approx(0.71)
    # The length counts the GP-input perturbations T du too: |T du|_inf = 0.5 here.
    assert rejected_radius(1.0, np.array([0.3, 0.2]), T, p) == pytest.approx(0.25)
    assert rejected_radius(1.0, np.zeros(2), T, p) == 0.0


def test_tracking_keeps_the_true_car_on_ucb_for_a_lap(models, ucb):
    # With models of the whole input box the GP-mean dynamics are nearly exact, so tracking mode
    # must keep the car centre well inside the 0.4 m half width: we assert |lateral| < 0.1 m
    # (the car's half width, i.e. the body never touches a border) and RMS error < 0.05 m.
    ctrl = Controller()
    cfg = ControllerConfig(mode="tracking")
    state, s, progress, plan = start_state(ucb, 0.0, 0.0), 0.0, 0.0, None
    lateral = []
    for _ in range(int(1.5 * ucb.length / 0.2)):
        plan = ctrl.plan(state, models, cfg, track=ucb, s_hint=s, previous=plan)
        assert plan.status != "fallback", plan.reason
        state = step(state, plan.control, 0.2, CAR)
        proj = ucb.project(state[:2], s)
        progress += ucb.wrap_delta(proj.s, s)
        s = proj.s
        lateral.append(proj.lateral)
        if progress >= ucb.length:
            break
    assert progress >= ucb.length
    lateral = np.abs(lateral)
    assert lateral.max() < 0.1
    assert np.sqrt(np.mean(lateral**2)) < 0.05


def test_gamma_raises_the_planned_entropy(models, ucb):
    state = start_state(ucb, 2.0, 0.8)
    totals = {}
    for gamma in (0.0, 10.0):
        cfg = ControllerConfig(mode="rhalc" if gamma else "tracking", gamma=gamma)
        plan = Controller().plan(state, models, cfg, track=ucb, s_hint=2.0)
        assert plan.status != "fallback", plan.reason
        totals[gamma] = plan.entropy.sum()
    assert totals[10.0] > totals[0.0] + 0.1


def test_oed_stays_in_the_area_and_explores(models):
    cfg = ControllerConfig(mode="oed", area=(-2.0, 2.0, -2.0, 2.0))
    ctrl = Controller()
    state, plan = np.array([0.0, 0.0, 0.0, 0.5]), None
    for _ in range(12):
        plan = ctrl.plan(state, models, cfg, previous=plan)
        assert plan.status != "fallback", plan.reason
        assert np.all(np.abs(plan.states[:, :2]) <= 2.0 + 1e-3)
        state = step(state, plan.control, 0.2, CAR)


@pytest.mark.parametrize("mode", ["rhalc", "tracking", "oed"])
def test_backends_take_the_same_step_from_the_same_iterate(models, ucb, mode):
    """One SCP iteration at a time: over several, a 1e-10 difference between the two QPs' solutions
    can flip an accept / reject test (the entropy gradient of GPs with noise variance ~1e-6 is
    ill-conditioned), so both start each iteration from the native plan's iterate and are compared
    after it. The QPs of whole closed-loop runs are compared below."""
    native, cvx = Controller("native"), Controller("cvxpy")
    cfg = ControllerConfig(mode=mode, second_start="never", scp=SCPParams(j_max=1))
    # In OED (no input cost) the last acceleration affects no GP input in the horizon: the LP is
    # indifferent to it, so it is left out of the comparison.
    compare = (slice(None), slice(None)) if mode != "oed" else (np.s_[:, 1], np.s_[:-1, 0])
    track = None if mode == "oed" else ucb
    state, s = start_state(ucb, 3.0, 0.7), 3.0
    iterate = pursuit_inputs(state, ucb, s, cfg.v_ref, cfg.dt, cfg.horizon, CAR)
    steps = 0
    for _ in range(4):
        a = native.plan(state, models, cfg, track=track, s_hint=s, guess=iterate)
        b = cvx.plan(state, models, cfg, track=track, s_hint=s, guess=iterate)
        assert a.status == b.status != "fallback" and a.accepted == b.accepted
        for idx in ([compare] if mode != "oed" else compare):
            np.testing.assert_allclose(a.inputs[idx], b.inputs[idx], atol=1e-6)
        steps += a.accepted
        iterate = a.inputs
    assert steps >= 2  # the comparison covers steps taken, not only a start kept


def test_backends_solve_every_closed_loop_qp_alike(models, ucb, monkeypatch):
    from rhalc_viz.control import qp as _qp

    captured = []
    solve = _qp.NativeQP.solve

    def spy(self, data):
        captured.append(data)
        return solve(self, data)

    monkeypatch.setattr(_qp.NativeQP, "solve", spy)
    ctrl = Controller("native")
    cfg = ControllerConfig(mode="rhalc")
    state, s, prev = start_state(ucb, 0.0, 0.3), 0.0, None
    for _ in range(8):
        prev = ctrl.plan(state, models, cfg, track=ucb, s_hint=s, previous=prev)
        state = step(state, prev.control, 0.2, CAR)
        s = ucb.project(state[:2], s).s
    monkeypatch.undo()
    shape = (captured[0].W.shape[1], captured[0].W.shape[0], captured[0].T.shape[0], captured[0].G.shape[0])
    native, cvx = _qp.NativeQP(*shape), _qp.CvxpyQP(*shape)
    for data in captured[:: max(1, len(captured) // 25)]:
        a, b = native.solve(data), cvx.solve(data)
        assert a.ok and b.ok
        np.testing.assert_allclose(a.du, b.du, atol=1e-6)


@pytest.mark.parametrize("engine", ["compiled", "numpy"])
def test_solver_failure_and_nan_give_fallback(models, ucb, monkeypatch, engine):
    ctrl = Controller()
    cfg = ControllerConfig(mode="rhalc", engine=engine)
    state = start_state(ucb, 1.0)
    good = ctrl.plan(state, models, cfg, track=ucb, s_hint=1.0)
    assert good.status != "fallback"

    qp = next(iter(ctrl._qps.values()))

    def explode(data):
        raise RuntimeError("injected solver crash")

    monkeypatch.setattr(qp, "solve", explode)
    plan = ctrl.plan(state, models, cfg, track=ucb, s_hint=1.0, previous=good)
    assert plan.status == "fallback" and "injected solver crash" in plan.reason
    np.testing.assert_array_equal(plan.inputs, good.shifted())

    # A solver that only reports failure: every step is rejected, the start is kept, no exception.
    monkeypatch.setattr(qp, "solve", lambda data: QPResult(np.zeros(10), np.zeros(data.G.shape[0]), "NumericalError", 0.0))
    plan = ctrl.plan(state, models, cfg, track=ucb, s_hint=1.0, previous=good)
    assert plan.status == "max-iterations" and plan.accepted == 0
    assert np.all(np.isfinite(plan.inputs))
    monkeypatch.undo()

    # NaN out of the GP: fallback with braking when there is no previous plan.
    monkeypatch.setattr(type(models.stack), "linearize", lambda self, X: (_ for _ in ()).throw(FloatingPointError("nan")))
    if engine == "compiled" and kernels() is not None:
        monkeypatch.setattr(kernels(), "evaluate", lambda *args: (_ for _ in ()).throw(FloatingPointError("nan")))
    plan = Controller().plan(state, models, cfg, track=ucb, s_hint=1.0)
    assert plan.status == "fallback"
    np.testing.assert_array_equal(plan.control, [CAR.a_min, 0.0])

    plan = Controller().plan(np.array([np.nan, 0, 0, 0]), models, cfg, track=ucb)
    assert plan.status == "fallback" and "not finite" in plan.reason


def test_configuration_errors_raise_and_numerical_faults_fall_back(models, ucb):
    ctrl = Controller()
    state = np.array([0.0, 0.0, 0.0, 0.5])
    with pytest.raises(ValueError, match="needs a track"):
        ctrl.plan(state, models, ControllerConfig(mode="rhalc"))
    with pytest.raises(ValueError, match=r"guess must have shape \(horizon, 2\) = \(5, 2\)"):
        ctrl.plan(state, models, ControllerConfig(mode="oed"), guess=np.zeros((4, 2)))
    with pytest.raises(ValueError, match="state must be"):
        ctrl.plan(state[:3], models, ControllerConfig(mode="oed"))
    for engine in ("compiled", "numpy"):
        with pytest.raises(ValueError, match="s_hint must be the car's arc length"):
            ctrl.plan(state, models, ControllerConfig(mode="tracking", engine=engine), track=ucb, s_hint=float("nan"))
    plan = ctrl.plan(np.array([0.0, 0.0, np.nan, 0.5]), models, ControllerConfig(mode="tracking"), track=ucb)
    assert plan.status == "fallback" and "not finite" in plan.reason


def test_oed_at_rest_also_starts_from_the_speed_loop(models):
    """OED has no track to pursue; at rest its second start is the speed loop towards v_ref, straight
    ahead. From rest at the area's border, heading out, the shifted plan alone stays near rest deep
    in the penalty, and driving off (and turning back) reaches a far lower merit."""
    state = np.array([4.1, -0.5, -1.1, 0.0])
    alone = Controller().plan(state, models, ControllerConfig(mode="oed", second_start="never"), guess=np.zeros((5, 2)))
    both = Controller().plan(state, models, ControllerConfig(mode="oed"), guess=np.zeros((5, 2)))
    assert both.merit < 0.8 * alone.merit
    assert both.inputs[0, 0] > 1.0 > alone.inputs[0, 0]
    v, a = 0.0, []
    for _ in range(5):  # the speed loop's own rollout: a = clip(2 (v_ref - v), a_min, a_max)
        a.append(min(max(2.0 * (1.0 - v), CAR.a_min), CAR.a_max))
        v += 0.2 * a[-1]
    np.testing.assert_allclose(drive_off_inputs(state, 1.0, 0.2, 5, CAR), np.column_stack([a, np.zeros(5)]))


def test_oed_stalled_while_moving_also_starts_from_the_speed_loop(models):
    """Circling at top speed and full lock, the shifted plan is a stationary point of the SCP: it
    accepts no step. Only then does OED (moving) also run from the speed-loop start; a start that
    moves is kept alone."""
    ctrl = Controller()
    never, auto = ControllerConfig(mode="oed", second_start="never"), ControllerConfig(mode="oed")
    state, circling = np.array([-1.23, 1.61, 0.16, CAR.v_max]), np.tile([0.0, CAR.steer_min], (5, 1))
    # A planted stationary point, not a rounding event: the steering sits at its lower bound with the
    # information gradient pushing it further (+70 to +240 per rad), and speeding up costs the speed
    # row's penalty tau = 1e6, so the first subproblem's optimum is du = 0 on any machine.
    alone = ctrl.plan(state, models, never, guess=circling)
    assert alone.accepted == 0 and alone.iterations == 1
    default = ctrl.plan(state, models, auto, guess=circling)
    # 1691 against 1728 under two BLAS kernels (they differ by 1e-3): 10 leaves a wide margin.
    assert default.accepted > 0 and default.merit < alone.merit - 10.0
    moving = np.array([0.0, 0.0, 0.3, 1.5])
    alone = ctrl.plan(moving, models, never, guess=np.zeros((5, 2)))
    assert alone.accepted > 0
    default = ctrl.plan(moving, models, auto, guess=np.zeros((5, 2)))
    np.testing.assert_array_equal(default.inputs, alone.inputs)
