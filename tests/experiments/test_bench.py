"""Smoke test of the benchmark (`app.py bench`): a few seconds on problems from short runs."""

import dataclasses
import math

import numpy as np
import pytest

from rhalc_viz.control import DEFAULT_KAPPA, Controller, ControllerConfig
from rhalc_viz.experiments.bench.ipopt import IpoptPeer, casadi_available
from rhalc_viz.experiments.bench.problems import (
    MODES,
    OED_STEPS,
    ONLINE_STEPS,
    RUN_ROWS,
    ModelCache,
    capture_run,
    capture_scenario,
    sample_problems,
)
from rhalc_viz.experiments.bench.report import (
    TARGETS,
    evaluate_target,
    format_growth,
    format_table,
    format_target,
    growth_exponent,
    growth_fits,
)
from rhalc_viz.experiments.bench.solves import (
    H_SIZES,
    KAPPA_SOLVER,
    N_SIZES,
    ROW_KEYS,
    SCP_SOLVERS,
    BenchSettings,
    bench_rows,
    merit_at,
    prepared_starts,
    row_groups,
    solvers_for,
    time_ipopt,
)
from rhalc_viz.sim.config import SimConfig


@pytest.fixture(scope="module")
def problems():
    """One problem per mode from short closed-loop runs (N = 25 models need >= 25 rows)."""
    rng = np.random.default_rng(0)
    out = {}
    calls = capture_run("online-al", 0, steps=2, racing_steps=2)
    assert {c.source for c in calls} == {"online-al/seed0"}
    # 50 initial points + one row per learning step, none pruned: RUN_ROWS - 50 steps give RUN_ROWS rows
    assert all(len(c.data) == 52 for c in calls)
    racing = [c for c in calls if c.phase == "racing"]
    assert len(racing) == 2 and racing[0].previous is None  # a fresh lap from the start line
    out["rhalc"] = sample_problems(calls, "rhalc", 1, rng)
    out["tracking"] = sample_problems(calls, "tracking", 1, rng)
    out["oed"] = sample_problems(capture_run("oed", 0, steps=2), "oed", 1, rng)
    return out


def test_problems_are_real_controller_calls(problems):
    for mode, probs in problems.items():
        (p,) = probs
        assert p.config.mode == mode and p.config.horizon == 5
        assert p.state.shape == (4,) and np.all(np.isfinite(p.state))
        assert (p.track is None) == (mode == "oed")
        rows = p.data_rows(25)
        assert rows.stop - rows.start == 25 and rows.stop <= len(p.data)
        for H in H_SIZES:
            U = p.warm_start(H)
            assert U is None or U.shape == (H, 2)


def test_the_capture_reaches_the_max_data_bound():
    assert RUN_ROWS == SimConfig().max_data == max(N_SIZES)
    assert H_SIZES == (5, 10, 20, 30)
    for name, steps in (("online-al", ONLINE_STEPS), ("oed", OED_STEPS)):
        sc = capture_scenario(name, steps)
        initial = sum(p.steps for p in sc.phases if p.name == "initial")
        learning = [p for p in sc.phases if p.name == "learning"]
        assert [p.steps for p in learning] == [steps] and initial + steps == RUN_ROWS
        assert all(p.fresh_start for p in sc.phases if p.name == "racing")
    # pruning starts past 110 % of max_data, so the run's rows stay in collection order
    assert RUN_ROWS <= 1.1 * SimConfig().max_data


def test_solvers_change_only_what_they_name():
    base = ControllerConfig(mode="rhalc", kappa=0.0)
    by_name = {s.name: s for s in SCP_SOLVERS}
    assert set(by_name) >= {"native", "native-linear", "native-rt1", "native-rt3", "cvxpy"}
    assert by_name["native"].config(base) == base and by_name["cvxpy"].backend == "cvxpy"
    assert by_name["native-linear"].config(base) == dataclasses.replace(
        base, scp=dataclasses.replace(base.scp, curvature="none"))
    assert base.scp.curvature != "none"  # native is the new default, native-linear the old SCP
    for k in (1, 3):
        assert by_name[f"native-rt{k}"].config(base) == dataclasses.replace(base, max_iterations=k)
    assert not base.scp.second_order and by_name["native-soc"].config(base) == dataclasses.replace(
        base, scp=dataclasses.replace(base.scp, second_order=True))
    oed = {s.name for s in solvers_for("oed")}
    assert KAPPA_SOLVER not in oed and KAPPA_SOLVER in {s.name for s in solvers_for("rhalc")}


def test_rows_have_the_documented_keys(problems):
    with_casadi = casadi_available()
    settings = BenchSettings(seeds=(0,), per_seed=1, configs=((5, 25),), ipopt_configs=((5, 25),))
    rows, _, _ = bench_rows(problems, settings, with_casadi)
    groups = row_groups(problems, settings, with_casadi)
    assert {g.mode for g in groups} == set(MODES) and all(("ipopt" in g.solvers) == with_casadi for g in groups)
    assert {(r["mode"], r["backend"]) for r in rows} == {(g.mode, s) for g in groups for s in g.solvers}
    assert sum(r["problems"] for r in rows) == sum(g.solves for g in groups)
    for r in rows:
        if r["backend"] == KAPPA_SOLVER:
            assert r["kappa"] == DEFAULT_KAPPA and r["time_ratio_vs_native"] > 0
        if r["backend"].startswith("native-rt"):  # real-time mode: at most K iterations
            assert r["iterations_median"] <= int(r["backend"][len("native-rt"):])
    for r in rows:
        assert set(ROW_KEYS) <= set(r)
        assert r["H"] == 5 and r["N"] == 25 and r["problems"] == 1
        assert isinstance(r["mode"], str) and isinstance(r["backend"], str)
        for key in ("step_ms_median", "step_ms_p90", "step_cpu_ms_median", "iterations_median"):
            assert isinstance(r[key], float) and math.isfinite(r[key]) and r[key] >= 0, (key, r)
        if r["backend"] == "ipopt":
            assert r["qp_ms_median"] is None and r["gp_ms_median"] is None and r["other_ms_median"] is None
        else:
            split = r["qp_ms_median"] + r["gp_ms_median"] + r["other_ms_median"]
            # the plan's own split covers its time; the wall time adds only the call around it
            assert 0 < split <= r["step_ms_median"] * (1 + 1e-9) + 1e-6
            assert 0 < r["kernel_ms_median"] <= r["step_ms_median"]  # a part of every step, so of the median
            assert (r["objective_gap_median"] is None) == (not with_casadi)
        if with_casadi and r["backend"] in ("ipopt", "native"):
            assert isinstance(r["objective_gap_median"], float) and math.isfinite(r["objective_gap_median"])
        if r["backend"] == "cvxpy":  # the same QPs; accept/reject decisions may still part the paths a little
            assert r["merit_vs_native_max"] < 1e-2
    if with_casadi:  # the ipopt row carries the native default's gap
        for m in MODES:
            gaps = {r["backend"]: r["objective_gap_median"] for r in rows if r["mode"] == m}
            assert gaps["ipopt"] == pytest.approx(gaps["native"])
    table = format_table(rows)
    assert len(table.splitlines()) == len(rows) + 2
    assert all(format_target(t, evaluate_target(t, rows)).startswith(f"target {t.label}: ") for t in TARGETS)


def test_growth_exponent_recovers_a_power_law():
    rng = np.random.default_rng(3)
    x = np.array([25, 50, 75, 150, 300])
    assert growth_exponent(x, 3.0 * x**1.7) == pytest.approx(1.7, abs=1e-12)
    noisy = 0.2 * x**0.5 * np.exp(rng.normal(0, 0.05, x.size))
    assert abs(growth_exponent(x, noisy) - 0.5) < 0.1
    with pytest.raises(ValueError):
        growth_exponent([75, 75], [1.0, 2.0])


def _row(mode, backend, H, N, ms, **extra):
    return dict(mode=mode, backend=backend, H=H, N=N, step_ms_median=ms, step_ms_p90=extra.pop("p90", 1.5 * ms),
                **extra)


def test_growth_fits_use_each_axis_of_the_rows():
    rows = [_row("rhalc", "native", 5, n, 0.1 * n**0.8) for n in (25, 50, 75, 150, 300)]
    rows += [_row("rhalc", "native", h, 75, 0.1 * 75**0.8 * (h / 5) ** 2.0) for h in (10, 20, 30)]
    rows += [_row("oed", "ipopt", 5, 25, 40.0)]  # one point: no fit
    fits = {(f["mode"], f["backend"], f["axis"]): f for f in growth_fits(rows, H=5, N=75)}
    assert set(fits) == {("rhalc", "native", "N"), ("rhalc", "native", "H")}
    assert fits["rhalc", "native", "N"]["exponent"] == pytest.approx(0.8)
    assert fits["rhalc", "native", "H"]["exponent"] == pytest.approx(2.0)
    assert [x for x, _ in fits["rhalc", "native", "H"]["points"]] == [5, 10, 20, 30]
    text = format_growth(list(fits.values()), H=5, N=75)
    assert "0.80" in text and "2.00" in text


def test_targets_report_pass_miss_and_margin():
    rows = [_row(m, "native", 5, n, 1.5) for m in ("oed", "rhalc") for n in (25, 150)]
    # rhalc N=150: the median 0.5 ms over, p90 inside
    rows[-1].update(step_ms_median=2.5, step_ms_p90=3.75, kernel_ms_median=2.25)
    rows.append(_row("rhalc", "native", 5, 300, 90.0))  # beyond N <= 150: not judged
    rows += [_row("rhalc", "ipopt", 5, 25, 80.0, objective_gap_median=-0.002, time_ratio_vs_native=19.0),
             _row("rhalc", "ipopt", 10, 75, 900.0, objective_gap_median=0.004, time_ratio_vs_native=30.0),
             _row("rhalc", "ipopt", 30, 75, 9e4, objective_gap_median=0.5, time_ratio_vs_native=50.0)]
    res = {t.label: evaluate_target(t, rows) for t in TARGETS}
    median5 = next(r for label, r in res.items() if label.startswith("native median <= 2"))
    assert median5["passed"] is False and median5["where"] == "rhalc H=5 N=150"
    assert median5["margin"] == pytest.approx(-0.5) and median5["missing_modes"] == ["tracking"]
    p90 = next(r for label, r in res.items() if label.startswith("native p90"))
    assert p90["passed"] is True and p90["margin"] == pytest.approx(4.0 - 3.75)
    gap = next(r for label, r in res.items() if label.startswith("SCP (native) objective"))
    assert gap["passed"] is True and gap["rows"] == 2 and gap["worst"] == pytest.approx(0.004)  # H = 30 not judged
    faster = next(r for label, r in res.items() if label.startswith("native >= 20x"))
    assert faster["passed"] is False and faster["margin"] == pytest.approx(-1.0) and faster["where"] == "rhalc H=5 N=25"
    h20 = next(r for label, r in res.items() if "H=20" in label)
    assert h20["passed"] is None and h20["rows"] == 0
    lines = [format_target(t, res[t.label]) for t in TARGETS]
    assert any("MISS" in l and "missed by 0.5 ms; its GP kernels and QP solves alone 2.2 ms" in l for l in lines)
    assert median5["worst_kernel_ms"] == 2.25 and p90["worst_kernel_ms"] == 2.25 and gap["worst_kernel_ms"] is None
    assert not any("kernels" in l for l in lines if "PASS" in l)
    assert any("no rows" in l for l in lines)


def test_quick_settings_skip_the_largest_ipopt_problems():
    quick, full = BenchSettings.quick_settings(), BenchSettings()
    assert set(quick.configs) == set(full.configs)
    assert (5, 300) in full.configs and (30, 75) in full.configs and (5, 300) not in quick.ipopt_configs
    assert all(H < 30 for H, _ in quick.ipopt_configs)
    assert set(full.ipopt_configs) == set(full.configs) and full.ipopt_max_problems[30] < full.problems_per_row


@pytest.mark.parametrize("mode", ["rhalc", "oed"])
def test_ipopt_peer_solves_the_controllers_problem(problems, mode):
    pytest.importorskip("casadi")
    (p,) = problems[mode]
    ctrl = Controller("native")
    models = ModelCache().get(p, 25)
    step, starts = prepared_starts(ctrl, p, models, 5)
    start = starts[0]
    peer = IpoptPeer(mode, 5, 25, start.rows.e.size)
    out = peer.solve(step, start, ctrl.car)
    U = out.inputs
    assert U.shape == (5, 2) and np.all(np.isfinite(U))
    assert np.all(U >= ctrl.car.u_min - 1e-12) and np.all(U <= ctrl.car.u_max + 1e-12)
    merit = merit_at(ctrl, step, U, start)
    # the CasADi problem is the controller's: IPOPT's objective is our merit at its inputs
    assert abs(out.objective - merit) <= 1e-5 * max(1.0, abs(merit)) + 1e-3
    assert merit <= start.rollout.merit + 1e-6 * max(1.0, abs(start.rollout.merit))
    # the SCP's merit is phi with the rows of its start; IPOPT from the same starts is close
    args = p.plan_args(5)
    plan = ctrl.plan(p.state, models, args.config, **args.kwargs)
    if len(starts) == 1:
        assert merit_at(ctrl, step, plan.inputs, start) == pytest.approx(plan.merit, rel=1e-9, abs=1e-9)
    best = time_ipopt(lambda *key: peer, ctrl.car, p, models, 5)
    assert abs(best.phi - plan.merit) <= 0.5 * max(1.0, abs(plan.merit))
