"""`app.py sweep`: every cell of a study x its seeds on the engine (local processes or a Dask
cluster, resuming finished runs), then sweep.json, sweep.md and a figure per axis.

Layout of the output folder:

    DIR/runs/<cell name>/seed<s>/      one run each, as `run` writes it (metrics.json last) + wall.json
    DIR/sweep.json, DIR/sweep.md       every metric per cell, against the baseline cell
    DIR/fig_<axis>.png                 a figure per axis
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from ...files import atomic_write, write_json
from ...sim.metrics import RunMetrics
from .engine import (
    Engine,
    Executed,
    RunFn,
    Task,
    engine_for,
    load_metrics,
    read_wall,
    run_tasks,
)
from .figures import make_axis_figures
from .grid import Study
from .report import render_sweep_markdown
from .table import build_sweep_table


def tasks(study: Study) -> list[Task]:
    """One task per cell and seed, in the order of the cells."""
    return [Task(study.config(cell, s), f"runs/{cell.name}/seed{s}", f"{cell.label or cell.name} seed {s}",
                 cell.fresh_restarts) for cell in study.cells() for s in range(study.seeds)]


def _check_tracks(study: Study) -> None:
    from ...track import Track

    tracks = {study.fixed.get("track")} | {cell.settings.get("track") for cell in study.cells()}
    for name in tracks - {None}:
        Track.from_name(name)  # raises a TrackFileError / ValueError that names the problem


def sweep(
    study: Study,
    out: Path,
    *,
    jobs: int = 2,
    scheduler: str | None = None,
    run_fn: RunFn | None = None,
    mp_context: str = "spawn",
    figures: bool = True,
) -> dict:
    """Run `study` into `out` with `jobs` local processes, or on the Dask cluster at `scheduler`
    (tcp://HOST:PORT), then write sweep.json, sweep.md and the figures; returns sweep.json's content.

    `run_fn(config, run_dir)` replaces `run_scenario` (tests); a picklable top-level function.
    """
    out = Path(out)
    result = run_study(study, out, engine_for(jobs, scheduler, mp_context), run_fn, "sweep")
    table = build_sweep_table(study, result.metrics, result.missing)
    table["this_call"] = result.this_call(scheduler or f"{jobs} local processes")
    write_json(out / "sweep.json", table)
    with atomic_write(out / "sweep.md") as f:
        f.write(render_sweep_markdown(table))
    if figures:
        make_axis_figures(out, table)
    result.report(out / "sweep.md", out / "sweep.json")
    return table


@dataclasses.dataclass(frozen=True)
class StudyRuns:
    """What `run_study` left in the output folder, by cell name and seed."""

    study: Study
    desc: str
    """The command's name in messages."""
    metrics: dict[str, list[RunMetrics | None]]
    """Cell name -> each seed's metrics (None: the run is missing)."""
    walls: dict[str, list[dict]]
    """Cell name -> each seed's wall.json ({"wall_s", "cpu_s"}, None where unknown)."""
    folders: dict[str, list[Path]]
    """Cell name -> each seed's run folder."""
    missing: list[dict]
    """{cell, seed, reason} of every run without metrics."""
    executed: Executed

    def this_call(self, engine: str) -> dict:
        """What this call did (the tables' `this_call`)."""
        e = self.executed
        return {"runs_done": e.runs_done, "runs_failed": len(e.failures), "wall_s": e.wall_s, "engine": engine}

    def report(self, *results: Path) -> None:
        """The closing lines on stderr: failures, how many runs finished, where the results are."""
        runs = sum(len(ms) for ms in self.metrics.values())
        if self.executed.failures:
            print(f"{self.desc}: {len(self.executed.failures)} of {self.executed.runs_done} runs failed; see "
                  f"{results[0]} (missing runs)", file=sys.stderr)
        print(f"{self.desc}: {runs - len(self.missing)} of {runs} runs finished; results in "
              f"{' and '.join(map(str, results))}", file=sys.stderr)


def run_study(study: Study, out: Path, engine: Engine, run_fn: RunFn | None, desc: str) -> StudyRuns:
    """Run every unfinished run of `study` into `out` on `engine`, then read every run's files back."""
    _check_tracks(study)
    all_tasks = tasks(study)
    executed = run_tasks(all_tasks, out, engine, run_fn, desc=desc)
    metrics: dict[str, list] = {}
    walls: dict[str, list] = {}
    folders: dict[str, list] = {}
    missing = []
    for task, cell in zip(all_tasks, (c for c in study.cells() for _ in range(study.seeds))):
        m = load_metrics(task.path(out), task.config)
        metrics.setdefault(cell.name, []).append(m)
        walls.setdefault(cell.name, []).append(read_wall(task.path(out)))
        folders.setdefault(cell.name, []).append(task.path(out))
        if m is None:
            missing.append({"cell": cell.label or cell.name, "seed": task.config.seed,
                            "reason": executed.failures.get(task, "no metrics.json (not run or interrupted)")})
    return StudyRuns(study, desc, metrics, walls, folders, missing, executed)
