"""`app.py bench`: per-step time of the SCP controller by mode, QP backend, horizon and data size,
with IPOPT (through CasADi) as a peer on the same nonconvex problems; `bench` captures the problems,
solves them, prints the table and the targets and writes `out/bench.json`.

The problems are `Controller.plan` calls recorded in seeded closed-loop runs at kappa = 0 (the
paper's formulation, which the IPOPT peer models), with the run's models cut down or extended to N
rows (`problems`). Every solver starts from the captured previous plan, shifted; IPOPT from exactly
the starts the SCP runs from, with their penalised rows, and both are scored by the controller's
merit phi (`ipopt`). The solvers solve each problem back to back, the order rotating from problem to
problem, a row per (mode, solver, H, N) (`solves`); growth exponents and speed targets: `report`.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import sys
import time
from importlib import metadata
from pathlib import Path

from ...files import write_json
from ...threads import limit_blas_threads, usable_cores
from .ipopt import IPOPT_OPTIONS, casadi_available
from .problems import H_CAPTURE, RUN_ROWS, capture_problems
from .report import TARGETS, evaluate_target, format_growth, format_table, format_target, growth_fits
from .solves import N_FOR_H, SCP_SOLVERS, BenchSettings, bench_rows, row_groups

__all__ = ["bench"]

BLAS_THREADS = 1
"""BLAS threads per library during the benchmark (`rhalc_viz.threads.limit_blas_threads`)."""


def _load() -> float | None:
    """The 1-minute load average (other jobs inflate wall times)."""
    return round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None


def bench(out: Path, quick: bool = False, settings: BenchSettings | None = None) -> dict:
    """Run the benchmark, print the table and the targets, write `out/bench.json`; returns its content."""
    from threadpoolctl import threadpool_info
    from tqdm import tqdm

    t_start = time.perf_counter()
    limit_blas_threads(BLAS_THREADS)
    pools = [f"{p.get('internal_api')} {p.get('num_threads')} thread(s)" for p in threadpool_info()
             if p.get("user_api") == "blas"]
    settings = settings or (BenchSettings.quick_settings() if quick else BenchSettings())
    have_casadi = casadi_available()
    cores = usable_cores()
    machine = dict(platform=platform.platform(), python=platform.python_version(), cpu_count=os.cpu_count(),
                   cpus_available=cores, load_average_start=_load())
    print("bench: SCP solvers " + ", ".join(s.name for s in SCP_SOLVERS)
          + ("" if have_casadi else "; casadi is not installed (optional extra `bench`: pip install "
             "'rhalc_viz[bench]'), skipping the IPOPT rows"))
    print(f"bench: BLAS limited to {BLAS_THREADS} thread(s) per library ({', '.join(pools) or 'none loaded'}); "
          f"{cores} cores available, load average {machine['load_average_start']} at the start")
    print(f"bench: {settings.problems_per_row} problems per row from seeds {list(settings.seeds)}; times are wall "
          "(perf_counter) and CPU (process_time) per step; solvers interleaved per problem")

    t0 = time.perf_counter()
    steps = (2 * RUN_ROWS + settings.racing_steps) * len(settings.seeds)
    with tqdm(total=steps, desc="capture runs", unit="step", file=sys.stderr, leave=False) as bar:
        problems = capture_problems(settings.seeds, settings.per_seed, progress=bar.update,
                                    racing_steps=settings.racing_steps)
    capture_s = time.perf_counter() - t0
    solves = sum(g.solves for g in row_groups(problems, settings, have_casadi))
    with tqdm(total=solves, desc="bench solves", unit="solve", file=sys.stderr) as bar:
        rows, model_build_s, ipopt_build_s = bench_rows(problems, settings, have_casadi, progress=bar)
    fits = growth_fits(rows, H=H_CAPTURE, N=N_FOR_H)

    print(f"\n{format_table(rows)}\n\ngrowth exponents (least squares on log median wall ms):")
    print(f"{format_growth(fits, H=H_CAPTURE, N=N_FOR_H)}\n")
    targets = [evaluate_target(t, rows) for t in TARGETS]
    print("\n".join(format_target(t, res) for t, res in zip(TARGETS, targets)))
    machine["load_average_end"] = _load()
    print(f"bench: load average {machine['load_average_end']} at the end on {cores} cores "
          "(other jobs inflate wall times; compare rows of one run, or the CPU column)")
    total_s = time.perf_counter() - t_start
    meta = dict(
        machine=machine, settings=dataclasses.asdict(settings), solvers=[dataclasses.asdict(s) for s in SCP_SOLVERS],
        blas=dict(limit=BLAS_THREADS, OPENBLAS_NUM_THREADS=os.environ.get("OPENBLAS_NUM_THREADS"), pools=pools),
        versions={d.metadata["Name"].lower(): d.version for d in metadata.distributions()
                  if d.metadata["Name"].lower() in ("numpy", "scipy", "cvxpy", "clarabel", "casadi")},
        ipopt_options=IPOPT_OPTIONS if have_casadi else None, capture_s=capture_s,
        model_build_s=model_build_s, ipopt_build_s=ipopt_build_s, total_s=total_s,
    )
    content = {"rows": rows, "growth": fits, "targets": targets, "meta": meta}
    write_json(Path(out) / "bench.json", content)
    print(f"\nbench: {len(rows)} rows in {total_s:.0f} s ({'quick' if settings.quick else 'full'}, "
          f"{settings.problems_per_row} problems per row), written to {Path(out) / 'bench.json'}")
    return content
