"""`sweep`: the grid from the command line and TOML, the statistics per cell, resume and failures
with a fake, fast run; then real short runs, and the same sweep on a real Dask scheduler and two
workers started by their own CLI (with one worker killed in the middle)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import typing
from pathlib import Path

import pytest
from waiting import wait_for

from rhalc_viz import cli
from rhalc_viz.experiments import sweep as S
from rhalc_viz.files import jsonable, write_json
from rhalc_viz.models.dynamics import GP_NAMES
from rhalc_viz.sim.config import SimConfig
from rhalc_viz.sim.laps import SafetyCount
from rhalc_viz.sim.metrics import ModelError, PlanStats, RaceResult, RunMetrics

REPO = Path(__file__).resolve().parents[2]
T_975_DF2 = 4.302652729911275
"""t quantile 0.975 with 2 degrees of freedom (from a table, not from scipy)."""
SHORT = ["scenario=online-al", "steps=3", "lap_time_factor=0.05"]
"""A real run of a few seconds: 3 learning steps, laps given up after 5 % of their time."""


def key(config) -> str:
    return f"{config.gamma}:{config.kappa:g}:{config.seed}"


def _rmse(config, gp_index: int) -> float:
    """Known numbers: gamma 10 lowers every RMSE by 0.5, each unit of kappa adds 0.1, seed s adds s."""
    return 2.0 - 0.05 * (config.gamma or 0.0) + 0.1 * config.kappa + config.seed + 0.1 * gp_index


def fake_run(config, out: Path, sleep: float = 0.0) -> None:
    """A metrics.json of the real shape from the config alone; records each call (with its pid),
    then sleeps `sleep` seconds; fails for the key in RHALC_FAKE_FAIL."""
    calls = Path(os.environ["RHALC_FAKE_CALLS"])
    calls.mkdir(parents=True, exist_ok=True)
    (calls / f"{key(config)}:{os.getpid()}:{time.time_ns()}").touch()
    time.sleep(sleep)
    if os.environ.get("RHALC_FAKE_FAIL") == key(config):
        raise RuntimeError("injected failure")
    crashes = int(config.kappa == 0 and config.seed % 2 == 0)
    metrics = RunMetrics(
        scenario=config.scenario, seed=config.seed, objective=config.objective, kappa=config.kappa,
        track=config.track, gp_inputs=config.gp_inputs, n_data=53,
        model_quality={gp: ModelError(_rmse(config, i), 10 * _rmse(config, i)) for i, gp in enumerate(GP_NAMES)},
        races={"upenn": RaceResult(completed=config.seed != 1, crashed=False, crash_step=None, crash_s=None,
                                   steps=40 + config.seed, tracking_rmse=0.05, max_lateral=0.1)},
        scp={"learning": PlanStats(step_ms_median=20.0 + config.seed, step_ms_p90=30.0, iterations_median=5.0,
                                   fallbacks=0)},
        learning_crashes=crashes,
        safety={"learning": SafetyCount(steps=3, crashes=crashes, steps_body_outside=0,
                                        min_clearance=-0.1 if crashes else 0.2)},
        config=jsonable(dataclasses.asdict(config)),
    )
    (out / "trajectory.csv").write_text("step,x\n0,0.0\n")
    write_json(out / "metrics.json", metrics.to_dict())


@pytest.fixture
def env(tmp_path, monkeypatch):
    monkeypatch.setenv("RHALC_FAKE_CALLS", str(tmp_path / "calls"))
    monkeypatch.delenv("RHALC_FAKE_FAIL", raising=False)
    return tmp_path


def _calls(tmp_path: Path) -> list[str]:
    d = tmp_path / "calls"
    return sorted(p.name for p in d.iterdir()) if d.exists() else []


def _study(seeds: int = 3, **kw) -> S.Study:
    return S.Study.from_options(grid=["gamma=0,10", "kappa=0,4"], seeds=seeds, **kw)


def _fake_sweep(out: Path, study: S.Study | None = None, **kw) -> dict:
    kw.setdefault("mp_context", "fork")
    kw.setdefault("figures", False)
    kw.setdefault("run_fn", fake_run)
    return S.sweep(study or _study(), out, **kw)


# --- the grid ---------------------------------------------------------------------------------

def test_every_simconfig_field_is_an_option_parsed_by_its_type():
    opts = S.options()
    names = {f.name for f in dataclasses.fields(SimConfig)} - {"seed", "endless", "scp"}
    scp = {f"scp.{f.name}" for f in dataclasses.fields(SimConfig().scp)}
    assert set(opts) == names | scp
    hints = typing.get_type_hints(SimConfig)
    for name in names:
        assert opts[name] == hints[name]
    study = S.Study.from_options(
        grid=["objective=logdet,marginal", "track=ucb,none", "recalibrate=false,true", "rho0=0.1,0.2"],
        fixed=["v-ref=0.8", "max_data=200", "steps=none"], seeds=1)
    assert study.axes == {"objective": ("logdet", "marginal"), "track": ("ucb", None),
                          "recalibrate": (False, True), "scp.rho0": (0.1, 0.2)}
    assert study.fixed == {"v_ref": 0.8, "max_data": 200, "steps": None}
    config = study.config(study.cells()[-1], 3)
    assert (config.objective, config.track, config.recalibrate, config.scp.rho0, config.seed) == ("marginal", None, True, 0.2, 3)
    assert config.v_ref == 0.8 and config.max_data == 200 and isinstance(config.max_data, int)
    assert len(study.cells()) == 16 and len({c.name for c in study.cells()}) == 16


@pytest.mark.parametrize("argv, named", [
    (["--grid", "gama=0,1"], "'gama'"),
    (["--grid", "gamma=0,x1"], "gamma=x1"),
    (["--grid", "horizon=5,2.5"], "horizon=2.5"),
    (["--grid", "objective=logdet,entropy"], "objective=entropy"),
    (["--grid", "gamma=-1,1"], "gamma=-1"),
    (["--grid", "gamma="], "gamma"),
    (["--grid", "gamma=0,1", "--fixed", "gamma=2"], "gamma"),
    (["--grid", "gamma=0,1", "--baseline", "gamma=5"], "gamma=5"),
    (["--grid", "seed=0,1"], "seed"),
    ([], "grid is empty"),
    (["--grid-file", "no/such/study.toml"], "--grid-file no/such/study.toml"),
])
def test_bad_grid_is_one_line_naming_it(argv, named, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        cli.main(["sweep", *argv, "--out", str(tmp_path / "never")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("rhalc-viz: error: ") and named in err, err
    assert not (tmp_path / "never").exists()


def test_study_file_schema_and_errors(tmp_path):
    study = S.Study.from_options(grid_file=REPO / "studies" / "objective_horizon.toml")
    assert study.axes == {"objective": ("logdet", "marginal", "variance"), "horizon": (5, 10, 20, 30),
                          "track": ("upenn", "ucb")}
    assert study.fixed == {"scenario": "online-al", "learning_only": True} and study.seeds == 20 and study.baseline == {"objective": "logdet"}
    cells = {c.name: c for c in study.cells()}
    assert len(cells) == 24
    assert study.reference(cells["objective=variance,horizon=10,track=ucb"]).name == "objective=logdet,horizon=10,track=ucb"
    # the command line adds to and overrides the file
    more = S.Study.from_options(grid=["horizon=5"], seeds=2, grid_file=REPO / "studies" / "objective_horizon.toml")
    assert more.axes["horizon"] == (5,) and more.seeds == 2 and len(more.cells()) == 6
    bad = tmp_path / "bad.toml"
    for text, named in [("[grid]\nhorizon = 5\n", "horizon must be a list"),
                        ("[grids]\nhorizon = [5]\n", "unknown key 'grids'"),
                        ("[grid]\nhorizon = [5, 'ten']\n", "horizon=ten"),
                        ("[grid]\nhorizon = [5\n", "not valid TOML"),
                        ("seeds = 3\n[fixed]\nkappa = 1\n", "grid is empty")]:
        bad.write_text(text)
        with pytest.raises(ValueError, match=named) as exc:
            S.Study.from_options(grid_file=bad)
        assert "\n" not in str(exc.value) and (str(bad) in str(exc.value) or named == "grid is empty")


# --- statistics, resume and failures (fake runs) ------------------------------------------------

def test_every_metric_per_cell_and_paired_against_the_baseline(env):
    out = env / "sw"
    table = _fake_sweep(out, figures=True)
    on_disk = json.loads((out / "sweep.json").read_text())
    assert on_disk["cells"] == json.loads(json.dumps(table["cells"]))
    cells = {c["name"]: c for c in on_disk["cells"]}
    assert list(cells) == ["gamma=0,kappa=0", "gamma=0,kappa=4", "gamma=10,kappa=0", "gamma=10,kappa=4"]
    base, best = cells["gamma=0,kappa=0"], cells["gamma=10,kappa=0"]
    assert base["baseline"] is None and best["baseline"] == "gamma=0,kappa=0"
    x = best["metrics"]["model_quality.gp_x.rmse"]
    assert x["per_seed"] == pytest.approx([1.5, 2.5, 3.5])
    assert x["mean"] == pytest.approx(2.5) and x["hi"] - x["mean"] == pytest.approx(T_975_DF2 / math.sqrt(3))
    assert cells["gamma=0,kappa=4"]["metrics"]["model_quality.gp_theta.mae"]["mean"] == pytest.approx(10 * 2.6 + 10)
    vs = best["vs_baseline"]["model_quality.gp_x.rmse"]
    assert (vs["lower"], vs["higher"], vs["pairs"]) == (3, 0, 3)
    assert vs["diff"] == {"mean": pytest.approx(-0.5), "lo": pytest.approx(-0.5), "hi": pytest.approx(-0.5)}
    assert best["quality_vs_baseline"]["holds"] and not cells["gamma=0,kappa=4"]["quality_vs_baseline"]["holds"]
    # bools count as 0 / 1; safety while learning is the reproduce block
    assert base["metrics"]["races.upenn.completed"]["per_seed"] == [1.0, 0.0, 1.0]
    assert base["learning_safety"]["runs_with_crash"] == 2 and cells["gamma=0,kappa=4"]["learning_safety"]["runs_with_crash"] == 0
    assert "config.gamma" not in base["metrics"] and on_disk["missing"] == []
    md = (out / "sweep.md").read_text()
    assert "| 10 | 0 | 3 | gamma=0,kappa=0 | 2.5000 [0.0159, 4.9841] (3/3 lower) |" in md
    for axis in ("gamma", "kappa"):
        assert (out / f"fig_{axis}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(_calls(env)) == 12


def test_resume_failure_and_a_changed_fixed_setting(env, monkeypatch, capsys):
    out = env / "sw"
    monkeypatch.setenv("RHALC_FAKE_FAIL", "10.0:4:1")
    table = _fake_sweep(out)
    assert table["missing"] == [{"cell": "gamma=10,kappa=4", "seed": 1, "reason": "RuntimeError: injected failure"}]
    assert "gamma=10,kappa=4 seed 1: RuntimeError: injected failure" in capsys.readouterr().err
    run = out / "runs" / "gamma=10,kappa=4" / "seed1"
    assert (run / "error.txt").is_file() and not (run / "metrics.json").exists()
    assert len(_calls(env)) == 12  # the others went on
    monkeypatch.delenv("RHALC_FAKE_FAIL")
    table = _fake_sweep(out)
    assert table["missing"] == [] and len(_calls(env)) == 13  # only the failed run is redone
    assert sorted(p.name for p in run.iterdir()) == ["metrics.json", "trajectory.csv", "wall.json"]
    # a fixed setting changed since: the runs no longer belong to the study and are redone
    _fake_sweep(out, _study(fixed=["v_ref=0.8"]))
    assert len(_calls(env)) == 25


def _slow_unless_seed0(config, out: Path) -> None:
    fake_run(config, out, sleep=0.0 if config.seed == 0 else 120.0)


def test_stopping_early_stops_the_running_workers(env):
    """A consumer that stops (Ctrl-C does the same) leaves no worker running its run."""
    import multiprocessing

    from rhalc_viz.experiments.sweep.engine import Engine, tasks

    outcomes = Engine(2, mp_context="fork").outcomes(_slow_unless_seed0, tasks(_study(seeds=2)))
    task, outcome = next(outcomes)
    assert task.config.seed == 0 and outcome.error is None
    wait_for(lambda: len(_calls(env)) >= 2, timeout=30, what="a second run to start")
    t0 = time.monotonic()
    outcomes.close()
    assert time.monotonic() - t0 < 60  # not waiting out the 120 s run
    assert multiprocessing.active_children() == []


# --- real runs, local and on Dask ---------------------------------------------------------------

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _dask(*args: str, env: dict) -> subprocess.Popen:
    """`dask ...` (the CLI installed beside this Python) in a session of its own."""
    exe = Path(sys.executable).with_name("dask")
    return subprocess.Popen([str(exe), *args], env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A Dask scheduler on loopback and two workers (one process, one thread each), by their CLI."""
    distributed = pytest.importorskip("distributed")
    calls = tmp_path_factory.mktemp("dask") / "calls"
    # the fake runs are functions of this file: the scheduler and the workers import it (and its
    # helpers in tests/) from here
    here = Path(__file__).resolve().parent
    path = os.pathsep.join([str(here), str(here.parent), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env = {**os.environ, "RHALC_FAKE_CALLS": str(calls), "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": path}
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = [_dask("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard", env=env)]
    for name in ("w1", "w2"):
        procs.append(_dask("worker", address, "--name", name, "--nthreads", "1", "--nworkers", "1",
                           "--no-dashboard", "--host", "127.0.0.1", env=env))
    try:
        with distributed.Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=60)
        yield address, calls
    finally:
        for p in reversed(procs):
            os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)


def _numbers(table: dict, timing: bool = True) -> list:
    """The cells' statistics (without the SCP times, which differ from run to run, unless `timing`)."""
    return [{k: v for k, v in c["metrics"].items() if timing or "_ms_" not in k} | {"name": c["name"]}
            for c in table["cells"]]


def test_fake_sweep_on_a_dask_cluster_matches_the_local_one(cluster, env, monkeypatch):
    address, calls = cluster
    monkeypatch.setenv("RHALC_FAKE_CALLS", str(calls))
    local = _fake_sweep(env / "local", jobs=2)
    t0 = time.perf_counter()
    remote = _fake_sweep(env / "dask", scheduler=address)
    print(f"\nfake sweep of 12 runs on 2 Dask workers: {time.perf_counter() - t0:.1f} s, "
          f"local --jobs 2: {local['this_call']['wall_s']:.1f} s")
    assert _numbers(remote) == _numbers(local)
    assert remote["missing"] == [] and remote["this_call"]["engine"] == address
    files = sorted(p.relative_to(env / "dask").as_posix() for p in (env / "dask" / "runs").rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(env / "local").as_posix() for p in (env / "local" / "runs").rglob("*")
                           if p.is_file())


def test_a_worker_killed_mid_run_loses_only_that_run(cluster, env, monkeypatch):
    address, calls = cluster
    monkeypatch.setenv("RHALC_FAKE_CALLS", str(calls))
    before = set(os.listdir(calls)) if calls.exists() else set()
    study = S.Study.from_options(grid=["gamma=0,10", "kappa=0,4,8"], seeds=1)
    killed = {}

    def kill_the_first_run() -> None:
        def started():
            new = sorted(set(os.listdir(calls)) - before) if calls.exists() else []
            return new[0] if new else None

        wait_for(lambda: started() is not None, timeout=60, what="a run to start on a worker")
        name = started()
        killed["key"], pid = name.rsplit(":", 2)[0], int(name.rsplit(":", 2)[1])
        os.kill(pid, signal.SIGKILL)  # the worker process (its nanny starts a new one)

    killer = threading.Thread(target=kill_the_first_run, daemon=True)
    killer.start()
    table = _fake_sweep(env / "dask", study, scheduler=address, run_fn=_slow_fake)
    killer.join()
    assert table["missing"] == [] and table["this_call"]["runs_failed"] == 0
    new = [c.rsplit(":", 2)[0] for c in set(os.listdir(calls)) - before]
    keys = [key(study.config(c, 0)) for c in study.cells()]
    assert sorted(new) == sorted(keys + [killed["key"]])  # the killed run twice, every other once
    runs = sorted(p.parent.parent.name for p in (env / "dask" / "runs").rglob("metrics.json"))
    assert runs == sorted(c.name for c in study.cells())
    assert _numbers(table) == _numbers(_fake_sweep(env / "local", study, jobs=2))


def _slow_fake(config, out: Path) -> None:
    """`fake_run` that takes 1.5 s after it has recorded its call, long enough to be killed in the middle."""
    fake_run(config, out, sleep=1.5)


@pytest.mark.slow
def test_real_short_runs_on_dask_match_local_processes(cluster, tmp_path):
    address, _ = cluster
    study = S.Study.from_options(grid=["objective=logdet,none"], fixed=SHORT, seeds=1)
    local = S.sweep(study, tmp_path / "local", jobs=2, figures=False)
    remote = S.sweep(study, tmp_path / "dask", scheduler=address, figures=False)
    print(f"\n2 real runs: local --jobs 2 {local['this_call']['wall_s']:.1f} s, "
          f"2 Dask workers {remote['this_call']['wall_s']:.1f} s")
    assert local["missing"] == [] and remote["missing"] == []
    assert _numbers(remote, timing=False) == _numbers(local, timing=False)
    for name in ("metrics.json", "dataset.npz", "trajectory.csv", "trajectory.png", "wall.json"):
        assert (tmp_path / "dask" / "runs" / "objective=none" / "seed0" / name).stat().st_size > 0
    m = json.loads((tmp_path / "dask" / "runs" / "objective=none" / "seed0" / "metrics.json").read_text())
    assert m["config"]["objective"] == "none" and m["config"]["steps"] == 3


def test_reproduce_on_the_dask_cluster_writes_the_same_tables(cluster, env, monkeypatch):
    """`reproduce` is one fixed sweep: on the cluster it gives the local table (test_reproduce's fake runs)."""
    import test_reproduce

    from rhalc_viz.experiments import reproduce as R

    address, calls = cluster
    monkeypatch.setenv("RHALC_FAKE_CALLS", str(calls))
    local = R.reproduce(2, 2, env / "local", run_fn=test_reproduce.fake_run, mp_context="fork", figures=False)
    remote = R.reproduce(2, 2, env / "dask", run_fn=test_reproduce.fake_run, scheduler=address, figures=False)
    timing = ("this_call", "wall_s", "projection")
    assert {k: v for k, v in remote.items() if k not in timing} == {k: v for k, v in local.items() if k not in timing}
    assert remote["missing"] == [] and remote["this_call"]["engine"] == address
    md = [(env / d / "table.md").read_text().split("## Wall time")[0] for d in ("local", "dask")]
    assert md[0] == md[1]


def test_an_unreachable_scheduler_is_one_line(monkeypatch, capsys, tmp_path):
    pytest.importorskip("distributed")
    monkeypatch.setattr(S.engine, "CONNECT_TIMEOUT_S", 1)
    address = f"tcp://127.0.0.1:{_free_port()}"
    with pytest.raises(SystemExit) as exc:
        cli.main(["sweep", "--grid", "gamma=0,10", "--seeds", "1", "--scheduler", address, "--out", str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("rhalc-viz: error: --scheduler " + address) and "dask scheduler" in err
