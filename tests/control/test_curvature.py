"""The SCP subproblem's curvature (control/curvature.py, GP.entropy_hessian / var_hessian) and the
real-time mode (ControllerConfig.max_iterations)."""

import math

import numpy as np
import pytest
from helpers import dense_models, start_state

from rhalc_viz.car import CarParams, step
from rhalc_viz.control import Controller, ControllerConfig, SCPParams
from rhalc_viz.control.curvature import psd_factor
from rhalc_viz.control.information import INFORMATION_TERMS
from rhalc_viz.control.pilot import pursuit_inputs
from rhalc_viz.models.gp import GP, GPParams

CAR = CarParams()


@pytest.fixture(scope="module")
def models():
    return dense_models(150)


def random_gp(rng, d: int, n: int = 40) -> GP:
    X = rng.normal(size=(n, d))
    y = np.sin(X).sum(axis=1) + 0.01 * rng.normal(size=n)
    return GP(X, y, GPParams(rng.uniform(0.5, 1.5, d), rng.uniform(0.5, 2.0), rng.uniform(1e-3, 1e-1)))


def central_jacobian(f, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """d f / d x (f: R^n -> R^m) by central differences, shape (m, n)."""
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e.flat[i] = h
        cols.append((np.ravel(f(x + e)) - np.ravel(f(x - e))) / (2 * h))
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("d", [2, 4])
def test_entropy_and_variance_hessians_are_the_derivatives_of_their_gradients(seed, d):
    rng = np.random.default_rng(seed)
    gp = random_gp(rng, d)
    Xs = rng.normal(size=(5, d))
    m = Xs.shape[0]
    lin = gp.linearize(Xs)
    H = gp.entropy_hessian(lin).reshape(m * d, m * d)
    H_fd = central_jacobian(lambda x: gp.linearize(x.reshape(m, d)).entropy_grad, Xs.ravel())
    np.testing.assert_allclose(H, H_fd, atol=1e-6 * np.abs(H).max())
    np.testing.assert_allclose(H, H.T, atol=1e-12 * np.abs(H).max())
    V = gp.var_hessian(lin)  # (M, d, d): each variance depends on its own input only
    for i in range(m):
        def var_grad_i(x, i=i):
            Xi = Xs.copy()
            Xi[i] = x
            return gp.linearize(Xi).var_grad[i]

        np.testing.assert_allclose(V[i], central_jacobian(var_grad_i, Xs[i]), atol=1e-6 * np.abs(V).max())


@pytest.fixture(scope="module")
def sparse_models():
    """Few data, so that the predictive variances are large and their differences well conditioned."""
    return dense_models(20, seed=1)


@pytest.mark.parametrize("objective", ["logdet", "marginal", "variance"])
def test_information_hessian_is_the_gauss_newton_map_of_the_input_hessian(sparse_models, rng, objective):
    """D^T (d^2 info / dX^2) D: the derivative of du -> D^T grad_X info(X0 + D du), D held fixed, with
    the gradient taken GP by GP (GP_theta on its own two inputs), not through the stack."""
    models = sparse_models
    ctrl = Controller()
    cfg = ControllerConfig(mode="oed", objective=objective, engine="numpy")  # the kernels': tests/control/test_engine.py
    state = np.array([0.1, -0.2, 0.3, 0.8])
    U = np.column_stack([rng.uniform(-1, 1, 5), rng.uniform(-0.5, 0.5, 5)])
    problem = ctrl.problem(state, models, cfg)
    ev = ctrl.rollout(problem, U)
    sens = ctrl.sensitivities(problem, ev)
    xp = ev.lin.Xs
    xa = xp[:, 2:]
    maps = (sens.Dxp, sens.Dxp, sens.Dxp[:, 2:])

    def gradient(du):
        total = np.zeros(du.size)
        for gp, X0, D in zip(models, (xp, xp, xa), maps):
            X = X0 + np.einsum("kcn,n->kc", D, du)
            lin = gp.linearize(X)
            g = {"logdet": lin.entropy_grad, "variance": lin.var_grad,
                 "marginal": lin.var_grad / (lin.var + gp.params.noise_var)[:, None]}[objective]
            total += np.einsum("kc,kcn->n", g, D)
        return total

    H = INFORMATION_TERMS[objective].hessian(models.stack, ev.lin, sens.Dxp)
    # a step of 1e-4: GP_theta's noise variance is ~1e-7 of its signal variance, so the gradient's
    # round-off swamps smaller steps; the truncation error is then ~1e-5 relative
    H_fd = central_jacobian(gradient, np.zeros(10), h=1e-4)
    np.testing.assert_allclose(H, H_fd, atol=2e-4 * np.abs(H).max())


def test_psd_factor_gives_the_nearest_psd_matrix(rng):
    for _ in range(20):
        n = int(rng.integers(1, 12))
        A = rng.normal(size=(n, n))
        L = psd_factor(A)
        P = 2 * L.T @ L
        w, V = np.linalg.eigh(0.5 * (A + A.T))
        np.testing.assert_allclose(P, (V * np.maximum(w, 0)) @ V.T, atol=1e-12 * max(1, np.abs(A).max()))
        assert np.linalg.eigvalsh(P).min() >= -1e-12 * max(1, np.abs(A).max())
        S = A @ A.T  # already PSD: kept as it is
        np.testing.assert_allclose(2 * psd_factor(S).T @ psd_factor(S), S, atol=1e-10 * np.abs(S).max())


@pytest.mark.parametrize("curvature,second_order", [("hessian", False), ("none", False), ("hessian", True)])
@pytest.mark.parametrize("mode", ["rhalc", "oed"])
def test_merit_never_rises_over_accepted_iterations(models, ucb, curvature, second_order, mode):
    ctrl = Controller()
    cfg = ControllerConfig(mode=mode, scp=SCPParams(curvature=curvature, eps_rel=0.0, j_max=40, second_order=second_order))
    state = start_state(ucb, 1.0)
    plan = None
    for _ in range(5):
        kwargs = dict(track=ucb, s_hint=1.0) if mode == "rhalc" else {}
        plan = ctrl.plan(state, models, cfg, previous=plan, **kwargs)
        assert plan.status != "fallback", plan.reason
        trace = np.array(plan.merit_trace)
        assert len(trace) == plan.accepted + 1
        assert np.all(np.diff(trace) <= 1e-9 * np.maximum(1, np.abs(trace[:-1])))
        state = step(state, plan.control, 0.2, CAR)


# Planted problems for the second-order correction: (arc length, state) on ucb, H = 10, from the pure
# pursuit start, one step of trust radius 0.6. Each first step leaves a border row by 2.5-10 cm
# where its linearisation had it hold, and the merit rises by 370-6900 times the predicted decrease
# (ratio -375 to -6868); the corrected step passes the acceptance test at a ratio of 1.4-1.7
# (r0 = 0.01): events that no rounding can move.
CURVED_ROW_STARTS = [
    (5.118, [1.382, 2.831, 3.133, 1.201]),
    (10.233, [-2.073, 5.564, -3.068, 1.557]),
    (1.564, [1.499, 0.232, 0.251, 1.638]),
    (2.393, [2.24, 0.587, 0.903, 1.301]),
]
# A first step rejected (ratio -0.17) with every row within its prediction (the model of the merit
# was wrong, not the rows): the correction declines.
MODEL_REJECTED_START = (7.021, [-0.285, 3.58, 2.336, 0.637])


def first_step(models, ucb, s, state, second_order: bool):
    """One SCP iteration of the planted problem, and the row excesses where the correction was tried."""
    tried = []
    original = Controller._corrected_step

    def spy(self, problem, rows, data, sol, ev, cand, qp):
        tried.append(float(np.max(np.maximum(cand.violation, 0.0) - sol.s)))
        return original(self, problem, rows, data, sol, ev, cand, qp)

    state = np.array(state)
    cfg = ControllerConfig(horizon=10, kappa=0.0, second_start="never",
                           scp=SCPParams(rho0=0.6, j_max=1, second_order=second_order))
    guess = pursuit_inputs(state, ucb, s, cfg.v_ref, cfg.dt, cfg.horizon, CAR)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Controller, "_corrected_step", spy)
        plan = Controller().plan(state, models, cfg, track=ucb, s_hint=s, guess=guess)
    assert plan.status != "fallback", plan.reason
    return plan, tried


@pytest.mark.parametrize("s, state", CURVED_ROW_STARTS)
def test_second_order_correction_rescues_a_step_rejected_for_curved_rows(models, ucb, s, state):
    """The first step is rejected without the correction; with it, the correction is tried (the
    rows were violated beyond the prediction) and its step is accepted at a lower merit."""
    plain, tried = first_step(models, ucb, s, state, second_order=False)
    assert plain.accepted == 0 and plain.rejected == 1 and not tried
    corrected, tried = first_step(models, ucb, s, state, second_order=True)
    assert len(tried) == 1 and tried[0] > 1e-2
    assert corrected.accepted == 1 and corrected.merit < plain.merit
    assert corrected.merit_trace[0] == pytest.approx(plain.merit, rel=1e-12)


def test_second_order_correction_is_tried_only_for_rows_violated_beyond_the_prediction(models, ucb):
    plain, _ = first_step(models, ucb, *MODEL_REJECTED_START, second_order=False)
    corrected, tried = first_step(models, ucb, *MODEL_REJECTED_START, second_order=True)
    assert plain.accepted == corrected.accepted == 0
    assert len(tried) == 1 and tried[0] <= 1e-9
    np.testing.assert_array_equal(corrected.inputs, plain.inputs)


def test_curvature_reaches_as_good_optima_in_fewer_iterations(models, ucb):
    """A statistical claim, so asserted over 40 perturbed track problems with margins from its spread.

    Both SCPs run to a tight tolerance from the same start. The problem is nonconvex: the two can end
    in different local optima. Over ten sets of 40 such problems (other seeds of the same sampler) the
    share that ended within 1e-3 of each other in merit was 0.72-0.95 (the curvature SCP's the worse
    one in 5-23 %, the better in 0-7 %), the median gap always below 1e-3, and the ratio of the median
    iteration counts 0.36-0.50. The bounds below leave a margin of more than that spread, so only a
    real change moves the verdict (without curvature the ratio is 1)."""
    ctrl = Controller()
    rng = np.random.default_rng(3)
    gaps, iterations = [], {"hessian": [], "none": []}
    for _ in range(40):
        s = rng.uniform(0, ucb.length)
        state = start_state(ucb, s, rng.uniform(0.3, 1.2))
        state[:2] += rng.normal(scale=0.03, size=2)
        merits = {}
        for curvature in ("hessian", "none"):
            scp = SCPParams(eps=1e-7, eps_rel=0.0, j_max=300, curvature=curvature)
            plan = ctrl.plan(state, models, ControllerConfig(gamma=0.3, scp=scp, second_start="never"), track=ucb,
                             s_hint=s)
            assert plan.status == "converged", (curvature, plan.status)
            merits[curvature] = plan.merit
            iterations[curvature].append(plan.iterations)
        gaps.append((merits["hessian"] - merits["none"]) / abs(merits["none"]))
    gaps = np.array(gaps)
    assert np.mean(np.abs(gaps) < 1e-3) >= 0.6
    assert abs(np.median(gaps)) < 1e-3
    assert np.median(iterations["hessian"]) < 0.65 * np.median(iterations["none"])


@pytest.mark.parametrize("mode", ["rhalc", "tracking", "oed"])
def test_one_iteration_still_gives_a_feasible_finite_plan(models, ucb, mode):
    """Real-time mode with K = 1 closed loop: every plan is finite, within the input bounds, from one
    SCP iteration, and never a fallback."""
    ctrl = Controller()
    cfg = ControllerConfig(mode=mode, gamma=0.0 if mode == "tracking" else 10.0, max_iterations=1)
    state = start_state(ucb, 2.0, 0.2)
    plan = None
    for _ in range(12):
        kwargs = dict(track=ucb, s_hint=ucb.project(state[:2]).s) if mode != "oed" else {}
        plan = ctrl.plan(state, models, cfg, previous=plan, **kwargs)
        assert plan.status != "fallback", plan.reason
        assert plan.iterations == 1
        assert np.all(np.isfinite(plan.inputs)) and np.all(np.isfinite(plan.states))
        assert np.all(plan.inputs >= CAR.u_min - 1e-9) and np.all(plan.inputs <= CAR.u_max + 1e-9)
        state = step(state, plan.control, 0.2, CAR)
    assert math.isfinite(plan.merit)


def test_max_iterations_must_be_positive():
    with pytest.raises(ValueError, match="max_iterations"):
        ControllerConfig(max_iterations=0)
