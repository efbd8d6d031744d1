"""The SCP subproblem QP (`rhalc_viz.control.qp`): both backends, optimality, and failure statuses.

Invalid data (NaN/inf, rho < 0, tau < 0) is reported as a not-ok result with status "InvalidData"
and NaN du/s rather than raised, so the SCP treats it like any failed subproblem; only wrong array
shapes (a programming error) raise ValueError.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy import optimize

from rhalc_viz.control.qp import CvxpyQP, NativeQP, QPData, model_objective

TAU = 1e6  # the paper's exact-penalty weight


def make_data(rng: np.random.Generator, H: int, lp: bool, n_pen_per_step: int = 4, tau: float = TAU) -> QPData:
    """A random feasible subproblem with the controller's structure (du = 0 is always feasible)."""
    n, n_quad, n_trust, n_pen = 2 * H, 4 * H, 3 * H, n_pen_per_step * H
    if lp:
        W = np.zeros((n_quad, n))
    else:
        W = np.vstack([rng.normal(size=(2 * H, n)) * 0.5, np.diag(np.full(n, 0.3))])
    T = rng.normal(size=(n_trust, n)) * 0.3
    for k in range(H):  # causal: the GP inputs of step k depend on the inputs before k only
        T[3 * k : 3 * k + 3, 2 * k :] = 0.0
    rho = float(rng.uniform(0.05, 0.5))
    return QPData(
        W=W,
        w0=rng.normal(size=n_quad),
        c=rng.normal(size=n) * (3.0 if lp else 1.0),
        lb=-rho * rng.uniform(0.2, 1.0, n),
        ub=rho * rng.uniform(0.2, 1.0, n),
        T=T,
        rho=rho,
        G=rng.normal(size=(n_pen, n)) * 0.3,
        h=rng.normal(size=n_pen) * 0.1,  # some rows start violated: the penalties are active
        tau=tau,
    )


def shape_of(d: QPData) -> tuple[int, int, int, int]:
    return d.W.shape[1], d.W.shape[0], d.T.shape[0], d.G.shape[0]


def exact_objective(d: QPData, du: np.ndarray) -> float:
    """The objective with the slacks eliminated: s = max(0, G du - h)."""
    return model_objective(d, du, np.maximum(d.G @ du - d.h, 0.0))


def assert_feasible(d: QPData, du: np.ndarray, s: np.ndarray, tol: float = 1e-7) -> None:
    assert np.all(du <= d.ub + tol) and np.all(du >= d.lb - tol)
    assert np.all(np.abs(d.T @ du) <= d.rho + tol)
    assert np.all(s >= -tol)
    assert np.all(d.G @ du - s <= d.h + tol)
    # the slacks are the minimal ones (anything larger only costs tau)
    np.testing.assert_allclose(s, np.maximum(d.G @ du - d.h, 0.0), atol=tol)


_BACKENDS: dict[tuple, tuple[NativeQP, CvxpyQP]] = {}


def backends(shape) -> tuple[NativeQP, CvxpyQP]:
    """One pair per shape for the whole module (building the cvxpy problem is the slow part)."""
    if shape not in _BACKENDS:
        _BACKENDS[shape] = NativeQP(*shape), CvxpyQP(*shape)
    return _BACKENDS[shape]


@pytest.mark.parametrize("H", [5, 10])
@pytest.mark.parametrize("lp", [False, True], ids=["qp", "lp"])
def test_backends_agree(H, lp):
    rng = np.random.default_rng(100 * H + lp)
    for _ in range(3):
        d = make_data(rng, H, lp)
        native, cvx = backends(shape_of(d))
        a, b = native.solve(d), cvx.solve(d)
        assert a.status == "Solved" and b.status == "Solved"
        assert a.ok and b.ok
        np.testing.assert_allclose(a.du, b.du, atol=1e-6, rtol=0)
        np.testing.assert_allclose(a.s, b.s, atol=1e-6, rtol=0)
        assert_feasible(d, a.du, a.s)
        assert a.seconds > 0 and b.seconds > 0


def test_cvxpy_problem_is_dpp():
    assert CvxpyQP(10, 20, 15, 20).problem.is_dpp()


def test_area_box_shape():
    """6H penalised rows (the OED area box) work the same way."""
    rng = np.random.default_rng(7)
    d = make_data(rng, 5, lp=True, n_pen_per_step=6)
    a, b = NativeQP(*shape_of(d)).solve(d), CvxpyQP(*shape_of(d)).solve(d)
    assert a.status == b.status == "Solved"
    np.testing.assert_allclose(a.du, b.du, atol=1e-6, rtol=0)


@pytest.mark.parametrize("lp", [False, True], ids=["qp", "lp"])
def test_no_feasible_point_is_better(lp):
    """Optimality against many random feasible points and small feasible moves (the problem is convex)."""
    rng = np.random.default_rng(3 + lp)
    d = make_data(rng, 5, lp)
    r = NativeQP(*shape_of(d)).solve(d)
    assert r.status == "Solved"
    assert_feasible(d, r.du, r.s)
    f_star = exact_objective(d, r.du)
    assert abs(model_objective(d, r.du, r.s) - f_star) <= 1e-9 * max(1.0, abs(f_star))
    # random feasible points: uniform in the box, kept if inside the trust region
    pts = rng.uniform(d.lb, d.ub, size=(4000, d.lb.size))
    pts = pts[np.all(np.abs(pts @ d.T.T) <= d.rho, axis=1)]
    assert len(pts) > 50
    tol = 1e-9 * max(1.0, abs(f_star))
    for p in pts[:300]:
        assert f_star <= exact_objective(d, p) + tol
        for t in (1e-4, 1e-2):  # still feasible (convex set); a local improvement would show here
            assert f_star <= exact_objective(d, r.du + t * (p - r.du)) + tol


def _linprog_reference(d: QPData) -> np.ndarray:
    n, m, nt = d.lb.size, d.h.size, d.T.shape[0]
    A_ub = np.block([[d.T, np.zeros((nt, m))], [-d.T, np.zeros((nt, m))], [d.G, -np.eye(m)]])
    b_ub = np.concatenate([np.full(2 * nt, d.rho), d.h])
    bounds = [(lo, hi) for lo, hi in zip(d.lb, d.ub)] + [(0, None)] * m
    res = optimize.linprog(np.concatenate([d.c, np.full(m, d.tau)]), A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs")
    assert res.status == 0
    return res.x[:n]


def test_lp_matches_independent_simplex():
    """OED mode (W = 0) is an LP: HiGHS' simplex gives the exact vertex."""
    rng = np.random.default_rng(11)
    for _ in range(3):
        d = make_data(rng, 5, lp=True)
        native, cvx = backends(shape_of(d))
        x = _linprog_reference(d)
        for r in (native.solve(d), cvx.solve(d)):
            assert r.status == "Solved"
            np.testing.assert_allclose(r.du, x, atol=1e-7, rtol=0)


@pytest.mark.parametrize("seed", [5, 6, 7])
def test_qp_matches_independent_slsqp(seed):
    """Tiny QPs (H = 2) against SLSQP on the smooth (du, s) form; a milder tau keeps SLSQP accurate."""
    rng = np.random.default_rng(seed)
    d = make_data(rng, 2, lp=False, tau=10.0)
    n, m, nt = d.lb.size, d.h.size, d.T.shape[0]
    P = 2 * d.W.T @ d.W
    q = 2 * d.W.T @ d.w0 + d.c

    def fun(x):
        return 0.5 * x[:n] @ P @ x[:n] + q @ x[:n] + d.tau * x[n:].sum()

    def jac(x):
        return np.concatenate([P @ x[:n] + q, np.full(m, d.tau)])

    A = np.block([[d.T, np.zeros((nt, m))], [-d.T, np.zeros((nt, m))], [d.G, -np.eye(m)]])
    b = np.concatenate([np.full(2 * nt, d.rho), d.h])
    cons = [{"type": "ineq", "fun": lambda x: b - A @ x, "jac": lambda x: -A}]
    bounds = [(lo, hi) for lo, hi in zip(d.lb, d.ub)] + [(0, None)] * m
    x0 = np.concatenate([np.zeros(n), np.maximum(0.0, -d.h)])  # feasible start
    ref = optimize.minimize(fun, x0, jac=jac, bounds=bounds, constraints=cons, method="SLSQP",
                            options={"ftol": 1e-12, "maxiter": 1000})
    # scipy >= 1.16's SLSQP can end with status 8 (no descent left for its line search) at the
    # optimum itself; the comparison below checks the point either way.
    assert ref.success or ref.status == 8, ref.message
    native, cvx = NativeQP(*shape_of(d)), CvxpyQP(*shape_of(d))
    for r in (native.solve(d), cvx.solve(d)):
        assert r.status == "Solved"
        np.testing.assert_allclose(r.du, ref.x[:n], atol=1e-6, rtol=0)
        assert exact_objective(d, r.du) <= exact_objective(d, ref.x[:n]) + 1e-9


def vertex_data(H: int = 5) -> QPData:
    """A subproblem whose optimum is known for every rho <= 0.5: P is diagonal and the unconstrained
    minimiser lies beyond the box in every coordinate, while the trust and penalty rows stay slack
    (|T du| <= 0.2 rho, G du - h < 0). So du is the box's vertex nearest to it, with the same active
    set at every radius and multipliers of order one: a warm start must be certified."""
    n = 2 * H
    rng = np.random.default_rng(21)
    diag = rng.uniform(0.5, 1.5, n)
    c = -rng.choice([-1.0, 1.0], n) * rng.uniform(2.0, 4.0, n)  # |c| / diag >= 1.3 > 0.5
    T = rng.uniform(-1, 1, (3 * H, n)) * 0.02  # |T du| <= 0.02 * n * rho = 0.2 rho
    return QPData(W=np.vstack([np.zeros((2 * H, n)), np.diag(np.sqrt(diag))]), w0=np.zeros(4 * H), c=c,
                  lb=np.full(n, -1.0), ub=np.full(n, 1.0), T=T, rho=0.5,
                  G=rng.normal(size=(4 * H, n)) * 0.1, h=np.full(4 * H, 10.0), tau=TAU)


@pytest.mark.parametrize("backend", [NativeQP, CvxpyQP])
def test_warm_start_is_certified_where_the_active_set_stays(backend):
    """Both backends first try the previous active set. Where it stays (the vertex of `vertex_data`)
    every solve after the first is warm, and lands on the known optimum, as the cold solve does."""
    d = vertex_data()
    warm, cold = backend(*shape_of(d)), backend(*shape_of(d))
    cold.warm_start = False
    optimum_sign = -np.sign(d.c)  # the unconstrained minimiser -c / diag, clipped into the box
    hits = []
    for rho in [0.3, 0.15, 0.075, 0.0375, 0.0375, 0.075]:  # what rejected / accepted SCP steps do to rho
        di = dataclasses.replace(d, rho=rho, lb=np.full_like(d.lb, -rho), ub=np.full_like(d.ub, rho))
        a, b = warm.solve(di), cold.solve(di)
        hits.append(warm.warm)
        assert a.status == b.status == "Solved"
        np.testing.assert_allclose(a.du, rho * optimum_sign, atol=1e-9, rtol=0)
        np.testing.assert_allclose(b.du, rho * optimum_sign, atol=1e-9, rtol=0)
        assert not cold.warm
    assert hits == [False] + [True] * 5


@pytest.mark.parametrize("backend", [NativeQP, CvxpyQP])
def test_warm_start_gives_the_same_optimum(backend):
    """Where the active set moves, a warm start that is certified is the cold solve's optimum."""
    rng = np.random.default_rng(21)
    d = make_data(rng, 5, lp=False)
    warm, cold = backend(*shape_of(d)), backend(*shape_of(d))
    cold.warm_start = False
    for rho in [0.3, 0.15, 0.075, 0.0375, 0.0375, 0.075]:
        di = dataclasses.replace(d, rho=rho, lb=np.maximum(d.lb, -rho), ub=np.minimum(d.ub, rho))
        a, b = warm.solve(di), cold.solve(di)
        assert a.status == b.status == "Solved"
        np.testing.assert_allclose(a.du, b.du, atol=1e-8, rtol=0)


def test_lp_warm_start_is_not_used():
    """With a singular P the optimum need not be unique, so the warm start is skipped."""
    rng = np.random.default_rng(22)
    d = make_data(rng, 5, lp=True)
    qp = NativeQP(*shape_of(d))
    qp.solve(d)
    qp.solve(d)
    assert not qp.warm and qp.iterations > 0


def _bad(d: QPData):
    h = d.h.copy()
    h[3] = np.nan
    W = d.W.copy()
    W[0, 0] = np.inf
    return {
        "nan_h": dataclasses.replace(d, h=h),
        "inf_W": dataclasses.replace(d, W=W),
        "nan_rho": dataclasses.replace(d, rho=float("nan")),
        "negative_rho": dataclasses.replace(d, rho=-0.1),
        "negative_tau": dataclasses.replace(d, tau=-1.0),
    }


@pytest.mark.parametrize("backend", ["native", "cvxpy"])
def test_invalid_data_is_not_ok(backend):
    rng = np.random.default_rng(31)
    d = make_data(rng, 5, lp=False)
    qp = backends(shape_of(d))[0 if backend == "native" else 1]
    for name, bad in _bad(d).items():
        r = qp.solve(bad)
        assert not r.ok, name
        assert r.status == "InvalidData", name
        assert np.all(np.isnan(r.du)) and np.all(np.isnan(r.s)), name
    assert qp.solve(d).status == "Solved"  # a failure leaves no state behind


@pytest.mark.parametrize("backend", ["native", "cvxpy"])
def test_infeasible_is_not_ok(backend):
    rng = np.random.default_rng(32)
    d = make_data(rng, 5, lp=False)
    qp = backends(shape_of(d))[0 if backend == "native" else 1]
    r = qp.solve(dataclasses.replace(d, lb=d.ub + 0.1))  # empty box
    assert not r.ok
    assert r.status == "PrimalInfeasible"
    assert np.all(np.isnan(r.du))


@pytest.mark.parametrize("backend", ["native", "cvxpy"])
@pytest.mark.parametrize("scale", [1e150, 1e-150])
def test_extreme_data_is_not_marked_ok_with_garbage(backend, scale):
    """Absurdly scaled data may fail, but an ok result must still be a feasible, certified point."""
    rng = np.random.default_rng(33)
    d = make_data(rng, 5, lp=False)
    qp = backends(shape_of(d))[0 if backend == "native" else 1]
    bad = dataclasses.replace(d, W=d.W * scale, w0=d.w0 * scale)
    r = qp.solve(bad)
    if r.ok:
        assert_feasible(bad, r.du, r.s)
    else:
        assert np.all(np.isnan(r.du))
    assert qp.solve(d).status == "Solved"


@pytest.mark.parametrize("backend", [NativeQP, CvxpyQP])
def test_wrong_shape_raises(backend):
    rng = np.random.default_rng(34)
    d = make_data(rng, 5, lp=False)
    qp = backend(*shape_of(d)) if backend is NativeQP else backends(shape_of(d))[1]
    with pytest.raises(ValueError, match="shape"):
        qp.solve(dataclasses.replace(d, h=d.h[:-1]))
