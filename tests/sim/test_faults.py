"""Faults inside the loop are survived, counted and never lose data; bad input stops cleanly."""

import json
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rhalc_viz.control import qp as _qp
from rhalc_viz.control.controller import BACKENDS
from rhalc_viz.models import gp as _gp
from rhalc_viz.sim.config import SimConfig
from rhalc_viz.sim.simulation import Simulation

SHORT = dict(scenario="online-al", track="ucb", steps=20)


def run_to_learning(sim: Simulation) -> None:
    while sim.phase.name != "learning":
        sim.step()


def check_data_intact(sim: Simulation, n_before: int, steps: int) -> None:
    data = sim.data
    assert len(data) == n_before + steps
    assert np.all(np.isfinite(data.xp)) and np.all(np.isfinite(data.dx)) and np.all(np.isfinite(data.dtheta))
    # Every row is the true increment of its step (noise std 1e-3): nothing shifted or duplicated.
    records = sim.records
    for k in range(1, 6):
        r0, r1 = records[-k - 1], records[-k]
        # (a crash puts the car back on the centre line after its record: skip the steps around one)
        assert data.dx[-k] == pytest.approx(r1.x - r0.x, abs=5e-3) or r1.crashed or r0.crashed


@pytest.mark.parametrize("fault", ["raise", "nan"])
def test_solver_faults_give_fallbacks_and_the_run_goes_on(monkeypatch, fault):
    sim = Simulation(SimConfig(**SHORT))
    run_to_learning(sim)
    n0 = len(sim.data)
    calls = {"n": 0}
    backend = BACKENDS[sim.config.backend]
    solve = backend.solve

    def flaky(self, data):
        calls["n"] += 1
        if fault == "raise":
            raise RuntimeError("injected solver failure")
        result = solve(self, data)
        return _qp.QPResult(np.full_like(result.du, np.nan), result.s, "Solved", result.seconds)

    monkeypatch.setattr(backend, "solve", flaky)
    controls = []
    for _ in range(4):
        before, v0 = sim.plan, sim.state[3]
        snap = sim.step()
        controls.append((snap.control.copy(), before, v0))
    monkeypatch.undo()
    if fault == "raise":
        assert sim.faults["fallbacks"] == 4
        for u, before, v0 in controls:
            expected = before.shifted()[0] if before is not None else np.array([sim.car.a_min, 0.0])
            expected = np.clip(expected, sim.car.u_min, sim.car.u_max)
            expected[0] = np.clip(expected[0], -v0 / 0.2, (sim.car.v_max - v0) / 0.2)  # no reversing
            np.testing.assert_allclose(u, expected)
        assert "injected solver failure" in sim.snapshot().message
    else:  # NaN steps are rejected like failed solves: the start is kept, the loop goes on
        assert all(np.all(np.isfinite(u)) for u, _, _ in controls)
    for _ in range(3):
        sim.step()
    assert sim.plan.status != "fallback"
    check_data_intact(sim, n0, 7)


def test_failed_hyperparameter_fit_keeps_the_models(monkeypatch):
    sim = Simulation(SimConfig(**SHORT, refit_every=2, refit_fraction=0))
    run_to_learning(sim)
    n0 = len(sim.data)

    def broken_fit(*args, **kwargs):
        raise _gp.GPNumericalError("injected: Cholesky failed even with the largest jitter")

    monkeypatch.setattr(_gp.GP, "fit", classmethod(lambda cls, *a, **k: broken_fit()))
    for _ in range(6):
        sim.step()
    monkeypatch.undo()
    assert sim.faults["fit_failures"] == 3
    assert sim.models.n_data == len(sim.data)  # conditioned on every row despite the failed fits
    assert "hyperparameter fit failed" in sim.snapshot().message
    assert sim.metrics().faults["fit_failures"] == 3
    check_data_intact(sim, n0, 6)


def test_failed_conditioning_refits(monkeypatch):
    sim = Simulation(SimConfig(**SHORT))
    run_to_learning(sim)
    n0 = len(sim.data)
    monkeypatch.setattr(_gp.GP, "condition_on", lambda self, X, y: (_ for _ in ()).throw(_gp.GPNumericalError("injected")))
    for _ in range(3):
        sim.step()
    monkeypatch.undo()
    assert sim.faults["condition_failures"] == 3
    assert sim.models.n_data == len(sim.data) == n0 + 3


def test_a_step_that_raises_pauses_the_loop_and_is_counted():
    from rhalc_viz.sim.loop import SimLoop

    sim = Simulation(SimConfig(**SHORT))
    errors = []
    pilot = sim._pilot_input
    sim._pilot_input = lambda track: (_ for _ in ()).throw(RuntimeError("injected pilot failure"))
    loop = SimLoop(sim, speed=0, on_error=errors.append)
    loop.start()
    try:
        deadline = time.monotonic() + 20
        while not errors and time.monotonic() < deadline:
            time.sleep(0.01)
        assert loop.paused and loop.alive
        assert errors == ["step 0: RuntimeError: injected pilot failure"]
        sim._pilot_input = pilot
        loop.request_step()
        while sim.snapshot().step < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        loop.stop()
    assert sim.snapshot().step == 1 and sim.snapshot().faults["loop_errors"] == 1


def cli(*args: str) -> subprocess.CompletedProcess:
    root = Path(__file__).resolve().parents[2]
    return subprocess.run([sys.executable, "app.py", *args], capture_output=True, text=True, timeout=120, cwd=root)


@pytest.mark.parametrize(
    "args, needle",
    [
        (["run", "--horizon", "-1"], "horizon (--horizon) must be >= 1"),
        (["run", "--gamma", "-2"], "gamma (--gamma) must be >= 0"),
        (["run", "--steps", "-5"], "steps (--steps) must be >= 0"),
        (["run", "--scenario", "race"], "needs --dataset"),
        (["run", "--r0", "0.5"], "(--r0, --r1, --r2)"),
        (["run", "--scenario", "oed", "--dataset", "d.npz"], "--dataset only goes with --scenario race"),
        (["run", "--track", "nowhere"], "nowhere"),
        (["serve", "--port", "70000"], "--port must be in 0..65535 (0 = any free port)"),
        (["serve", "--speed", "-1"], "--speed must be >= 0"),
        (["--port", "-1"], "--port must be in 0..65535"),  # serve is the default command
    ],
)
def test_bad_cli_values_give_one_clear_line_and_status_2(args, needle):
    result = cli(*args)
    assert result.returncode == 2, result.stderr
    assert needle in result.stderr
    assert "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_bad_files_on_the_command_line(tmp_path):
    bad_track = tmp_path / "bad.csv"
    bad_track.write_text("# x_m, y_m, w_tr_right_m, w_tr_left_m\n0, 0, 1, 1\n1, 0, 1\n")
    result = cli("run", "--track", str(bad_track), "--out", str(tmp_path / "o"))
    assert result.returncode == 2 and "bad.csv:3" in result.stderr and "Traceback" not in result.stderr
    bad_data = tmp_path / "data.npz"
    np.savez(bad_data, xp=np.zeros((4, 2)), dx=np.zeros(4), dy=np.zeros(4), dtheta=np.zeros(4))
    result = cli("run", "--scenario", "race", "--dataset", str(bad_data), "--out", str(tmp_path / "o"))
    assert result.returncode == 2 and "data.npz" in result.stderr and "(N, 4)" in result.stderr
    assert "Traceback" not in result.stderr


def test_unknown_scenario_is_refused():
    result = cli("run", "--scenario", "nonsense")
    assert result.returncode == 2 and "nonsense" in result.stderr and "Traceback" not in result.stderr


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match=re.escape("horizon (--horizon) must be >= 1")):
        SimConfig(horizon=0)
    with pytest.raises(ValueError, match=re.escape("scenario (--scenario) must be one of online-al, online-noal")):
        SimConfig(scenario="x")


def test_outputs_are_written_atomically(tmp_path, monkeypatch):
    from rhalc_viz import files as _io

    target = tmp_path / "metrics.json"
    _io.write_json(target, {"a": 1})
    monkeypatch.setattr(json, "dump", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("disk full")))
    with pytest.raises(RuntimeError):
        _io.write_json(target, {"a": 2})
    assert json.loads(target.read_text()) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]


def test_a_port_in_use_is_refused_with_one_line():
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        result = cli("serve", "--port", str(port))
    assert result.returncode == 2, result.stderr
    assert f"port {port} on 127.0.0.1 is in use" in result.stderr and "--port" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
