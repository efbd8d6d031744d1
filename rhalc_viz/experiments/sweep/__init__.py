"""`app.py sweep`: a grid of run settings x seeds, in local processes or on a Dask cluster, with every
metric per cell against a baseline cell (sweep.json, sweep.md) and a figure per axis.

Modules: `grid` (the `Study` and its cells, from the command line or a TOML file), `engine` (the
runs: local processes or Dask, resume, failures; `run_study`, which `reproduce` runs its preset
with), `report` (sweep.json from the statistics of `experiments/stats.py`, sweep.md and the
figures). Layout of the output folder:

    DIR/runs/<cell name>/seed<s>/      one run each, as `run` writes it (metrics.json last) + wall.json
    DIR/sweep.json, DIR/sweep.md       every metric per cell, against the baseline cell
    DIR/fig_<axis>.png                 a figure per axis
"""

from __future__ import annotations

from pathlib import Path

from .engine import Engine, RunFn, run_study
from .grid import Study, options
from .report import build_sweep_table, make_axis_figures, render_sweep_markdown

__all__ = ["Study", "options", "sweep"]


def sweep(study: Study, out: Path, *, jobs: int = 2, scheduler: str | None = None, run_fn: RunFn | None = None,
          mp_context: str = "spawn", figures: bool = True) -> dict:
    """Run `study` into `out` with `jobs` local processes, or on the Dask cluster at `scheduler`
    (tcp://HOST:PORT), resuming finished runs, then write sweep.json, sweep.md and the figures;
    returns sweep.json's content. `run_fn` replaces `run_scenario` (tests)."""
    out = Path(out)
    runs = run_study(study, out, Engine(jobs, scheduler, mp_context), run_fn, "sweep")
    table = {**build_sweep_table(runs), "this_call": runs.this_call}
    return runs.write(out, "sweep", table, render_sweep_markdown(table), make_axis_figures if figures else None)
