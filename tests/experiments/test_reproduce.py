"""`reproduce` with a fake, fast `run_scenario`: schema, statistics, resume, failures, figures."""

from __future__ import annotations

import json
import math
import os
import types
from pathlib import Path

import pytest

from rhalc_viz.control import DEFAULT_KAPPA
from rhalc_viz.experiments.reproduce import reproduce
from rhalc_viz.experiments.reproduce.study import reproduce_study
from rhalc_viz.experiments.stats import GPS, fresh_fit_block, t_interval
from rhalc_viz.files import write_json

T_975_DF2 = 4.302652729911275
"""t quantile 0.975 with 2 degrees of freedom (from a table, not from scipy)."""

BASE = {"oed": 1.0, "random": 2.0, "online-al": 1.5, "online-noal": 3.0}
ABL = {"logdet": 0.0, "marginal": 0.5, "variance": 0.7, "none": 1.5}
VARIANTS = reproduce_study(1).preset
"""The runs of each seed with the default kappas."""


def _rmse(config, gp_index: int) -> float:
    """Seeded, known numbers: OE gp_x rmse over seeds 0, 1, 2 is exactly 1, 2, 3; kappa costs AL 0.1 per unit,
    learning on ucb adds 0.05."""
    extra = 0.05 * (config.track == "ucb")
    if config.scenario == "online-al":
        return BASE["online-al"] + ABL[config.objective] + 0.1 * config.kappa + config.seed + 0.1 * gp_index + extra
    return BASE[config.scenario] + config.seed + 0.1 * gp_index + extra


def key(config) -> str:
    return f"{config.scenario}:{config.objective}:{config.kappa:g}:{config.track or 'default'}:{config.gp_inputs}:{config.seed}"


def _learning_crashes(config) -> int:
    """AL crashes once per run at kappa 0, never with kappa > 0; non-AL in odd seeds."""
    if config.scenario == "online-al":
        return int(config.kappa == 0)
    return int(config.scenario == "online-noal" and config.seed % 2 == 1)


def fake_run(config, out: Path) -> None:
    """Writes a metrics.json of the documented shape (and a tiny trajectory.csv); counts its calls."""
    calls = Path(os.environ["RHALC_FAKE_CALLS"])
    calls.mkdir(parents=True, exist_ok=True)
    (calls / f"{key(config)}:{os.getpid()}:{len(list(calls.iterdir()))}").touch()
    fail = os.environ.get("RHALC_FAKE_FAIL", "")
    if fail == key(config):
        (out / "dataset.npz").write_bytes(b"half written")
        raise RuntimeError("injected failure")
    offline = config.scenario in ("oed", "random")
    crashed = config.scenario in ("random", "online-noal") and config.seed % 2 == 0
    races = {
        t: {"completed": not crashed, "crashed": crashed, "crash_step": 3 if crashed else None,
            "crash_s": 1.0 if crashed else None, "steps": 10, "tracking_rmse": 0.05, "max_lateral": 0.1}
        for t in ("ucb", "upenn")
    }
    phases = ("learning", "racing") if offline else ("learning", "racing", "test")
    scp = {p: {"step_ms_median": 10.0 * (i + 1) + config.seed, "step_ms_p90": 20.0 * (i + 1) + config.seed,
               "iterations_median": 3.0, "fallbacks": 0} for i, p in enumerate(phases)}
    if config.scenario == "random":
        del scp["learning"]  # random inputs: no SCP while learning
    if config.scenario == "online-al":
        scp["learning"]["step_ms_median"] += 2.0 * config.kappa
    crashes = _learning_crashes(config)
    safety = {"learning": {"steps": 100, "crashes": crashes, "steps_body_outside": 3 * crashes,
                           "min_clearance": -0.1 if crashes else 0.05 + 0.01 * config.seed}}
    metrics = {
        "scenario": config.scenario, "seed": config.seed, "objective": config.objective, "n_data": 75,
        "kappa": config.kappa, "track": config.track, "gp_inputs": config.gp_inputs,
        "model_quality": {gp: {"rmse": _rmse(config, i), "mae": 10 * _rmse(config, i)} for i, gp in enumerate(GPS)},
        "races": races, "scp": scp, "learning_crashes": crashes, "safety": safety,
        "faults": {"fallbacks": 0, "fit_failures": 0, "condition_failures": 0, "callback_errors": 0},
    }
    cov = {"n": 10, "inside": {"1": 5 + config.seed, "2": 9, "3": 10}, "expected": {"1": 0.68, "2": 0.95, "3": 1.0},
           "coverage": {"1": (5 + config.seed) / 10, "2": 0.9, "3": 1.0}, "mean_sq": 1.0}
    metrics["calibration"] = {p: {"one_step": {gp: cov for gp in GPS}, "horizon": {"1": cov}} for p in phases}
    track_rows = []
    tracks = [("free-area", "learning")] + [(t, "racing") for t in ("ucb", "upenn")] if offline else \
        [("upenn", "learning"), ("upenn", "racing"), ("ucb", "test")]
    k = 0
    for track, phase in tracks:
        for j in range(5):
            k += 1
            track_rows.append(f"{k},{0.2 * k},{0.1 * j},{0.05 * j},0,1,0,0,{0.2 * j},0.01,{phase},{track},{j == 4 and crashed}")
    (out / "trajectory.csv").write_text(
        "step,time,x,y,theta,v,a,alpha,s,lateral,phase,track,crashed\n" + "\n".join(track_rows) + "\n"
    )
    write_json(out / "metrics.json", metrics)


def _calls(tmp_path: Path) -> list[str]:
    d = tmp_path / "calls"
    return sorted(p.name for p in d.iterdir()) if d.exists() else []


@pytest.fixture
def env(tmp_path, monkeypatch):
    monkeypatch.setenv("RHALC_FAKE_CALLS", str(tmp_path / "calls"))
    monkeypatch.delenv("RHALC_FAKE_FAIL", raising=False)
    return tmp_path


def _go(out: Path, seeds: int = 3, jobs: int = 2, **kw) -> dict:
    kw.setdefault("mp_context", "fork")
    kw.setdefault("figures", False)
    return reproduce(seeds, jobs, out, run_fn=fake_run, **kw)


def test_t_interval_on_known_numbers():
    s = t_interval([1.0, 2.0, 3.0])
    half = T_975_DF2 * 1.0 / math.sqrt(3)  # sd of 1, 2, 3 is 1
    assert s["mean"] == pytest.approx(2.0)
    assert s["lo"] == pytest.approx(2.0 - half, rel=1e-9)
    assert s["hi"] == pytest.approx(2.0 + half, rel=1e-9)
    assert t_interval([None, 5.0]) == {"mean": 5.0, "lo": None, "hi": None}
    assert t_interval([]) == {"mean": None, "lo": None, "hi": None}


def test_schema_statistics_and_claims(env):
    out = env / "rep"
    table = _go(out)
    assert (out / "table.md").is_file() and (out / "table.json").is_file()
    on_disk = json.loads((out / "table.json").read_text())
    assert on_disk["model_quality"] == json.loads(json.dumps(table["model_quality"]))
    for key in ("model_quality", "races", "scp_ms", "ablation", "claims", "missing", "paper"):
        assert key in on_disk
    assert set(on_disk["model_quality"]) == {"OE", "RE", "AL", "non-AL"} | {
        f"{label} (paper inputs)" for label in ("OE", "RE", "AL", "non-AL")}
    # calibration: counts pooled over the three seeds (each run: seed + 5 of 10 inside 1 sigma)
    pooled = on_disk["calibration"]["AL"]["learning"]["one_step"]["gp_y"]
    assert pooled["n"] == 30 and pooled["inside"]["1"] == 5 + 6 + 7
    assert pooled["coverage"]["1"] == pytest.approx(18 / 30)
    assert on_disk["calibration"]["OE"]["learning"]["horizon"]["1"]["inside"]["2"] == 3 * 9
    for block in list(on_disk["model_quality"].values()) + list(on_disk["ablation"].values()):
        assert set(block) == {"gp_x", "gp_y", "gp_theta"}
        for gp in block.values():
            assert set(gp) == {"rmse", "mae"}
            for s in gp.values():
                assert set(s) == {"mean", "lo", "hi", "per_seed"}
                assert len(s["per_seed"]) == 3
                assert s["lo"] <= s["mean"] <= s["hi"]
    assert set(on_disk["ablation"]) == {"logdet", "marginal", "variance", "none"}
    oe = on_disk["model_quality"]["OE"]["gp_x"]["rmse"]
    assert oe["per_seed"] == [1.0, 2.0, 3.0]
    assert oe["mean"] == pytest.approx(2.0)
    assert oe["hi"] - oe["mean"] == pytest.approx(T_975_DF2 / math.sqrt(3))
    # the ablation's logdet entry is online-al itself
    assert on_disk["ablation"]["logdet"] == on_disk["model_quality"]["AL"]
    # races: RE crashes in seeds 0 and 2 on both tracks
    assert on_disk["races"]["RE"]["ucb"] == {"completed": 1, "crashed": 2, "runs": 3}
    assert on_disk["races"]["OE"]["upenn"] == {"completed": 3, "crashed": 0, "runs": 3}
    assert set(on_disk["races"]["AL"]) == {"upenn", "ucb"}
    # scp: per-run medians pooled across runs; OED learning medians are 10, 11, 12
    scp = on_disk["scp_ms"]
    assert all(set(v) == {"median", "p90"} for v in scp.values())
    assert scp["OED learning"]["median"] == pytest.approx(11.0)
    assert scp["OED learning"]["p90"] == pytest.approx(11.8)
    assert on_disk["scp_ms_detail"]["race, offline models (UCB + UPenn pooled)"]["samples"] == 6
    # claims: built to hold for (a) and (c), (b) finish holds, AL crashes while learning
    c = on_disk["claims"]
    assert c["a_OE_vs_RE"]["holds"] and c["a_AL_vs_nonAL"]["holds"] and c["c_logdet_best"]["holds"]
    assert c["b_OE_finish"]["holds"] and c["b_AL_finish"]["holds"]
    assert c["b_RE_crash_more"]["holds"] and c["b_nonAL_crash_more"]["holds"]
    assert c["b_AL_learning_safe"]["holds"] == (DEFAULT_KAPPA > 0)
    assert on_disk["learning_safety"]["non-AL"] == {
        "crashes": 1, "runs_with_crash": 1, "runs": 3, "steps_body_outside": 3, "runs_with_body_outside": 1,
        "min_clearance_median": pytest.approx(0.05), "min_clearance_min": -0.1,
        "per_seed": {"crashes": [0, 1, 0], "steps_body_outside": [0, 3, 0], "min_clearance": [0.05, -0.1, 0.07]}}
    assert c["a_OE_vs_RE"]["data"]["gp_x"]["wins"] == 3
    assert on_disk["missing"] == []
    md = (out / "table.md").read_text()
    assert "t-interval" in md and "| OE | paper | 0.050 | 0.151 |" in md
    assert ("does not hold" in md) == (not all(claim["holds"] for claim in c.values()))
    assert len(_calls(env)) == 3 * len(VARIANTS)


def test_fresh_fit_block_compares_in_loop_with_fresh_models():
    from rhalc_viz.sim.metrics import ModelError

    def quality(rmse):
        return {gp: ModelError(rmse, rmse) for gp in GPS}

    def m(rmse):
        return types.SimpleNamespace(model_quality=quality(rmse))

    block = fresh_fit_block([m(0.010), m(0.020), None, m(0.5)], [quality(0.0095), quality(0.010), quality(0.1), None])
    assert block["gp_x"]["datasets"] == 2 and block["gp_x"]["within_10pct"] == 1
    assert block["gp_x"]["worse_seeds"] == {1: pytest.approx(2.0)}
    assert block["gp_theta"]["in_loop_mean"] == pytest.approx(0.015)
    assert block["gp_theta"]["fresh_mean"] == pytest.approx(0.00975)


def test_kappa_ablation(env):
    out = env / "rep"
    table = _go(out, kappas=(0.5,))
    runs = reproduce_study(1, (0.5,)).preset
    assert len(_calls(env)) == 3 * len(runs)
    abl = table["kappa_ablation"]
    kappas = sorted({0.0, 0.5, DEFAULT_KAPPA})
    assert set(abl) == {"upenn", "ucb"}
    for track, by_kappa in abl.items():
        assert list(by_kappa) == [f"{k:g}" for k in kappas]
        for k in kappas:
            e = by_kappa[f"{k:g}"]
            al, nal = e["AL"], e["non-AL"]
            assert al["safety"]["runs_with_crash"] == (3 if k == 0 else 0) and al["safety"]["runs"] == 3
            assert nal["safety"]["per_seed"]["crashes"] == [0, 1, 0]
            offset = 0.05 * (track == "ucb")
            assert al["quality"]["gp_x"]["rmse"]["per_seed"] == pytest.approx([1.5 + 0.1 * k + s + offset for s in range(3)])
            assert al["learning_ms_median"] == pytest.approx(11.0 + 2.0 * k)
            assert e["AL_vs_nonAL"]["holds"]
    # upenn at the default kappa is the main online-al run itself
    assert abl["upenn"][f"{DEFAULT_KAPPA:g}"]["AL"]["quality"] == table["model_quality"]["AL"]
    for track in ("upenn", "ucb"):
        assert table["claims"][f"safe_{track}"]["holds"] == (DEFAULT_KAPPA > 0)
    md = (out / "table.md").read_text()
    assert "## Safe active learning: the kappa ablation" in md and "| ucb | 0.5 | AL | 0/3 |" in md
    # a run of the ablation is found again by its kappa and track
    assert (out / "runs" / "online-noal-ucb-kappa0.5" / "seed2" / "metrics.json").is_file()
    _go(out, kappas=(0.5,))
    assert len(_calls(env)) == 3 * len(runs)


def test_resume_does_not_redo_finished_runs_but_redoes_interrupted(env):
    out = env / "rep"
    _go(out, seeds=2)
    n = len(_calls(env))
    assert n == 2 * len(VARIANTS)
    _go(out, seeds=2)
    assert len(_calls(env)) == n  # nothing redone
    # an interrupted run: files but no metrics.json
    run = out / "runs" / "oed" / "seed1"
    (run / "metrics.json").unlink()
    (run / "stale.txt").write_text("left over")
    # a corrupt metrics.json counts as unfinished too
    (out / "runs" / "online-al-marginal" / "seed0" / "metrics.json").write_text("{not json")
    _go(out, seeds=2)
    calls = _calls(env)
    assert len(calls) == n + 2
    assert sum(c.startswith(f"oed:logdet:{DEFAULT_KAPPA:g}:default:mid-speed:1:") for c in calls) == 2
    assert sum(c.startswith(f"online-al:marginal:{DEFAULT_KAPPA:g}:default:mid-speed:0:") for c in calls) == 2
    assert (run / "metrics.json").is_file() and not (run / "stale.txt").exists()  # redone from scratch
    # more seeds later: only the new ones run
    _go(out, seeds=3)
    assert len(_calls(env)) == n + 2 + len(VARIANTS)


def test_failing_run_is_reported_and_others_go_on(env, monkeypatch, capsys):
    monkeypatch.setenv("RHALC_FAKE_FAIL", f"online-noal:logdet:{DEFAULT_KAPPA:g}:default:mid-speed:1")
    out = env / "rep"
    table = _go(out, seeds=3)
    assert len(_calls(env)) == 3 * len(VARIANTS)  # every run was attempted
    assert table["missing"] == [{"cell": "online-noal", "seed": 1, "reason": "RuntimeError: injected failure"}]
    assert "| online-noal | 1 | RuntimeError: injected failure |" in (out / "table.md").read_text()
    assert "online-noal seed 1: RuntimeError: injected failure" in capsys.readouterr().err
    nal = table["model_quality"]["non-AL"]["gp_x"]["rmse"]
    assert nal["per_seed"] == [3.0, None, 5.0] and nal["mean"] == pytest.approx(4.0)
    assert table["races"]["non-AL"]["ucb"]["runs"] == 2
    md = (out / "table.md").read_text()
    assert "## Missing runs" in md and "injected failure" in md
    assert (out / "runs" / "online-noal" / "seed1" / "error.txt").is_file()
    assert not (out / "runs" / "online-noal" / "seed1" / "metrics.json").exists()
    # the next call redoes only the failed run (now succeeding)
    monkeypatch.delenv("RHALC_FAKE_FAIL")
    table = _go(out, seeds=3)
    assert len(_calls(env)) == 3 * len(VARIANTS) + 1
    assert table["missing"] == []


def test_spawned_workers_and_figures(env):
    """The real path: spawned processes (the worker pickles) and the figures."""
    out = env / "rep"
    table = reproduce(1, 1, out, run_fn=fake_run, figures=True)
    assert table["missing"] == []
    assert table["model_quality"]["OE"]["gp_x"]["rmse"] == {"mean": 1.0, "lo": None, "hi": None, "per_seed": [1.0]}
    for name in ("fig_offline.png", "fig_online.png", "fig_kappa.png", "fig_calibration.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    assert (out / "runs" / "online-al-variance" / "seed0" / "wall.json").is_file()
    assert "—" in (out / "table.md").read_text()  # one seed: no interval
