"""`app.py bench`: capture the problems, solve them, print the table and the targets, write
`out/bench.json`."""

from __future__ import annotations

import dataclasses
import os
import platform
import sys
import time
from pathlib import Path

from ...files import write_json
from .ipopt import IPOPT_OPTIONS, casadi_available
from .problems import OED_STEPS, ONLINE_STEPS, RUN_ROWS, Problem, capture_problems
from .report import evaluate_targets, format_growth, format_table, summarize
from .rows import growth_fits
from .scp import SCP_SOLVERS
from .solves import (
    H_CAPTURE,
    N_FOR_H,
    BenchRows,
    BenchSettings,
    bench_rows,
    count_solves,
    ipopt_coverage,
)

BLAS_THREADS = 1
"""BLAS threads per library during the benchmark (`rhalc_viz.threads.limit_blas_threads`)."""
_DESCRIPTIONS = dict(
    data_sizes="the run's models at the captured step (its hyperparameters) conditioned on N rows of the "
               "run's data: the N most recent before the step, or all so far plus the next ones if fewer",
    warm_start="the captured previous plan shifted by one step (truncated / padded with its last input for "
               "H != 5); the controller's own start when the run had none; IPOPT runs from the same starts "
               "as the SCP (read off Controller.plan with a probe SCP loop), with the same penalised rows",
    objective_gap="(SCP merit - IPOPT merit) / max(1, |IPOPT merit|), both the controller's merit phi "
                  "(Controller.rollout) with the rows of the start each came from, over the problems IPOPT "
                  "solved; negative = the SCP found the better point. Each SCP row has its own; the ipopt row "
                  "has the native default's",
    timing="wall time per Controller.plan call (perf_counter); IPOPT: choosing the start, reference and rows "
           "with the controller's helpers + the solve; solvers interleaved per problem, order rotating",
    growth="per mode and solver, the least-squares slope of log(median wall ms) on log N over the rows at "
           f"H = {H_CAPTURE} (time ~ N^a) and on log H over the rows at N = {N_FOR_H} (time ~ H^b)",
)
"""How the numbers of bench.json were made (written into its meta)."""


@dataclasses.dataclass(frozen=True)
class BlasNote:
    """The BLAS threading in force: a line to print and the details for bench.json."""

    text: str
    info: dict


def limit_and_describe_blas(n: int = BLAS_THREADS) -> BlasNote:
    """Limit every loaded BLAS to n threads and say what threadpoolctl reports afterwards."""
    from threadpoolctl import threadpool_info

    from ...threads import limit_blas_threads

    limit_blas_threads(n)
    env = os.environ.get("OPENBLAS_NUM_THREADS")
    pools = [dict(api=p.get("internal_api"), threads=p.get("num_threads")) for p in threadpool_info()
             if p.get("user_api") == "blas"]
    text = (f"BLAS limited to {n} thread(s) per library by rhalc_viz.threads.limit_blas_threads; pools: "
            + (", ".join(f"{p['api']} {p['threads']} thread(s)" for p in pools) or "none loaded")
            + ("; OPENBLAS_NUM_THREADS unset" if env is None else f"; OPENBLAS_NUM_THREADS={env}"))
    return BlasNote(text, {"limit": n, "OPENBLAS_NUM_THREADS": env, "threadpools": pools})


def _cores() -> int | None:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def _load() -> list[float] | None:
    return list(os.getloadavg()) if hasattr(os, "getloadavg") else None


def _versions() -> dict:
    out = {}
    for name in ("numpy", "scipy", "cvxpy", "clarabel", "casadi"):
        try:
            mod = __import__(name)
            out[name] = getattr(mod, "__version__", "?")
        except ImportError:
            out[name] = None
    return out


def _print_setup(settings: BenchSettings, note: BlasNote, have_casadi: bool, load_start) -> None:
    print("bench: SCP solvers " + ", ".join(s.name for s in SCP_SOLVERS) + "; native = the controller's defaults "
          "(curvature hessian, until converged), native-linear = curvature none, native-rtK = max_iterations K, "
          "native-soc = second_order")
    print(f"bench: {note.text}")
    if not have_casadi:
        print("bench: casadi is not installed (optional extra `bench`: pip install 'rhalc_viz[bench]'); "
              "skipping the IPOPT rows")
    cores = _cores()
    print(f"bench: {cores} cores available, load average {load_start[0]:.1f} at the start" if load_start else
          f"bench: {cores} cores available")
    print(f"bench: {settings.problems_per_row} problems per row from seeds {list(settings.seeds)}; times are "
          "wall (perf_counter) and CPU (process_time) per step; solvers interleaved per problem")
    if settings.max_problems:
        print("bench: rows capped at " + ", ".join(f"{c} problems at H={h}" for h, c in sorted(settings.max_problems.items())))
    for line in ipopt_coverage(settings, have_casadi):
        print(f"bench: {line}")


def _print_results(rows: list[dict], fits) -> None:
    print()
    print(format_table(rows))
    print()
    print("growth exponents (least squares on log median wall ms):")
    print(format_growth(fits))
    print()
    for line in summarize(rows):
        print(line)
    load = _load()
    if load:
        print(f"bench: load average {load[0]:.1f} at the end on {_cores()} cores "
              "(other jobs inflate wall times; compare rows of one run, or the CPU column)")


def _capture(settings: BenchSettings) -> dict[str, list[Problem]]:
    from tqdm import tqdm

    steps_per_seed = (RUN_ROWS + settings.racing_steps) + RUN_ROWS
    with tqdm(total=steps_per_seed * len(settings.seeds), desc="capture runs", unit="step", file=sys.stderr,
              leave=False) as bar:
        return capture_problems(settings.seeds, settings.per_seed, progress=bar.update,
                                racing_steps=settings.racing_steps)


def _solve(problems: dict[str, list[Problem]], settings: BenchSettings, have_casadi: bool) -> BenchRows:
    from tqdm import tqdm

    with tqdm(total=count_solves(problems, settings, have_casadi), desc="bench solves", unit="solve",
              file=sys.stderr) as bar:
        return bench_rows(problems, settings, have_casadi, progress=bar)


def _meta(settings: BenchSettings, note: BlasNote, have_casadi: bool, problems, result: BenchRows,
          load_start, capture_s: float, total_s: float) -> dict:
    return dict(
        blas=note.info,
        blas_note=note.text,
        machine=dict(cpu_count=os.cpu_count(), cpus_available=_cores() if hasattr(os, "sched_getaffinity") else None,
                     platform=platform.platform(), python=platform.python_version(),
                     load_average_start=load_start, load_average_end=_load()),
        versions=_versions(),
        quick=bool(settings.quick),
        seeds=list(settings.seeds),
        problems_per_row=settings.problems_per_row,
        max_problems_by_H={str(k): v for k, v in settings.max_problems.items()},
        ipopt_max_problems={str(k): v for k, v in settings.ipopt_max_problems.items()},
        configs=[list(c) for c in settings.configs],
        ipopt_configs=[list(c) for c in settings.ipopt_configs] if have_casadi else [],
        ipopt_coverage=ipopt_coverage(settings, have_casadi),
        solvers=[dataclasses.asdict(s) for s in SCP_SOLVERS],
        casadi=have_casadi,
        ipopt_options=IPOPT_OPTIONS if have_casadi else None,
        sources={
            "rhalc": f"online-al on upenn, learning phase of {ONLINE_STEPS} steps (gamma 10), H = 5, native backend",
            "tracking": f"online-al on upenn, first {settings.racing_steps} racing steps after learning (gamma 0), "
                        "on a fresh lap from the start line",
            "oed": f"oed, {OED_STEPS} learning steps in the 8 m x 8 m free area (gamma 10)",
        },
        problem_steps={m: [[p.source, p.step, p.n_data] for p in ps] for m, ps in problems.items()},
        **_DESCRIPTIONS,
        capture_s=capture_s,
        model_build_s=result.model_build_s,
        ipopt_build_s=result.ipopt_build_s,
        total_s=total_s,
    )


def bench(out: Path, quick: bool = False, settings: BenchSettings | None = None) -> dict:
    """Run the benchmark, print the table and the targets, write `out/bench.json`; returns its content."""
    t_start = time.perf_counter()
    note = limit_and_describe_blas()
    out = Path(out)
    settings = settings or (BenchSettings.quick_settings() if quick else BenchSettings())
    have_casadi = casadi_available()
    load_start = _load()
    _print_setup(settings, note, have_casadi, load_start)
    t0 = time.perf_counter()
    problems = _capture(settings)
    capture_s = time.perf_counter() - t0
    result = _solve(problems, settings, have_casadi)
    total_s = time.perf_counter() - t_start
    fits = growth_fits(result.rows, H=H_CAPTURE, N=N_FOR_H)
    _print_results(result.rows, fits)
    meta = _meta(settings, note, have_casadi, problems, result, load_start, capture_s, time.perf_counter() - t_start)
    targets = [dict(target=r.target.label, backend=r.target.backend, key=r.target.key, limit=r.target.limit,
                    upper=r.target.upper, passed=r.passed, worst=r.worst, where=r.where, margin=r.margin, rows=r.rows,
                    missing_modes=list(r.missing_modes), worst_cpu_ms=r.cpu_ms)
               for r in evaluate_targets(result.rows)]
    content = {"rows": result.rows, "growth": [dataclasses.asdict(f) for f in fits], "targets": targets, "meta": meta}
    write_json(out / "bench.json", content)
    print(f"\nbench: {len(result.rows)} rows in {total_s:.0f} s ({'quick' if settings.quick else 'full'}, "
          f"{settings.problems_per_row} problems per row), written to {out / 'bench.json'}")
    return content
