"""`rhalc_viz.control.dense_qp.DenseQP` (DAQP + KKT check, slack form by NativeQP): optima of known
value, agreement with NativeQP, the slack form where the slack-free problem cannot be used, the
statuses of bad data, and the warm start."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy import optimize

from rhalc_viz.control.dense_qp import DenseQP
from rhalc_viz.control.qp import NativeQP, QPData, model_objective

TAU = 1e6


def shape_of(d: QPData) -> tuple[int, int, int, int]:
    return d.W.shape[1], d.W.shape[0], d.T.shape[0], d.G.shape[0]


def exact_objective(d: QPData, du: np.ndarray) -> float:
    return model_objective(d, du, np.maximum(d.G @ du - d.h, 0.0))


def random_data(rng: np.random.Generator, H: int, lp: bool = False, feasible: bool = True) -> QPData:
    """A random subproblem of the controller's shapes (2H inputs, 4H residuals, 3H GP inputs with the
    causal zeros, 4H penalised rows). feasible: h >= 0, so du = 0 satisfies every row."""
    n, n_quad, n_trust, n_pen = 2 * H, 4 * H, 3 * H, 4 * H
    W = np.zeros((n_quad, n)) if lp else np.vstack([rng.normal(size=(2 * H, n)) * 0.5, np.diag(np.full(n, 0.3))])
    T = rng.normal(size=(n_trust, n)) * 0.3
    for k in range(H):
        T[3 * k : 3 * k + 3, 2 * k :] = 0.0
    rho = float(rng.uniform(0.05, 0.5))
    h = rng.normal(size=n_pen) * 0.1
    return QPData(W=W, w0=rng.normal(size=n_quad), c=rng.normal(size=n) * (3.0 if lp else 1.0),
                  lb=-rho * rng.uniform(0.2, 1.0, n), ub=rho * rng.uniform(0.2, 1.0, n), T=T, rho=rho,
                  G=rng.normal(size=(n_pen, n)) * 0.3, h=np.abs(h) if feasible else h, tau=TAU)


def diagonal_data(H: int, diag, target, *, G=None, h=None, box: float = 1.0, tau: float = TAU) -> QPData:
    """minimise sum diag_i (du_i - target_i)^2 in the box [-box, box] (T = 0), with optional penalised rows."""
    n = 2 * H
    diag, target = np.broadcast_to(diag, n).astype(float), np.broadcast_to(target, n).astype(float)
    G = np.zeros((1, n)) if G is None else np.atleast_2d(G)
    h = np.ones(G.shape[0]) if h is None else np.asarray(h, dtype=float)
    return QPData(W=np.diag(np.sqrt(diag)), w0=-np.sqrt(diag) * target, c=np.zeros(n),
                  lb=np.full(n, -box), ub=np.full(n, box), T=np.zeros((3 * H, n)), rho=0.5, G=G, h=h, tau=tau)


def solve(d: QPData):
    qp = DenseQP(*shape_of(d))
    return qp, qp.solve(d)


def test_box_vertex():
    """The unconstrained minimiser lies beyond the box in every coordinate: du is the nearest vertex."""
    target = np.array([3.0, -2.0, 1.5, -4.0, 2.5, -1.2, 8.0, -3.0, 1.1, -1.1])
    qp, r = solve(diagonal_data(5, np.linspace(0.5, 2.0, 10), target))
    assert r.status == "Solved" and qp.polished and not qp.slack_form
    np.testing.assert_allclose(r.du, np.sign(target), atol=1e-12, rtol=0)
    np.testing.assert_array_equal(r.s, 0.0)


def test_interior_least_squares():
    """No bound active: du is the least-squares solution of W du = -w0 (minus c's share)."""
    rng = np.random.default_rng(1)
    n = 10
    W = rng.normal(size=(20, n))
    du_star = rng.uniform(-0.3, 0.3, n)
    d = QPData(W=W, w0=-W @ du_star, c=np.zeros(n), lb=np.full(n, -1.0), ub=np.full(n, 1.0),
               T=rng.normal(size=(15, n)) * 0.01, rho=1.0, G=rng.normal(size=(20, n)) * 0.1, h=np.full(20, 5.0),
               tau=TAU)
    qp, r = solve(d)
    assert r.status == "Solved" and qp.polished and not qp.slack_form
    np.testing.assert_allclose(r.du, du_star, atol=1e-10, rtol=0)


def test_row_that_cannot_hold_gets_a_slack():
    """Row 0 asks du_0 <= -2 in the box [-1, 1]: the slack-free problem is infeasible, the slack form
    pushes du_0 to -1 (every unit costs tau) with s_0 = 1; row 1 (du_1 <= 0.5) holds with s_1 = 0."""
    n = 10
    G = np.zeros((2, n))
    G[0, 0] = G[1, 1] = 1.0
    qp, r = solve(diagonal_data(5, 1.0, 0.3, G=G, h=[-2.0, 0.5]))
    assert qp.slack_form
    assert r.status == "Solved" and qp.polished
    expected = np.full(n, 0.3)
    expected[0] = -1.0
    np.testing.assert_allclose(r.du, expected, atol=1e-9, rtol=0)
    np.testing.assert_allclose(r.s, [1.0, 0.0], atol=1e-9, rtol=0)


@pytest.mark.parametrize("weight", [1e7, 1e3], ids=["above_tau", "below_tau"])
def test_multiplier_above_tau_uses_the_slack_form(weight):
    """weight (du_0 - 1)^2 against the row du_0 <= 0: its slack-free multiplier is 2 weight. Above tau
    the penalised optimum violates the row, du_0 = 1 - tau / (2 weight), s_0 = du_0; below tau it
    holds, du_0 = 0, and the slack-free optimum is the answer."""
    n = 10
    G = np.zeros((1, n))
    G[0, 0] = 1.0
    diag = np.ones(n)
    diag[0] = weight
    target = np.zeros(n)
    target[0] = 1.0
    qp, r = solve(diagonal_data(5, diag, target, G=G, h=[0.0], box=2.0))
    assert r.status == "Solved" and qp.polished
    du0 = max(0.0, 1.0 - TAU / (2 * weight))
    assert qp.slack_form == (2 * weight > TAU)
    np.testing.assert_allclose(r.du[0], du0, atol=1e-9, rtol=0)
    np.testing.assert_allclose(r.s, [du0], atol=1e-9, rtol=0)
    np.testing.assert_allclose(r.du[1:], 0.0, atol=1e-12)


@pytest.mark.parametrize("H", [5, 10])
@pytest.mark.parametrize("feasible", [True, False], ids=["feasible", "violated_rows"])
def test_agrees_with_native(H, feasible):
    """Random QPs (P positive definite, a unique optimum): the same du as NativeQP to 1e-7."""
    rng = np.random.default_rng(10 * H + feasible)
    shape = shape_of(random_data(rng, H))
    dense, native = DenseQP(*shape), NativeQP(*shape)
    for _ in range(8):
        d = random_data(rng, H, feasible=feasible)
        a, b = dense.solve(d), native.solve(d)
        assert a.status == b.status == "Solved"
        scale = 1.0 + np.abs(b.du).max()
        np.testing.assert_allclose(a.du, b.du, atol=1e-7 * scale, rtol=0)
        np.testing.assert_allclose(a.s, b.s, atol=1e-7 * scale, rtol=0)


@pytest.mark.parametrize("feasible", [True, False], ids=["feasible", "violated_rows"])
def test_lp_matches_independent_simplex(feasible):
    """OED mode's LP (W = 0): the optimum need not be unique, so compare objectives with HiGHS', both
    with the slacks eliminated (HiGHS' own s are feasible only to 1e-7, which tau turns into ~0.1)."""
    rng = np.random.default_rng(11 + feasible)
    for _ in range(4):
        d = random_data(rng, 5, lp=True, feasible=feasible)
        n, m, nt = d.lb.size, d.h.size, d.T.shape[0]
        A_ub = np.block([[d.T, np.zeros((nt, m))], [-d.T, np.zeros((nt, m))], [d.G, -np.eye(m)]])
        b_ub = np.concatenate([np.full(2 * nt, d.rho), d.h])
        bounds = list(zip(d.lb, d.ub)) + [(0, None)] * m
        ref = optimize.linprog(np.concatenate([d.c, np.full(m, d.tau)]), A_ub=A_ub, b_ub=b_ub, bounds=bounds,
                               method="highs")
        assert ref.status == 0
        qp = DenseQP(*shape_of(d))
        r = qp.solve(d)
        assert r.status == "Solved"
        if feasible:  # du = 0 is feasible and the multipliers are far below tau: DAQP's slack-free LP
            assert not qp.slack_form
        f, f_ref = exact_objective(d, r.du), exact_objective(d, ref.x[:n])
        assert abs(f - f_ref) <= 1e-9 * max(1.0, abs(f_ref))
        assert np.all(np.abs(d.T @ r.du) <= d.rho + 1e-9) and np.all((d.lb - 1e-12 <= r.du) & (r.du <= d.ub + 1e-12))


def test_warm_start_gives_the_same_optimum():
    """What rejected / accepted SCP steps do to rho: warm and cold give the same du; on the box vertex
    the active set stays, so every solve after the first is warm."""
    rng = np.random.default_rng(21)
    for d, stays in ((random_data(rng, 5), False), (diagonal_data(5, 1.0, [2.0, -2.0] * 5), True)):
        warm, cold = DenseQP(*shape_of(d)), DenseQP(*shape_of(d))
        cold.warm_start = False
        hits = []
        for rho in [0.3, 0.15, 0.075, 0.0375, 0.0375, 0.075]:
            di = dataclasses.replace(d, rho=rho, lb=np.maximum(d.lb, -rho), ub=np.minimum(d.ub, rho))
            a, b = warm.solve(di), cold.solve(di)
            hits.append(warm.warm)
            assert a.status == b.status == "Solved" and not cold.warm
            np.testing.assert_allclose(a.du, b.du, atol=1e-9, rtol=0)
        assert hits[0] is False
        if stays:
            assert hits == [False] + [True] * 5
            np.testing.assert_allclose(a.du, [0.075, -0.075] * 5, atol=1e-12, rtol=0)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "numpy"])
def test_invalid_data_is_not_ok(compiled):
    rng = np.random.default_rng(31)
    d = random_data(rng, 5)
    h = d.h.copy()
    h[3] = np.nan
    W = d.W.copy()
    W[0, 0] = np.inf
    qp = DenseQP(*shape_of(d), compiled=compiled)
    for name, bad in {"nan_h": dataclasses.replace(d, h=h), "inf_W": dataclasses.replace(d, W=W),
                      "nan_lb": dataclasses.replace(d, lb=np.full_like(d.lb, np.nan)),
                      "nan_rho": dataclasses.replace(d, rho=float("nan")),
                      "negative_rho": dataclasses.replace(d, rho=-0.1),
                      "negative_tau": dataclasses.replace(d, tau=-1.0)}.items():
        r = qp.solve(bad)
        assert not r.ok and r.status == "InvalidData", name
        assert np.all(np.isnan(r.du)) and np.all(np.isnan(r.s)), name
    assert qp.solve(d).status == "Solved"


def test_infeasible_is_not_ok():
    d = random_data(np.random.default_rng(32), 5)
    r = DenseQP(*shape_of(d)).solve(dataclasses.replace(d, lb=d.ub + 0.1))  # empty box
    assert not r.ok and r.status == "PrimalInfeasible"
    assert np.all(np.isnan(r.du)) and np.all(np.isnan(r.s))


def test_wrong_shape_raises():
    d = random_data(np.random.default_rng(34), 5)
    qp = DenseQP(*shape_of(d))
    with pytest.raises(ValueError, match="shape"):
        qp.solve(dataclasses.replace(d, h=d.h[:-1]))
    with pytest.raises(ValueError, match="shape"):
        DenseQP(10, 20, 15, 20).solve(random_data(np.random.default_rng(35), 6))


@pytest.mark.parametrize("scale", [1e150, 1e-150])
def test_extreme_data_is_not_marked_ok_with_garbage(scale):
    """Absurdly scaled data may fail, but an ok result must still be a feasible point."""
    d = random_data(np.random.default_rng(33), 5)
    bad = dataclasses.replace(d, W=d.W * scale, w0=d.w0 * scale)
    qp = DenseQP(*shape_of(d))
    r = qp.solve(bad)
    if r.ok:
        assert np.all((d.lb - 1e-9 <= r.du) & (r.du <= d.ub + 1e-9))
        assert np.all(np.abs(d.T @ r.du) <= d.rho + 1e-9)
        np.testing.assert_allclose(r.s, np.maximum(d.G @ r.du - d.h, 0.0), atol=1e-7)
    else:
        assert np.all(np.isnan(r.du)) and np.all(np.isnan(r.s))
    assert qp.solve(d).status == "Solved"


def test_lp_warm_start_is_not_used():
    """With a singular P (OED's LP) the optimum need not be unique, so, as in NativeQP, DAQP starts cold."""
    d = random_data(np.random.default_rng(23), 5, lp=True)
    qp = DenseQP(*shape_of(d))
    a, b = qp.solve(d), qp.solve(d)
    assert not qp.warm and a.status == b.status == "Solved"
    np.testing.assert_array_equal(a.du, b.du)


@pytest.mark.parametrize("H", [5, 10])
def test_the_compiled_assembly_and_certificate_agree_with_numpy(H):
    """The compiled assembly and KKT check (`_kernels.qp_assemble`, `kkt_ok`; the default where numba
    imports) against numpy's: on random subproblems, least squares and LPs, with and without rows
    that cannot hold, the same status, form and certificate and the same du; and the same verdict at
    DAQP's optimum and at points moved off it."""
    import daqp

    rng = np.random.default_rng(40 + H)
    for i in range(40):
        d = random_data(rng, H, lp=i % 4 == 0, feasible=i % 2 == 0)
        fast, ref = DenseQP(*shape_of(d)), DenseQP(*shape_of(d), compiled=False)
        a, b = fast.solve(d), ref.solve(d)
        assert (a.status, fast.slack_form, fast.polished) == (b.status, ref.slack_form, ref.polished)
        np.testing.assert_allclose(a.du, b.du, atol=1e-12, rtol=0)
        if fast.slack_form:
            continue
        P = 2.0 * d.W.T @ d.W
        q = 2.0 * d.W.T @ d.w0 + d.c
        x, _, flag, info = daqp.solve(P, q, ref._A, ref._bu, ref._bl, None, primal_tol=1e-10)
        lam = info["lam"]
        inactive = np.flatnonzero(lam == 0)
        for name, (xi, lam_i, want) in {
            "optimum": (x, lam, True),
            "moved": (x + 1e-5, lam, False),
            "inactive row with a multiplier": (x, np.where(np.arange(lam.size) == inactive[0], 1e-3, lam), False),
            "penalised row above tau": (x, np.where(np.arange(lam.size) == lam.size - 1, 2 * TAU, lam), False),
        }.items():
            verdicts = fast._kkt_ok(P, q, xi, lam_i, TAU), ref._kkt_ok(P, q, xi, lam_i, TAU)
            assert verdicts == (want, want), name
