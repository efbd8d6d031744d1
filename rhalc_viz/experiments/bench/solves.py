"""What the benchmark solves and in which order: the settings, the row groups (mode, H, N) and the
solves of each group, every solver on each problem back to back, the order rotating from problem to
problem so that load from other processes hits all of them alike."""

from __future__ import annotations

import dataclasses
import gc
import math

import numpy as np

from ...control import Controller
from .ipopt import IpoptPeer, time_ipopt
from .problems import H_CAPTURE, MODES, RACING_STEPS, RUN_ROWS, ModelCache, Problem
from .rows import Record, rows_for
from .scp import SCP_BACKENDS, SCPSolver, prepared_starts, solvers_for, time_scp

N_SIZES = (25, 50, 75, 150, RUN_ROWS)
"""Data sizes timed at H = `H_CAPTURE` (up to the `--max-data` bound)."""
H_SIZES = (5, 10, 20, 30)
"""Horizons timed at N = `N_FOR_H`."""
N_FOR_H = 75
_CONFIGS = tuple((H_CAPTURE, n) for n in N_SIZES) + tuple((h, N_FOR_H) for h in H_SIZES if h != H_CAPTURE)


@dataclasses.dataclass(frozen=True)
class BenchSettings:
    """How much to run; `bench(quick=True)` uses `BenchSettings.quick_settings()`."""

    seeds: tuple[int, ...] = (0, 1)
    """Seeds of the capture runs (one online-al and one oed run per seed)."""
    per_seed: int = 20
    """Problems sampled per mode from each seed's runs (problems per row = seeds x per_seed)."""
    configs: tuple[tuple[int, int], ...] = _CONFIGS
    """(H, N) combinations timed for every mode and SCP backend: H = 5 at every N, every H at N = 75."""
    ipopt_configs: tuple[tuple[int, int], ...] = _CONFIGS
    """(H, N) combinations that also get IPOPT rows."""
    max_problems: dict = dataclasses.field(default_factory=lambda: {20: 20, 30: 20})
    """Cap on the problems of a row by H (the numpy engine's step at H = 20-30 takes up to a second)."""
    ipopt_max_problems: dict = dataclasses.field(default_factory=lambda: {20: 4, 30: 1})
    """Cap on IPOPT problems by H (through CasADi's MX virtual machine an exact-Hessian IPOPT
    solve at H = 20 with the entropy terms takes 10-40 s, at H = 30 one to three minutes)."""
    racing_steps: int = RACING_STEPS
    """Racing steps recorded after online-al's learning phase (source of the tracking problems)."""
    quick: bool = False
    """Marks the quick settings in bench.json."""

    @classmethod
    def quick_settings(cls) -> "BenchSettings":
        return cls(seeds=(0,), per_seed=20,
                   ipopt_configs=tuple(c for c in _CONFIGS if c[0] <= 20 and c[1] < RUN_ROWS),
                   ipopt_max_problems={5: 5, 10: 2, 20: 1}, racing_steps=30, quick=True)

    @property
    def problems_per_row(self) -> int:
        return len(self.seeds) * self.per_seed


@dataclasses.dataclass(frozen=True, eq=False)
class RowGroup:
    """The problems of one (mode, H, N): one row per solver."""

    mode: str
    H: int
    N: int
    problems: list[Problem]
    with_ipopt: bool
    ipopt_cap: int | None
    """IPOPT solves at most this many of the problems (spread evenly; None = all)."""


@dataclasses.dataclass(frozen=True, eq=False)
class BenchRows:
    """The rows of every group (`stats.rows_for`) and the untimed build costs."""

    rows: list[dict]
    model_build_s: float
    """Conditioning the problems' models at every N."""
    ipopt_build_s: dict[str, float]
    """IPOPT build time by 'mode/H/N/rows'."""


def _spread(n: int, cap: int | None) -> list[int]:
    """Indices of `cap` of n items spread evenly (all when cap is None or >= n), so that a capped
    row still draws on every seed."""
    if cap is None or cap >= n:
        return list(range(n))
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, cap)})


def row_groups(problems: dict[str, list[Problem]], settings: BenchSettings, with_casadi: bool):
    """Every (mode, H, N) of `settings` with problems."""
    for mode in MODES:
        if not problems.get(mode):
            continue
        for H, N in settings.configs:
            allp = problems[mode]
            probs = [allp[i] for i in _spread(len(allp), settings.max_problems.get(H))]
            with_ipopt = with_casadi and (H, N) in settings.ipopt_configs
            yield RowGroup(mode, H, N, probs, with_ipopt, settings.ipopt_max_problems.get(H) if with_ipopt else None)


def solver_names(mode: str, with_ipopt: bool) -> list[str]:
    """The solvers of a row group, in the order of the table."""
    return [s.name for s in solvers_for(mode)] + (["ipopt"] if with_ipopt else [])


def ipopt_coverage(settings: BenchSettings, with_casadi: bool) -> list[str]:
    """Lines on where IPOPT runs: skipped (H, N), and the caps on its problems by H."""
    if not with_casadi:
        return ["IPOPT: skipped everywhere (casadi not installed)"]
    skipped = [c for c in settings.configs if c not in settings.ipopt_configs]
    caps = {h: c for h, c in settings.ipopt_max_problems.items() if any(H == h for H, _ in settings.ipopt_configs)}
    out = []
    if skipped:
        out.append("IPOPT: skipped at " + ", ".join(f"H={H} N={N}" for H, N in skipped))
    if caps:
        out.append("IPOPT: capped at " + ", ".join(f"{c} problem(s) per row at H={h}" for h, c in sorted(caps.items()))
                   + " (spread over the row's problems; its time ratios and gaps are over those)")
    return out


def count_solves(problems: dict[str, list[Problem]], settings: BenchSettings, with_casadi: bool) -> int:
    n = 0
    for group in row_groups(problems, settings, with_casadi):
        k = len(group.problems)
        n += k * len(solvers_for(group.mode))
        n += (k if group.ipopt_cap is None else min(group.ipopt_cap, k)) if group.with_ipopt else 0
    return n


def _solve_scp(solver: SCPSolver, ctrls: dict, i: int, problem: Problem, models, H: int) -> Record:
    t = time_scp(ctrls[solver.backend], problem, models, H, solver)
    plan = t.plan
    return Record(problem=i, where=f"{problem.source}/step{problem.step}", ms=t.wall_s * 1e3, cpu_ms=t.cpu_s * 1e3,
                  iterations=plan.iterations, status=plan.status, qp_ms=plan.time_qp * 1e3, gp_ms=plan.time_gp * 1e3,
                  other_ms=plan.time_other * 1e3, phi=plan.merit)  # phi with the rows of the plan's start


def _solve_ipopt(peer_for, car, i: int, problem: Problem, models, H: int) -> Record:
    where = f"{problem.source}/step{problem.step}"
    try:
        s = time_ipopt(peer_for, car, problem, models, H)
    except Exception as exc:  # an IPOPT failure is a result, not a crash of the bench
        return Record(problem=i, where=where, ms=math.nan, cpu_ms=math.nan, iterations=None,
                      status=f"error: {type(exc).__name__}: {exc}", success=False, phi=math.nan)
    return Record(problem=i, where=where, ms=s.wall_s * 1e3, cpu_ms=s.cpu_s * 1e3, iterations=s.iterations,
                  status=s.best.status, success=s.success, phi=s.merit)


def run_config(mode: str, H: int, N: int, problems: list[Problem], models_for, ctrls: dict, peer_for=None,
               ipopt_problems: int | None = None, progress=None) -> dict[str, list[Record]]:
    """Solve every problem with each SCP solver of the mode (and IPOPT when `peer_for` is given),
    interleaved, and return per-solver lists of per-problem records."""
    scp = {s.name: s for s in solvers_for(mode)}
    solvers = solver_names(mode, peer_for is not None)
    records: dict[str, list[Record]] = {s: [] for s in solvers}
    with_ipopt = set(_spread(len(problems), ipopt_problems))
    gc.collect()
    for i, problem in enumerate(problems):
        models = models_for(problem, N)
        order = solvers[i % len(solvers):] + solvers[: i % len(solvers)]
        for name in order:
            if name != "ipopt":
                records[name].append(_solve_scp(scp[name], ctrls, i, problem, models, H))
            elif i in with_ipopt:
                records[name].append(_solve_ipopt(peer_for, ctrls["native"].car, i, problem, models, H))
            else:
                continue
            if progress is not None:
                progress()
    return records


def bench_rows(problems: dict[str, list[Problem]], settings: BenchSettings, with_casadi: bool,
               progress=None) -> BenchRows:
    """Rows for every (mode, H, N) of `settings` over the captured `problems`; `progress` is a
    tqdm bar or None."""
    cache = ModelCache()
    ctrls = {b: Controller(b) for b in SCP_BACKENDS}
    peers: dict[tuple, IpoptPeer] = {}

    def peer_for(mode, H, N, n_pen):
        key = (mode, H, N, n_pen)
        if key not in peers:
            peers[key] = IpoptPeer(mode, H, N, n_pen)
        return peers[key]

    rows: list[dict] = []
    warm: set = set()
    for group in row_groups(problems, settings, with_casadi):
        if progress is not None:
            progress.set_postfix_str(f"{group.mode} H={group.H} N={group.N}")
        build_s = _warm_up(group, cache, ctrls, warm, peer_for)
        records = run_config(group.mode, group.H, group.N, group.problems, cache.get, ctrls,
                             peer_for if group.with_ipopt else None, ipopt_problems=group.ipopt_cap,
                             progress=None if progress is None else progress.update)
        rows += rows_for(group.mode, group.H, group.N, records, build_s)
    return BenchRows(rows, cache.seconds, {"/".join(map(str, k)): v.build_seconds for k, v in peers.items()})


def _warm_up(group: RowGroup, cache: ModelCache, ctrls: dict, warm: set, peer_for) -> float | None:
    """Untimed: the models, the QP set-up once per shape (cvxpy canonicalises the problem on its
    first solve) and the IPOPT build; returns the IPOPT build time of the group's shape."""
    for p in group.problems:
        cache.get(p, group.N)
    first = group.problems[0]
    models = cache.get(first, group.N)
    if (group.mode, group.H) not in warm:
        warm.add((group.mode, group.H))
        for solver in solvers_for(group.mode):  # each QP shape (curvature rows, tightening) once
            time_scp(ctrls[solver.backend], first, models, group.H, solver)
    if not group.with_ipopt:
        return None
    prep = prepared_starts(ctrls["native"].car, first, models, group.H)
    # built here, outside the timed solves (a first solve is no slower)
    return peer_for(group.mode, group.H, group.N, prep.starts[0].rows.e.size).build_seconds
