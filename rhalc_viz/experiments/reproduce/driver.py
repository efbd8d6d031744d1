"""`app.py reproduce`: run every variant over the seeds in a process pool (resuming finished runs),
then write table.json, table.md and the figures."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

from ...control import DEFAULT_KAPPA
from ...files import atomic_write, read_json, write_json
from .figures import make_calibration_figure, make_figures, make_kappa_figure
from .pool import RunFn, load_metrics, read_wall, run_pool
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
    fresh = {v.name: [read_json(sp.path(out) / "fresh_fit.json") for sp in sps]
             for v, sps in specs.items() if v.name in TABLE_I.values()}
    return build_table(runs, walls, seeds, jobs, _missing(runs, seeds, failures), kappas, fresh)


def reproduce(
    seeds: int,
    jobs: int,
    out: Path,
    *,
    run_fn: RunFn | None = None,
    mp_context: str = "spawn",
    figures: bool = True,
    kappas=(0.0, DEFAULT_KAPPA),
) -> dict:
    """Run every scenario x `seeds` seeds with `jobs` processes into `out`, then write the tables
    and figures; returns the content of table.json. `kappas`: the kappa ablation's values (the
    default kappa is always among them).

    `run_fn(config, run_dir)` replaces `run_scenario` (tests); it must be a picklable top-level
    function. Finished runs (a readable metrics.json) are not redone.
    """
    from tqdm import tqdm

    _check(seeds, jobs, kappas)
    out = Path(out)
    all_variants = variants(kappas)
    specs = [RunSpec(v, s) for v in all_variants for s in range(seeds)]
    todo = [sp for sp in specs if load_metrics(sp.path(out), sp.config()) is None]
    t_start = time.perf_counter()
    with tqdm(total=len(specs), initial=len(specs) - len(todo), desc="reproduce", unit="run", file=sys.stderr) as bar:
        failures = run_pool(todo, jobs, out, run_fn, mp_context, bar)
    elapsed = time.perf_counter() - t_start

    table = _table(out, all_variants, seeds, jobs, kappas, failures)
    table["this_call"] = {"runs_done": len(todo), "runs_failed": len(failures), "wall_s": elapsed, "jobs": jobs}
    write_json(out / "table.json", table)
    with atomic_write(out / "table.md") as f:
        f.write(render_markdown(table))
    if figures:
        make_figures(out)
        make_kappa_figure(out, table)
        make_calibration_figure(out, table)
    if failures:
        print(f"reproduce: {len(failures)} of {len(todo)} runs failed; see {out / 'table.md'} (missing runs)", file=sys.stderr)
    print(f"reproduce: tables in {out / 'table.md'} and {out / 'table.json'}", file=sys.stderr)
    return table
