import csv
import dataclasses
import json
import math
import re

import numpy as np
import pytest

from rhalc_viz.experiments.run import TRAJECTORY_COLUMNS, run_scenario
from rhalc_viz.models.dynamics import Dataset
from rhalc_viz.models.gp import GP
from rhalc_viz.sim import simulation
from rhalc_viz.sim.config import SimConfig
from rhalc_viz.sim.laps import Laps
from rhalc_viz.sim.settings import SETTINGS, Settings
from rhalc_viz.sim.simulation import Simulation
from rhalc_viz.track import Track

# Short versions of the scenarios: few learning steps, races on the short ucb track only.
SHORT = dict(track="ucb", steps=3)


def test_same_seed_same_trajectory():
    runs = []
    for _ in range(2):
        sim = Simulation(SimConfig(scenario="online-al", seed=3, **SHORT))
        sim.run(max_steps=60)
        runs.append(np.array([(r.x, r.y, r.theta, r.v, r.a, r.alpha) for r in sim.records]))
    np.testing.assert_array_equal(runs[0], runs[1])
    other = Simulation(SimConfig(scenario="online-al", seed=4, **SHORT))
    other.run(max_steps=60)
    assert not np.array_equal(runs[0], [(r.x, r.y, r.theta, r.v, r.a, r.alpha) for r in other.records])


@pytest.mark.parametrize("scenario", ["oed", "random", "online-al", "online-noal"])
def test_short_run_writes_the_documented_files(tmp_path, scenario):
    metrics = run_scenario(SimConfig(scenario=scenario, seed=0, **SHORT), tmp_path)
    on_disk = json.loads((tmp_path / "metrics.json").read_text())
    assert on_disk["scenario"] == scenario and on_disk["seed"] == 0 and on_disk["objective"] == "logdet"
    initial = 25 if scenario in ("oed", "random") else 50
    assert on_disk["n_data"] == initial + 3 == metrics.n_data
    for gp in ("gp_x", "gp_y", "gp_theta"):
        q = on_disk["model_quality"][gp]
        assert set(q) == {"rmse", "mae"} and 0 < q["rmse"] <= q["mae"]
    assert "ucb" in on_disk["races"]
    race = on_disk["races"]["ucb"]
    assert set(race) == {"completed", "crashed", "stalled", "crash_step", "crash_s", "steps", "tracking_rmse", "max_lateral"}
    assert race["steps"] > 0
    for phase, stats in on_disk["scp"].items():
        assert set(stats) == {"step_ms_median", "step_ms_p90", "iterations_median", "fallbacks"}
        assert stats["step_ms_median"] <= stats["step_ms_p90"]

    with np.load(tmp_path / "dataset.npz") as z:
        assert z["xp"].shape == (initial + 3, 4) and z["xa"].shape == (initial + 3, 2)
        np.testing.assert_array_equal(z["xa"], z["xp"][:, 2:])
        for name in ("dx", "dy", "dtheta", "collected"):
            assert z[name].shape == (initial + 3,)
        assert z["collected"].sum() == 3 and not z["collected"][:initial].any()

    with open(tmp_path / "trajectory.csv") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == TRAJECTORY_COLUMNS
    assert {r["phase"] for r in rows} >= {"initial", "learning", "racing"}
    assert [int(r["step"]) for r in rows] == list(range(1, len(rows) + 1))
    png = (tmp_path / "trajectory.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_race_from_saved_dataset_and_bad_dataset_files(tmp_path):
    run_scenario(SimConfig(scenario="online-noal", seed=1, **SHORT), tmp_path / "learn")
    sim = Simulation(SimConfig(scenario="race", track="ucb", dataset=tmp_path / "learn" / "dataset.npz"))
    assert sim.models is not None and sim.models.n_data == 53

    np.savez(tmp_path / "wrong_shape.npz", xp=np.zeros((5, 3)), dx=np.zeros(5), dy=np.zeros(5), dtheta=np.zeros(5))
    np.savez(tmp_path / "missing.npz", xp=np.zeros((5, 4)), dx=np.zeros(5))
    (tmp_path / "garbage.npz").write_bytes(b"not a zip file")
    for name, needle in [
        ("wrong_shape.npz", "shape (N, 4)"),
        ("missing.npz", "missing array(s) dy, dtheta"),
        ("garbage.npz", "not a readable .npz"),
        ("absent.npz", "no such dataset file"),
    ]:
        with pytest.raises(ValueError, match=re.escape(needle)) as info:
            Dataset.load(tmp_path / name)
        assert name in str(info.value)


def test_crash_is_detected_when_driven_off_the_track():
    sim = Simulation(SimConfig(scenario="online-noal", track="ucb"))
    for _ in range(5):
        sim.step()
    assert not sim.crashes
    # Steer hard left at speed from the start straight: the car must leave the 0.4 m half width.
    sim._pilot_input = lambda track: np.array([2.0, sim.car.steer_max])
    for _ in range(15):
        sim.step()
        if sim.crashes:
            break
    assert sim.crashes and sim.records[-1].crashed
    track = sim.track
    # The record and the crash marker hold where the car left the track ...
    crash = sim.records[-1]
    assert track.is_outside(np.array([crash.x, crash.y]), crash.s)
    assert sim.crashes[-1] == (crash.x, crash.y)
    # After a crash the car is put back on the centre line.
    assert abs(track.project(sim.state[:2], sim.s).lateral) < 1e-6


def test_the_periodic_grading_never_falls_on_a_step_that_refitted():
    """`quality_every`'s grading of a step whose data update refitted the models comes one step later
    (in the app at 1x the two would add up to the longest interval between steps)."""
    sim = Simulation(SimConfig(steps=60, quality_every=10, learning_only=True))
    refitted, collect = set(), sim.learner.collect

    def recording(*args):
        before = sim.learner.fits
        collect(*args)
        if sim.learner.fits != before:
            refitted.add(sim.step_index + 1)  # the step being taken

    sim.learner.collect = recording
    sim.run()
    graded = [r.step for r in sim.records if np.isfinite(r.model_rmse)]
    assert refitted and not refitted & set(graded)
    due = range(graded[0] // 10 * 10, sim.step_index, 10)
    assert graded == [k + 1 if k in refitted else k for k in due]
    assert any(k in refitted for k in due)  # the case happened: refits every 10 rows fall on due steps


def test_greedy_subset_beats_random_and_newest_subsets(rng):
    from helpers import dense_models

    from rhalc_viz.car import CarParams, features_p, true_increments
    from rhalc_viz.models.dynamics import greedy_logdet_subset

    models = dense_models(60)
    n, k = 120, 60
    xp = features_p(rng.uniform(-np.pi, np.pi, n), rng.uniform(0, 2, n), rng.uniform(-0.8, 0.8, n))
    data = Dataset(xp, *true_increments(xp, 0.2, CarParams()), np.zeros(n, bool))

    def total_logdet(index):
        total = 0.0
        for name in ("gp_x", "gp_y", "gp_theta"):
            gp = getattr(models, name)
            sub = GP(data.inputs(name)[index], data.targets(name)[index], gp.params)
            K = gp.params.signal_var * np.exp(
                -0.5 * np.sum(((sub.X[:, None] - sub.X[None]) / gp.params.length_scales) ** 2, axis=-1)
            )
            total += np.linalg.slogdet(K + gp.params.noise_var * np.eye(len(index)))[1]
        return total

    chosen = greedy_logdet_subset(data, models, k)
    assert len(set(chosen)) == k and np.all(np.diff(chosen) > 0)
    best = total_logdet(chosen)
    assert best > total_logdet(np.arange(n - k, n))
    assert all(best > total_logdet(np.sort(rng.choice(n, k, replace=False))) for _ in range(10))


def test_dataset_stays_bounded_in_long_runs():
    sim = Simulation(SimConfig(scenario="online-al", track="ucb", steps=200, max_data=60))
    sim.run(max_steps=120)
    assert len(sim.data) <= 66 and sim.pruned_rows > 0
    assert sim.models.n_data == len(sim.data) == len(sim.snapshot().data_xy)


def test_commands_posted_during_a_step_apply_together_at_the_next():
    import threading

    sim = Simulation(SimConfig(scenario="online-al", track="ucb", steps=30))
    while sim.phase.name != "learning":
        sim.step()
    gate = threading.Event()
    plan = sim.controller.plan

    def slow_plan(*args, **kwargs):
        gate.set()  # the step is inside the solve now
        sim.post("gamma", 3.5)
        sim.post("learning", False)
        sim.post("v_ref", 99.0)  # clamped to v_max
        return plan(*args, **kwargs)

    sim.controller.plan = slow_plan
    worker = threading.Thread(target=sim.step)
    worker.start()
    worker.join()
    assert gate.is_set()
    during = sim.snapshot()
    assert during.settings.gamma == 10.0 and during.settings.learning  # not applied half-way through the step
    sim.controller.plan = plan
    n = len(sim.data)
    after = sim.step()
    assert after.settings.gamma == 3.5 and not after.settings.learning and after.settings.v_ref == sim.car.v_max
    assert sim.controller_config().gamma == 3.5
    assert len(sim.data) == n


def test_reset_posted_during_a_solve_is_safe():
    import threading

    sim = Simulation(SimConfig(scenario="online-noal", track="ucb", steps=5))
    for _ in range(52):
        sim.step()
    plan = sim.controller.plan

    def plan_and_reset(*args, **kwargs):
        sim.post("reset", SimConfig(scenario="oed", seed=2))
        return plan(*args, **kwargs)

    sim.controller.plan = plan_and_reset
    worker = threading.Thread(target=sim.step)
    worker.start()
    worker.join()
    snap = sim.step()  # the reset applies here, then the new run takes its first step
    assert sim.config.scenario == "oed" and snap.step == 1 and snap.phase == "initial"
    assert len(sim.data) == 1 and snap.track is None


def test_record_log_keeps_the_newest_and_indexes_by_step():
    from rhalc_viz.sim.simulation import RecordLog

    log = RecordLog(keep=3)
    for k in range(10):
        log.append(k)
    assert len(log) == 10 and log[-1] == 9 and log[9] == 9
    assert log[7:10] == [7, 8, 9] and log[8:] == [8, 9] and log[0:2] == []
    assert 3 <= len(list(log)) <= 6 and list(log)[-1] == 9
    with pytest.raises(IndexError, match="dropped"):
        log[0]
    unbounded = RecordLog()
    for k in range(10):
        unbounded.append(k)
    assert list(unbounded) == list(range(10)) and unbounded[2:4] == [2, 3]


def test_a_live_setting_named_like_a_controller_field_reaches_the_controller(monkeypatch):
    """docs/extending.md's example, allowance_speed made a live setting: the controller takes the
    setting's value, not the run's config's, and every other field as before."""
    sim = Simulation(SimConfig(scenario="online-al", track="ucb", steps=5, allowance_speed=0.5))
    before = sim.controller_config()
    live = dataclasses.make_dataclass("LiveAllowance", [("allowance_speed", float, 0.9)], bases=(Settings,),
                                      frozen=True)
    monkeypatch.setattr(simulation, "SETTINGS", (*SETTINGS, "allowance_speed"))
    sim.settings = live(**{name: getattr(sim.settings, name) for name in SETTINGS})
    after = sim.controller_config()
    assert before.allowance_speed == 0.5 and after.allowance_speed == 0.9
    assert after == dataclasses.replace(before, allowance_speed=0.9)


def test_post_returns_ids_and_the_snapshot_says_the_last_applied():
    sim = Simulation(SimConfig(scenario="online-al", track="ucb", steps=5))
    assert sim.snapshot().applied == 0
    first, second = sim.post("kappa", 1.0), sim.post("v_ref", 0.5)
    assert second > first > 0
    assert sim.snapshot().applied == 0 and sim.snapshot().settings.kappa != 1.0  # nothing before the next step
    snap = sim.step()
    assert snap.applied == second and (snap.settings.kappa, snap.settings.v_ref) == (1.0, 0.5)
    reset = sim.post("reset", None)
    snap = sim.step()
    assert snap.applied == reset and snap.run == 1 and snap.step == 1  # the ids go on across a reset
    bad = sim.post("objective", "entropy")
    snap = sim.step()
    assert snap.applied == bad and snap.settings.objective == "logdet" and "entropy" in snap.message
    with pytest.raises(ValueError, match="unknown command"):
        sim.post("speed", 2.0)
    with pytest.raises(ValueError, match="unknown fault"):
        sim.post("fault", "typo_errors")


def test_a_snapshot_stays_as_it_was_while_the_run_goes_on():
    """Records, data, counts and metrics of an old snapshot do not change, even after the record
    log drops its oldest records."""
    from rhalc_viz.sim import records as records_module

    sim = Simulation(SimConfig(scenario="online-al", track="ucb", steps=3, endless=True))
    sim.records = records_module.RecordLog(keep=4)  # trims after 8 records
    sim.run(max_steps=55)
    old = sim.snapshot()
    tail = [(r.step, r.x) for r in old.records]
    metrics = json.dumps(old.metrics().to_dict(), sort_keys=True, default=str)
    n, xa = old.n_data, old.data.xa.copy()
    assert metrics == json.dumps(sim.metrics().to_dict(), sort_keys=True, default=str)
    sim.run(max_steps=12)
    assert len(old.records) == 55 and [(r.step, r.x) for r in old.records] == tail
    assert old.records[-1].step == 55 and old.records[54:] == [old.records[-1]]
    assert len(sim.snapshot().records) == 67 and sim.snapshot().records[-1].step == 67
    assert old.n_data == n == len(old.data) and np.array_equal(old.data.xa, xa)
    assert json.dumps(old.metrics().to_dict(), sort_keys=True, default=str) == metrics
    assert sim.snapshot().metrics().safety["racing"].steps == old.metrics().safety["racing"].steps + 12


def test_names_come_from_one_literal_each():
    import typing

    from rhalc_viz.control import Objective
    from rhalc_viz.sim.scenarios import SCENARIO_NAMES, ScenarioName, make_scenario
    from rhalc_viz.sim.settings import OBJECTIVES

    assert OBJECTIVES == typing.get_args(Objective)
    assert SCENARIO_NAMES == typing.get_args(ScenarioName)
    for name in SCENARIO_NAMES:
        assert make_scenario(name).name == name
    with pytest.raises(ValueError, match="choose one of online-al"):
        make_scenario("nonsense")


def test_a_scenario_of_your_own_runs_and_a_plain_reset_keeps_it():
    from rhalc_viz.sim.scenarios import Phase, Scenario

    mine = Scenario("mine", "20 pilot steps on ucb", (Phase("initial", "pilot", "ucb", 20, True, fresh_start=True),), "")
    sim = Simulation(SimConfig(), scenario=mine)
    sim.run()
    assert sim.done and len(sim.records) == 20 and sim.metrics().scenario == "mine"
    sim.post("reset")
    snap = sim.step()
    assert snap.run == 1 and snap.scenario is mine and snap.step == 1 and not snap.done
    with pytest.raises(ValueError, match="needs a number of steps"):
        Phase("learning", "random", None, None, True)
    with pytest.raises(ValueError, match="driver 'robot'"):
        Phase("learning", "robot", "ucb", 5, True)
    with pytest.raises(TypeError, match="must be a Scenario"):
        Simulation(SimConfig(), scenario="online-al")


@pytest.mark.parametrize("scenario", ["oed", "online-al"])
def test_learning_only_ends_after_the_learning_phase_with_the_same_steps(scenario):
    """The run stops after learning, and up to there it is the full run's, step for step."""
    full = Simulation(SimConfig(scenario=scenario, seed=2, **SHORT))
    short = Simulation(SimConfig(scenario=scenario, seed=2, learning_only=True, **SHORT))
    short.run()
    assert [p.name for p in short.scenario.phases] == ["initial", "learning"]
    assert {r.phase for r in short.records} == {"initial", "learning"}
    full.run(max_steps=len(short.records))
    np.testing.assert_array_equal([(r.x, r.y, r.a, r.alpha) for r in short.records],
                                  [(r.x, r.y, r.a, r.alpha) for r in full.records])
    metrics = short.metrics()
    assert metrics.races == {} and set(metrics.safety) <= {"initial", "learning"}


def test_the_horizon_scale_is_fitted_on_the_unscaled_errors_of_earlier_plans():
    """With `recalibrate_horizon` each plan's covariances carry the scale fitted before it, and the
    scale is the prior-weighted mean of z_k^2 / 2 under the first-order (unscaled) covariances times
    the tracker of the misses of each plan's scaled 2-sigma ellipse: log c_k = rate sum (miss - alpha)."""
    from rhalc_viz.car import DT
    from rhalc_viz.car import step as car_step
    from rhalc_viz.models.calibration import HorizonScale, horizon_squared
    from rhalc_viz.sim.drivers import admissible

    sim = Simulation(SimConfig(scenario="online-al", track="ucb", steps=12, recalibrate_horizon=True))
    while sim.phase.name != "learning":
        sim.step()
    assert sim.learner.horizon_scale == ()
    log_tracker, unscaled = np.zeros(5), []
    for _ in range(8):
        used = np.ones(5)
        used[: len(sim.learner.horizon_scale)] = sim.learner.horizon_scale
        x0 = sim.state.copy()
        snap = sim.step()
        truth = []
        state = x0
        for u in snap.plan.inputs:
            state = car_step(state, admissible(state, u, sim.car), DT, sim.car)
            truth.append(state[:2])
        unscaled.append(horizon_squared(np.array(truth), snap.plan.states[1:, :2],
                                        snap.plan.position_cov / used[:, None, None]))
        log_tracker += HorizonScale().rate * ((unscaled[-1] > 4.0 * used) - math.exp(-2.0))
        assert sim.controller_config().horizon_scale == sim.learner.horizon_scale
    mean = (3.0 + 0.5 * np.sum(unscaled, axis=0)) / (3.0 + len(unscaled))
    np.testing.assert_allclose(sim.learner.horizon_scale, mean * np.exp(log_tracker), rtol=1e-6)
    off = Simulation(SimConfig(scenario="online-al", track="ucb", steps=12, recalibrate_horizon=False))
    off.run(max_steps=58)
    assert off.learner.horizon_scale == () and off.controller_config().horizon_scale == ()


def test_laps_are_counted_in_every_phase():
    """Driven round ucb's centre line twice in a learning phase: 0, then 1, then 2 laps done."""
    track = Track.from_name("ucb")
    laps = Laps(SimConfig(scenario="online-al", track="ucb"))
    centre = track.centre_line(400)
    laps.start(track, centre[0], fresh=True)
    done = []
    for p in np.vstack([centre[1:], centre, centre[:3]]):  # two laps and a little past the start line
        laps.advance(track, p, "learning", 0.1)
        done.append(laps.laps_done(track))
    assert done[0] == 0 and done[len(centre) // 2] == 0
    assert done[len(centre) + len(centre) // 2] == 1 and done[-1] == 2
    assert laps.laps_done(None) == 0  # the free area has no laps
