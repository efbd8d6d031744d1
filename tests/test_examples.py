"""The examples under examples/ run as a user would run them, and say what they promise."""

import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run_example(name: str, *args, cwd: Path) -> str:
    result = subprocess.run([sys.executable, str(EXAMPLES / name), *map(str, args)], cwd=cwd,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    return result.stdout


def test_fit_and_plan(tmp_path, rng):
    from rhalc_viz.models import random_dataset

    random_dataset(rng, 60).save(tmp_path / "dataset.npz")
    out = run_example("fit_and_plan.py", tmp_path / "dataset.npz", cwd=tmp_path)
    assert "60 rows (mid-speed inputs)" in out and "GP_theta: length scales" in out
    assert "plan: converged" in out or "plan: max-iterations" in out
    out = run_example("fit_and_plan.py", cwd=tmp_path)  # no argument: the example run's dataset
    assert "150 rows (mid-speed inputs)" in out and "plan: " in out


@pytest.mark.slow
def test_custom_scenario(tmp_path):
    out = run_example("custom_scenario.py", tmp_path / "custom.png", cwd=tmp_path)
    assert "gp_theta: RMSE" in out and "race on upenn: completed" in out and "figure written" in out
    assert (tmp_path / "custom.png").stat().st_size > 10_000


def test_own_track(tmp_path):
    out = run_example("own_track.py", cwd=tmp_path)
    assert "oval: 17.42 m" in out  # 2 x 4 m straights + 2 half circles of radius 1.5 m
    assert "s = 2.000 m, +0.300 m left" in out and "[2.  0.3]" in out
    bad = tmp_path / "bad.toml"
    bad.write_text("half_width = -1\n")
    result = subprocess.run([sys.executable, str(EXAMPLES / "own_track.py"), str(bad)], capture_output=True, text=True)
    assert result.returncode == 1 and str(bad) in result.stderr


def test_the_example_run_replays():
    """examples/online-al-seed0 (the README's replay example) loads with this version's reader."""
    from rhalc_viz.sim.replay import Replay

    run = Replay.load(EXAMPLES / "online-al-seed0")
    rows = (EXAMPLES / "online-al-seed0" / "trajectory.csv").read_text().strip().splitlines()
    assert run.n == len(rows) - 1 and run.config.scenario == "online-al" and run.config.seed == 0
