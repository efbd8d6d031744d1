"""RunMetrics: metrics.json as typed fields, written and read back, files of older versions included."""

import json
from pathlib import Path

from rhalc_viz.sim import SimConfig, Simulation
from rhalc_viz.sim.laps import SafetyCount
from rhalc_viz.sim.metrics import ModelError, RaceResult, RunMetrics

OLD_RUN = Path(__file__).resolve().parents[1] / "data" / "replay_v1" / "metrics.json"
"""metrics.json of a run made before RunMetrics existed (the dictionaries of `Snapshot.metrics`)."""


def test_metrics_go_to_json_and_back_unchanged():
    sim = Simulation(SimConfig(scenario="online-al", track="ucb", steps=3))
    sim.run(max_steps=56)
    metrics = sim.metrics()
    text = json.dumps(metrics.to_dict(), sort_keys=True, default=str)
    again = RunMetrics.from_dict(json.loads(text))
    assert json.dumps(again.to_dict(), sort_keys=True, default=str) == text
    assert isinstance(again.model_quality["gp_x"], ModelError) and isinstance(again.safety["learning"], SafetyCount)
    assert again.n_data == len(sim.data) and again.safety["learning"].steps == 3


def test_a_metrics_file_of_an_older_version_loads():
    values = json.loads(OLD_RUN.read_text())
    old = RunMetrics.from_dict(values)
    assert (old.scenario, old.seed, old.n_data, old.kappa, old.gp_inputs) == ("online-al", 0, 54, 4.0, "mid-speed")
    assert old.model_quality["gp_theta"].rmse == values["model_quality"]["gp_theta"]["rmse"]
    assert old.calibration["learning"].one_step["gp_x"].n == 4 and old.config["v_ref"] == 0.8
    # Older still: before the margins, the mid-speed inputs, pruning, calibration and laps given up.
    for key in ("kappa", "gp_inputs", "pruned_rows", "calibration", "variance_scale"):
        del values[key]
    values["races"] = {"ucb": {"completed": False, "crashed": True, "crash_step": 7, "crash_s": 3.5, "steps": 9,
                               "tracking_rmse": 0.2, "max_lateral": 0.4}}
    older = RunMetrics.from_dict({**values, "a_field_from_the_future": 1})
    assert (older.kappa, older.gp_inputs, older.pruned_rows, older.calibration) == (0.0, "paper", 0, {})
    race = older.races["ucb"]
    assert isinstance(race, RaceResult) and not race.stalled and race.verdict == "crashed"
