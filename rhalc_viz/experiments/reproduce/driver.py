"""`app.py reproduce`: one fixed sweep. Every variant over the seeds runs on the sweep engine
(local processes or a Dask cluster, resuming finished runs: `experiments/sweep/engine.py`), then
table.json, table.md and the figures are written."""

from __future__ import annotations

import math
import sys
from pathlib import Path

from ...control import DEFAULT_KAPPA
from ...files import atomic_write, read_json, write_json
from ...sim.metrics import ModelError
from ..sweep.engine import RunFn, engine_for, load_metrics, read_wall, run_tasks
from .figures import make_calibration_figure, make_figures, make_kappa_figure
from .report import render_markdown
from .specs import TABLE_I, RunSpec, Variant, variants
from .table import build_table


def _check(seeds: int, jobs: int, kappas) -> None:
    if seeds < 1 or jobs < 1:
        raise ValueError("seeds and jobs must be >= 1")
    if any(not (math.isfinite(k) and k >= 0) for k in kappas):
        raise ValueError(f"--kappas must be finite numbers >= 0, got {list(kappas)}")


def _missing(runs: dict, seeds: int, failures: dict[RunSpec, str]) -> list[dict]:
    """The runs without metrics, with the reason (the error of a failed run)."""
    return [{"scenario": v.scenario, "objective": v.objective, "kappa": v.kappa, "track": v.track, "seed": s,
             "reason": failures.get(RunSpec(v, s), "no metrics.json (not run or interrupted)")}
            for v in runs for s in range(seeds) if runs[v][s] is None]


def _table(out: Path, all_variants: tuple[Variant, ...], seeds: int, jobs: int, kappas,
           failures: dict[RunSpec, str]) -> dict:
    """table.json's content from the run folders."""
    specs = {v: [RunSpec(v, s) for s in range(seeds)] for v in all_variants}
    runs = {v: [load_metrics(sp.path(out), sp.config()) for sp in sps] for v, sps in specs.items()}
    walls = {v: [read_wall(sp.path(out)) for sp in sps] for v, sps in specs.items()}
    fresh = {v.name: [_fresh_quality(read_json(sp.path(out) / "fresh_fit.json")) for sp in sps]
             for v, sps in specs.items() if v.name in TABLE_I.values()}
    return build_table(runs, walls, seeds, jobs, _missing(runs, seeds, failures), kappas, fresh)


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
    all_variants = variants(kappas)
    specs = {RunSpec(v, s).task(): RunSpec(v, s) for v in all_variants for s in range(seeds)}
    executed = run_tasks(list(specs), out, engine_for(jobs, scheduler, mp_context), run_fn, desc="reproduce")
    failures = {specs[task]: error for task, error in executed.failures.items()}

    table = _table(out, all_variants, seeds, jobs, kappas, failures)
    table["this_call"] = {"runs_done": executed.runs_done, "runs_failed": len(failures), "wall_s": executed.wall_s,
                          "jobs": jobs}
    if scheduler is not None:
        table["this_call"]["scheduler"] = scheduler
    write_json(out / "table.json", table)
    with atomic_write(out / "table.md") as f:
        f.write(render_markdown(table))
    if figures:
        make_figures(out)
        make_kappa_figure(out, table)
        make_calibration_figure(out, table)
    if failures:
        print(f"reproduce: {len(failures)} of {executed.runs_done} runs failed; see {out / 'table.md'} (missing runs)", file=sys.stderr)
    print(f"reproduce: tables in {out / 'table.md'} and {out / 'table.json'}", file=sys.stderr)
    return table
