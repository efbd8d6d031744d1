"""`app.py reproduce`: one fixed sweep, `reproduce_study`. Every variant over the seeds runs on the
sweep engine (`run_study`: local processes or a Dask cluster, resuming finished runs), then table.json,
table.md and the figures are written."""

from __future__ import annotations

import math
from pathlib import Path

from ...control import DEFAULT_KAPPA
from ...files import atomic_write, read_json, write_json
from ...sim.metrics import ModelError
from ..sweep.driver import run_study
from ..sweep.engine import RunFn, engine_for
from .figures import make_calibration_figure, make_figures, make_kappa_figure
from .report import render_markdown
from .study import TABLE_I, reproduce_study
from .table import build_table


def _check(seeds: int, jobs: int, kappas) -> None:
    if seeds < 1 or jobs < 1:
        raise ValueError("seeds and jobs must be >= 1")
    if any(not (math.isfinite(k) and k >= 0) for k in kappas):
        raise ValueError(f"--kappas must be finite numbers >= 0, got {list(kappas)}")


def _fresh_quality(values) -> dict[str, ModelError] | None:
    """The model quality of a run's fresh_fit.json (None if it is missing)."""
    if not isinstance(values, dict) or "model_quality" not in values:
        return None
    return {gp: ModelError(**e) for gp, e in values["model_quality"].items()}


def reproduce(
    seeds: int,
    jobs: int,
    out: Path,
    *,
    run_fn: RunFn | None = None,
    mp_context: str = "spawn",
    figures: bool = True,
    kappas=(0.0, DEFAULT_KAPPA),
    scheduler: str | None = None,
) -> dict:
    """Run every scenario x `seeds` seeds with `jobs` processes (or on the Dask cluster at
    `scheduler`) into `out`, then write the tables and figures; returns the content of table.json.
    `kappas`: the kappa ablation's values (the default kappa is always among them).

    `run_fn(config, run_dir)` replaces `run_scenario` (tests); it must be a picklable top-level
    function. Finished runs (a readable metrics.json) are not redone.
    """
    _check(seeds, jobs, kappas)
    out = Path(out)
    result = run_study(reproduce_study(seeds, kappas), out, engine_for(jobs, scheduler, mp_context), run_fn, "reproduce")
    fresh = {name: [_fresh_quality(read_json(folder / "fresh_fit.json")) for folder in result.folders[name]]
             for name in TABLE_I.values()}
    table = build_table(result.metrics, result.walls, seeds, jobs, result.missing, kappas, fresh)
    table["this_call"] = {**result.this_call(scheduler or f"{jobs} local processes"), "jobs": jobs}
    write_json(out / "table.json", table)
    with atomic_write(out / "table.md") as f:
        f.write(render_markdown(table))
    if figures:
        make_figures(out)
        make_kappa_figure(out, table)
        make_calibration_figure(out, table)
    result.report(out / "table.md", out / "table.json")
    return table
