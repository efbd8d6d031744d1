"""The examples under examples/ run as a user would run them, and say what they promise."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run_example(name: str, *args, cwd: Path) -> str:
    result = subprocess.run([sys.executable, str(EXAMPLES / name), *map(str, args)], cwd=cwd,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    return result.stdout


def test_fit_and_plan(tmp_path, rng):
    from rhalc_viz import DT, CarParams, Dataset, feature_speed, features_p, step

    car, n = CarParams(), 60
    theta, v, alpha = rng.uniform(-np.pi, np.pi, n), rng.uniform(0.0, 2.0, n), rng.uniform(-0.7, 0.7, n)
    a = np.clip(rng.uniform(-2, 2, n), -v / DT, (car.v_max - v) / DT)
    x0 = np.column_stack([np.zeros(n), np.zeros(n), theta, v])
    d = step(x0, np.column_stack([a, alpha]), DT, car) - x0
    Dataset(features_p(theta, feature_speed(v, a, DT, "mid-speed"), alpha), d[:, 0], d[:, 1], d[:, 2],
            np.ones(n, bool)).save(tmp_path / "dataset.npz")
    out = run_example("fit_and_plan.py", tmp_path / "dataset.npz", cwd=tmp_path)
    assert "60 rows (mid-speed inputs)" in out and "GP_theta: length scales" in out
    assert "plan: converged" in out or "plan: max-iterations" in out


@pytest.mark.slow
def test_custom_scenario(tmp_path):
    out = run_example("custom_scenario.py", tmp_path / "custom.png", cwd=tmp_path)
    assert "gp_theta: RMSE" in out and "'upenn'" in out and "figure written" in out
    assert (tmp_path / "custom.png").stat().st_size > 10_000


def test_own_track(tmp_path):
    out = run_example("own_track.py", cwd=tmp_path)
    assert "oval: 17.42 m" in out  # 2 x 4 m straights + 2 half circles of radius 1.5 m
    assert "s = 2.000 m, +0.300 m left" in out and "[2.  0.3]" in out
    bad = tmp_path / "bad.toml"
    bad.write_text("half_width = -1\n")
    result = subprocess.run([sys.executable, str(EXAMPLES / "own_track.py"), str(bad)], capture_output=True, text=True)
    assert result.returncode == 1 and str(bad) in result.stderr
