"""`app.py reproduce`: every scenario over many seeds in parallel, then the paper's Table I, race
counts, SCP timings, the objective ablation, the claims, and figures laid out like the paper's Figs. 2-3.

Layout of the output folder:

    DIR/runs/<scenario>[-<objective>][-<track>][-kappa<k>]/seed<s>/
                                                  one `run_scenario` each (metrics.json last) + wall.json
    DIR/table.md, DIR/table.json                  the tables (written atomically)
    DIR/fig_offline.png, DIR/fig_online.png       seed 0, paper Figs. 2 and 3
    DIR/fig_kappa.png                             the kappa ablation: crashes while learning and RMSE
    DIR/fig_calibration.png                       reliability curves of the learned models

`reproduce` is one fixed sweep: its runs go through the sweep engine (`experiments/sweep/engine.py`:
local processes or a Dask cluster, resume, failures) and its statistics are the sweep's
(`experiments/stats.py`). Modules: `study` (what is run), `table` (table.json), `claims` (the
paper's claims), `report` (table.md), `figures`.
"""

from __future__ import annotations

import math
from pathlib import Path

from ...control import DEFAULT_KAPPA
from ..sweep.engine import Engine, RunFn, run_study
from .figures import make_figures
from .report import render_markdown
from .study import reproduce_study
from .table import build_table

__all__ = ["reproduce"]


def reproduce(seeds: int, jobs: int, out: Path, *, run_fn: RunFn | None = None, mp_context: str = "spawn",
              figures: bool = True, kappas=(0.0, DEFAULT_KAPPA), scheduler: str | None = None) -> dict:
    """Run every scenario x `seeds` seeds with `jobs` processes (or on the Dask cluster at
    `scheduler`) into `out`, then write the tables and figures; returns the content of table.json.
    `kappas`: the kappa ablation's values (0 and the default kappa are always among them).

    `run_fn(config, run_dir)` replaces `run_scenario` (tests); it must be a picklable top-level
    function. Finished runs (a readable metrics.json) are not redone.
    """
    if seeds < 1 or jobs < 1:
        raise ValueError("seeds and jobs must be >= 1")
    if any(not (math.isfinite(k) and k >= 0) for k in kappas):
        raise ValueError(f"--kappas must be finite numbers >= 0, got {list(kappas)}")
    out = Path(out)
    result = run_study(reproduce_study(seeds, kappas), out, Engine(jobs, scheduler, mp_context), run_fn, "reproduce")
    table = build_table(result, kappas)
    table["this_call"] = {**result.this_call, "jobs": jobs}
    return result.write(out, "table", table, render_markdown(table), make_figures if figures else None)
