"""Smoke test of the benchmark (`app.py bench`): a few seconds on problems from short runs."""

import math

import numpy as np
import pytest

from rhalc_viz.experiments import bench as _bench
from rhalc_viz.control import DEFAULT_KAPPA, Controller


@pytest.fixture(scope="module")
def problems():
    """One problem per mode from short closed-loop runs (N = 25 models need >= 25 rows)."""
    rng = np.random.default_rng(0)
    out = {}
    run = _bench.capture_run("online-al", 0, steps=2, racing_steps=2)
    assert run.source == "online-al/seed0"
    out["rhalc"] = _bench.sample_problems(run, "rhalc", 1, rng)
    out["tracking"] = _bench.sample_problems(run, "tracking", 1, rng)
    run = _bench.capture_run("oed", 0, steps=2)
    out["oed"] = _bench.sample_problems(run, "oed", 1, rng)
    return out


def test_problems_are_real_controller_calls(problems):
    for mode, probs in problems.items():
        (p,) = probs
        assert p.config.mode == mode and p.config.horizon == 5
        assert p.state.shape == (4,) and np.all(np.isfinite(p.state))
        assert (p.track is None) == (mode == "oed")
        rows = p.data_rows(25)
        assert rows.stop - rows.start == 25 and rows.stop <= len(p.data)
        for H in (5, 10, 20):
            U = p.warm_start(H)
            assert U is None or U.shape == (H, 2)


def test_rows_have_the_documented_keys(problems):
    with_casadi = _bench.casadi_available()
    settings = _bench.BenchSettings(seeds=(0,), per_seed=1, configs=((5, 25),), ipopt_configs=((5, 25),))
    rows = _bench.bench_rows(problems, settings, with_casadi).rows
    backends = {"native", "cvxpy"} | ({"ipopt"} if with_casadi else set())
    margins = {(m, _bench.KAPPA_SOLVER) for m in ("rhalc", "tracking")} if DEFAULT_KAPPA > 0 else set()
    assert {(r["mode"], r["backend"]) for r in rows} == {(m, b) for m in _bench.MODES for b in backends} | margins
    assert sum(r["problems"] for r in rows) == _bench.count_solves(problems, settings, with_casadi)
    for r in rows:
        if r["backend"] == _bench.KAPPA_SOLVER:
            assert r["kappa"] == DEFAULT_KAPPA and r["time_ratio_vs_native"] > 0
    for r in rows:
        assert set(_bench.ROW_KEYS) <= set(r)
        assert r["H"] == 5 and r["N"] == 25 and r["problems"] == 1
        assert isinstance(r["mode"], str) and isinstance(r["backend"], str)
        for key in ("step_ms_median", "step_ms_p90", "step_cpu_ms_median", "iterations_median"):
            assert isinstance(r[key], float) and math.isfinite(r[key]) and r[key] >= 0, (key, r)
        if r["backend"] == "ipopt":
            assert r["qp_ms_median"] is None and r["gp_ms_median"] is None
            assert isinstance(r["objective_gap_median"], float) and math.isfinite(r["objective_gap_median"])
        else:
            assert isinstance(r["qp_ms_median"], float) and isinstance(r["gp_ms_median"], float)
            assert r["objective_gap_median"] is None
        if r["backend"] == "cvxpy":  # the same QPs; accept/reject decisions may still part the paths a little
            assert r["merit_vs_native_max"] < 1e-2
    table = _bench.format_table(rows)
    assert len(table.splitlines()) == len(rows) + 2
    assert any(line.startswith("target native") for line in _bench.summarize(rows))


@pytest.mark.parametrize("mode", ["rhalc", "oed"])
def test_ipopt_peer_solves_the_controllers_problem(problems, mode):
    pytest.importorskip("casadi")
    (p,) = problems[mode]
    ctrl = Controller("native")
    models = _bench.ModelCache().get(p, 25)
    prepared = _bench.prepared_starts(ctrl.car, p, models, 5)
    config, start = prepared.config, prepared.starts[0]
    peer = _bench.IpoptPeer(mode, 5, 25, start.constraints.e.size)
    out = peer.solve(p.state, models, config, start, ctrl.car)
    U = out.inputs
    assert U.shape == (5, 2) and np.all(np.isfinite(U))
    assert np.all(U >= ctrl.car.u_min - 1e-12) and np.all(U <= ctrl.car.u_max + 1e-12)
    merit = _bench.merit_at(ctrl, U, p, models, config, start)
    # the CasADi problem is the controller's: IPOPT's objective is our merit at its inputs
    assert abs(out.objective - merit) <= 1e-5 * max(1.0, abs(merit)) + 1e-3
    assert merit <= start.rollout.merit + 1e-6 * max(1.0, abs(start.rollout.merit))
    # the SCP's merit is phi with the rows of its start; IPOPT from the same starts is close
    plan = _bench.time_scp(ctrl, p, models, 5).plan
    if len(prepared.starts) == 1:
        assert _bench.merit_at(ctrl, plan.inputs, p, models, config, start) == pytest.approx(
            plan.merit, rel=1e-9, abs=1e-9)
    best = _bench.time_ipopt(lambda *key: peer, ctrl.car, p, models, 5)
    assert abs(best.merit - plan.merit) <= 0.5 * max(1.0, abs(plan.merit))
