"""One seed, one run: `run`, the web app (its loop at full speed, the scene and a render thread
beside it) and a `sweep` cell give the same trajectory to the last digit written, refits included."""

from __future__ import annotations

import csv
from pathlib import Path

from waiting import wait_for

from rhalc_viz.experiments import sweep as S
from rhalc_viz.experiments.run import run_scenario
from rhalc_viz.sim.config import SimConfig
from rhalc_viz.viewer import ViewerApp

# 50 initial rows and 25 learning ones: two refits (at 60 and 70 rows), the first with fresh starts.
SETTINGS = {"scenario": "online-al", "track": "ucb", "seed": 0, "steps": 25, "learning_only": True}
TIMINGS = {"scp_ms"}
"""The trajectory's columns that are times (they differ from run to run)."""


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: v for k, v in row.items() if k not in TIMINGS} for row in csv.DictReader(f)]


def test_run_the_app_and_a_sweep_give_the_same_trajectory(tmp_path):
    config = SimConfig(**SETTINGS)
    run_scenario(config, tmp_path / "run", record=False)
    from_run = _rows(tmp_path / "run" / "trajectory.csv")
    assert len(from_run) == 75 and from_run[-1]["phase"] == "learning"

    fixed = [f"{k}={v}" for k, v in SETTINGS.items() if k not in ("seed", "track")]
    study = S.Study.from_options(grid=[f"track={SETTINGS['track']}"], fixed=fixed, seeds=1)  # seed 0
    S.sweep(study, tmp_path / "sweep", jobs=1, figures=False)
    [trajectory] = (tmp_path / "sweep" / "runs").glob("**/trajectory.csv")
    assert _rows(trajectory) == from_run

    app = ViewerApp(config, port=0, speed=0).start()
    try:
        wait_for(lambda: app.snapshot().done, timeout=120, what="the app's run to end")
        records = app.snapshot().records
    finally:
        app.stop()
    run_xy = [(float(r["x"]), float(r["y"]), float(r["theta"]), float(r["v"])) for r in from_run]
    app_xy = [(float(f"{r.x:.6g}"), float(f"{r.y:.6g}"), float(f"{r.theta:.6g}"), float(f"{r.v:.6g}"))
              for r in records]
    assert app_xy == run_xy
