"""`app.py sweep`: every cell of a study x its seeds on the engine (local processes or a Dask
cluster, resuming finished runs), then sweep.json, sweep.md and a figure per axis.

Layout of the output folder:

    DIR/runs/<cell name>/seed<s>/      one run each, as `run` writes it (metrics.json last) + wall.json
    DIR/sweep.json, DIR/sweep.md       every metric per cell, against the baseline cell
    DIR/fig_<axis>.png                 a figure per axis
"""

from __future__ import annotations

from pathlib import Path

from .engine import Engine, RunFn, run_study
from .grid import Study
from .report import build_sweep_table, make_axis_figures, render_sweep_markdown


def sweep(study: Study, out: Path, *, jobs: int = 2, scheduler: str | None = None, run_fn: RunFn | None = None,
          mp_context: str = "spawn", figures: bool = True) -> dict:
    """Run `study` into `out` with `jobs` local processes, or on the Dask cluster at `scheduler`
    (tcp://HOST:PORT), then write sweep.json, sweep.md and the figures; returns sweep.json's content.
    `run_fn` replaces `run_scenario` (tests)."""
    out = Path(out)
    runs = run_study(study, out, Engine(jobs, scheduler, mp_context), run_fn, "sweep")
    table = {**build_sweep_table(runs), "this_call": runs.this_call}
    return runs.write(out, "sweep", table, render_sweep_markdown(table), make_axis_figures if figures else None)
