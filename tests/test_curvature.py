"""The SCP subproblem's curvature (control/curvature.py, GP.entropy_hessian / var_hessian) and the
real-time mode (ControllerConfig.max_iterations)."""

import math

import numpy as np
import pytest

from rhalc_viz.car import CarParams, step
from rhalc_viz.control import Controller, ControllerConfig, SCPParams
from rhalc_viz.control.controller import information_hessian
from rhalc_viz.control.curvature import psd_factor
from rhalc_viz.models.gp import GP, GPParams
from tests.test_controller import dense_models, start_state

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
    cfg = ControllerConfig(mode="oed", objective=objective)
    state = np.array([0.1, -0.2, 0.3, 0.8])
    U = np.column_stack([rng.uniform(-1, 1, 5), rng.uniform(-0.5, 0.5, 5)])
    timer = {"gp": 0.0, "qp": 0.0}
    ev = ctrl._evaluate(U, state, models, cfg, None, None, timer)
    sens = ctrl._sensitivities(ev, cfg, models)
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

    H = information_hessian(objective, models.stack, ev.lin, sens.Dxp)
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


def test_second_order_correction_rescues_steps_rejected_for_curved_rows(models, ucb, monkeypatch):
    """At H = 10 the track rows are curved in the inputs: steps get rejected because the rollout
    violates rows the subproblem predicted to hold. The correction is tried exactly there, and the
    steps it rescues pass the acceptance test: a lower merit than both the start and the rejected step."""
    tried, rescued = [], []
    original = Controller._corrected_step

    def spy(self, data, sol, ev, cand, *args):
        out = original(self, data, sol, ev, cand, *args)
        excess = float(np.max(np.maximum(cand.violation, 0.0) - sol.s))
        tried.append(excess)
        if out is not None:
            rescued.append((excess, out[0].merit, ev.merit, cand.merit, out[1]))
        return out

    monkeypatch.setattr(Controller, "_corrected_step", spy)
    ctrl = Controller()
    cfg = ControllerConfig(horizon=10, kappa=0.0, scp=SCPParams(second_order=True))
    state, plan, s = start_state(ucb, 1.0), None, 1.0
    for _ in range(15):
        plan = ctrl.plan(state, models, cfg, previous=plan, track=ucb, s_hint=s)
        assert plan.status != "fallback", plan.reason
        state = step(state, plan.control, 0.2, CAR)
        s = ucb.project(state[:2], s).s
    assert len(rescued) >= 5, (len(tried), len(rescued))
    for excess, merit, start, rejected, ratio in rescued:
        assert excess > 1e-9  # only where the rows were violated beyond the prediction
        assert merit < start and merit < rejected and ratio >= SCPParams().r0


def test_curvature_reaches_the_same_optimum_in_fewer_iterations(models, ucb):
    """Sampled track problems, both SCPs run to a tight tolerance from the same start. The problem is
    nonconvex, so the two may end in different local optima; where they end in the same one (a gap
    below 1e-3) the merits agree to 1e-6, and that must be most of them. Nowhere is the curvature
    SCP's optimum worse."""
    ctrl = Controller()
    rng = np.random.default_rng(3)
    same, iterations = 0, {"hessian": [], "none": []}
    for _ in range(8):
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
        gap = (merits["hessian"] - merits["none"]) / abs(merits["none"])
        assert gap <= 1e-6
        if abs(gap) < 1e-3:
            same += 1
            assert abs(gap) <= 1e-6
    assert same >= 6
    assert np.median(iterations["hessian"]) < 0.5 * np.median(iterations["none"])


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
