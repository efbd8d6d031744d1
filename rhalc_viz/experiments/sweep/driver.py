"""`app.py sweep`: every cell of a study x its seeds on the engine (local processes or a Dask
cluster, resuming finished runs), then sweep.json, sweep.md and a figure per axis.

Layout of the output folder:

    DIR/runs/<cell name>/seed<s>/      one run each, as `run` writes it (metrics.json last) + wall.json
    DIR/sweep.json, DIR/sweep.md       every metric per cell, against the baseline cell
    DIR/fig_<axis>.png                 a figure per axis
"""

from __future__ import annotations

import sys
from pathlib import Path

from ...files import atomic_write, write_json
from .engine import RunFn, Task, engine_for, load_metrics, run_tasks
from .figures import make_axis_figures
from .grid import Study
from .report import render_sweep_markdown
from .table import build_sweep_table


def tasks(study: Study) -> list[Task]:
    """One task per cell and seed, in the order of the cells."""
    return [Task(study.config(cell, s), f"runs/{cell.name}/seed{s}", f"{cell.name} seed {s}")
            for cell in study.cells() for s in range(study.seeds)]


def _check_tracks(study: Study) -> None:
    from ...track import Track

    tracks = {study.fixed.get("track")} | set(study.axes.get("track", ()))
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
    _check_tracks(study)
    engine = engine_for(jobs, scheduler, mp_context)
    all_tasks = tasks(study)
    executed = run_tasks(all_tasks, out, engine, run_fn, desc="sweep")
    by_cell: dict[str, list] = {}
    missing = []
    for task in all_tasks:
        cell = task.folder.split("/")[1]
        m = load_metrics(task.path(out), task.config)
        by_cell.setdefault(cell, []).append(m)
        if m is None:
            missing.append({"cell": cell, "seed": task.config.seed,
                            "reason": executed.failures.get(task, "no metrics.json (not run or interrupted)")})
    table = build_sweep_table(study, by_cell, missing)
    table["this_call"] = {"runs_done": executed.runs_done, "runs_failed": len(executed.failures),
                          "wall_s": executed.wall_s, "engine": scheduler or f"{jobs} local processes"}
    write_json(out / "sweep.json", table)
    with atomic_write(out / "sweep.md") as f:
        f.write(render_sweep_markdown(table))
    if figures:
        make_axis_figures(out, table)
    if executed.failures:
        print(f"sweep: {len(executed.failures)} of {executed.runs_done} runs failed; see {out / 'sweep.md'} "
              "(missing runs)", file=sys.stderr)
    print(f"sweep: {len(all_tasks) - len(missing)} of {len(all_tasks)} runs finished; results in "
          f"{out / 'sweep.md'} and {out / 'sweep.json'}", file=sys.stderr)
    return table
