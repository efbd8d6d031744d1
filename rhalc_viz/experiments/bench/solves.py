"""What the benchmark solves and how: the SCP solvers, the settings, the row groups (mode, H, N), the
timed solves (every solver on each problem back to back, the order rotating from problem to problem
so that load from other processes hits all alike) and their rows, one per (mode, solver, H, N)."""

from __future__ import annotations

import dataclasses
import gc
import math
import time
from typing import get_args

import numpy as np

from ...control import DEFAULT_KAPPA, Controller, ControllerConfig
from ...control.config import Backend
from ...control.controller import Start, StepProblem
from ...models.dynamics import DynamicsModels
from ..stats import percentile
from .ipopt import IpoptPeer
from .problems import H_CAPTURE, MODES, RACING_STEPS, RUN_ROWS, ModelCache, Problem

KAPPA_SOLVER = "native-kappa"
"""The native backend with the default uncertainty margins (track modes only)."""


@dataclasses.dataclass(frozen=True)
class SCPSolver:
    """One SCP row of the benchmark: a QP backend and its changes to the captured config."""

    name: str
    backend: Backend
    changes: dict = dataclasses.field(default_factory=dict)
    """`ControllerConfig` fields to replace (engine, max_iterations for real-time mode, kappa)."""
    scp: dict = dataclasses.field(default_factory=dict)
    """`SCPParams` fields to replace (curvature, second_order)."""
    track_only: bool = False
    """Only on the track modes (rhalc, tracking)."""

    def config(self, config: ControllerConfig) -> ControllerConfig:
        """The captured config with this solver's changes."""
        if self.scp:
            config = dataclasses.replace(config, scp=dataclasses.replace(config.scp, **self.scp))
        return dataclasses.replace(config, **self.changes) if self.changes else config


SCP_SOLVERS: tuple[SCPSolver, ...] = (
    SCPSolver("native", "dense"),
    SCPSolver("native-numpy", "dense", dict(engine="numpy")),
    SCPSolver("native-linear", "dense", scp=dict(curvature="none")),
    SCPSolver("native-rt1", "dense", dict(max_iterations=1)),
    SCPSolver("native-rt3", "dense", dict(max_iterations=3)),
    SCPSolver("native-soc", "dense", scp=dict(second_order=True), track_only=True),
    SCPSolver("clarabel", "native"),
    SCPSolver("cvxpy", "cvxpy"),
    SCPSolver(KAPPA_SOLVER, "dense", dict(kappa=DEFAULT_KAPPA), track_only=True),
)
"""Every SCP row, in the order of the table; native is the controller's default (compiled, dense QP)."""


def solvers_for(mode: str) -> tuple[SCPSolver, ...]:
    return tuple(s for s in SCP_SOLVERS if mode != "oed" or not s.track_only)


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
    """(H, N) timed for every mode and SCP solver: H = 5 at every N, every H at N = 75."""
    ipopt_configs: tuple[tuple[int, int], ...] = _CONFIGS
    """(H, N) that also get IPOPT rows."""
    max_problems: dict = dataclasses.field(default_factory=lambda: {20: 20, 30: 20})
    """Cap on the problems of a row by H (the numpy engine's step at H = 20-30 takes up to a second)."""
    ipopt_max_problems: dict = dataclasses.field(default_factory=lambda: {20: 4, 30: 1})
    """Cap on IPOPT problems by H (through CasADi's MX virtual machine an exact-Hessian IPOPT
    solve at H = 20 with the entropy terms takes 10-40 s, at H = 30 one to three minutes)."""
    racing_steps: int = RACING_STEPS
    """Racing steps recorded after online-al's learning phase (source of the tracking problems)."""
    quick: bool = False

    @classmethod
    def quick_settings(cls) -> "BenchSettings":
        return cls(seeds=(0,), per_seed=20,
                   ipopt_configs=tuple(c for c in _CONFIGS if c[0] <= 20 and c[1] < RUN_ROWS),
                   ipopt_max_problems={5: 5, 10: 2, 20: 1}, racing_steps=30, quick=True)

    @property
    def problems_per_row(self) -> int:
        return len(self.seeds) * self.per_seed


def _spread(n: int, cap: int | None) -> list[int]:
    """Indices of `cap` of n items spread evenly (all when cap is None or >= n), so that a capped
    row still draws on every seed."""
    if cap is None or cap >= n:
        return list(range(n))
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, cap)})


@dataclasses.dataclass(frozen=True, eq=False)
class RowGroup:
    """The problems of one (mode, H, N): one row per solver."""

    mode: str
    H: int
    N: int
    problems: list[Problem]
    ipopt: list[int] | None
    """Indices of the problems IPOPT solves (None: no IPOPT row)."""

    @property
    def solvers(self) -> list[str]:
        """The solvers of its rows, in the order of the table."""
        return [s.name for s in solvers_for(self.mode)] + (["ipopt"] if self.ipopt is not None else [])

    @property
    def solves(self) -> int:
        return len(self.problems) * len(solvers_for(self.mode)) + len(self.ipopt or ())


def row_groups(problems: dict[str, list[Problem]], settings: BenchSettings, with_casadi: bool) -> list[RowGroup]:
    """Every (mode, H, N) of `settings` with problems, the rows capped (`settings.max_problems`)."""
    groups = []
    for mode in (m for m in MODES if problems.get(m)):
        for H, N in settings.configs:
            probs = [problems[mode][i] for i in _spread(len(problems[mode]), settings.max_problems.get(H))]
            ipopt = (_spread(len(probs), settings.ipopt_max_problems.get(H))
                     if with_casadi and (H, N) in settings.ipopt_configs else None)
            groups.append(RowGroup(mode, H, N, probs, ipopt))
    return groups


@dataclasses.dataclass(frozen=True)
class Record:
    """One solve of one problem by one solver."""

    problem: Problem
    ms: float
    """Wall time (NaN when the solver raised)."""
    cpu_ms: float
    iterations: int | None
    status: str
    phi: float
    """The controller's merit phi at the solver's inputs, with the rows of its start (NaN if none)."""
    success: bool = True
    qp_ms: float | None = None
    """SCP only: time in the QP solver."""
    gp_ms: float | None = None
    """SCP only: time in the GP queries (linearisations and curvature)."""
    other_ms: float | None = None
    """SCP only: the rest of the step (`Plan.time_other`: building the QP data, glue)."""


def time_scp(ctrl: Controller, problem: Problem, models: DynamicsModels, H: int, solver: SCPSolver) -> Record:
    """One timed `Controller.plan` call on the problem, with `solver`'s changes to the captured config."""
    args = problem.plan_args(H)
    c0, t0 = time.process_time(), time.perf_counter()
    plan = ctrl.plan(problem.state, models, solver.config(args.config), **args.kwargs)
    return Record(problem, ms=(time.perf_counter() - t0) * 1e3, cpu_ms=(time.process_time() - c0) * 1e3,
                  iterations=plan.iterations, status=plan.status, phi=plan.merit,  # phi with its start's rows
                  qp_ms=plan.time_qp * 1e3, gp_ms=plan.time_gp * 1e3, other_ms=plan.time_other * 1e3)


def prepared_starts(ctrl: Controller, problem: Problem, models: DynamicsModels,
                    horizon: int) -> tuple[StepProblem, tuple[Start, ...]]:
    """The step's problem and the starts `Controller.plan` would run its SCP loop from."""
    args = problem.plan_args(horizon)
    kwargs = dict(args.kwargs)
    step = ctrl.problem(problem.state, models, args.config, kwargs.pop("track"), kwargs.pop("s_hint"))
    return step, ctrl.starts(step, **kwargs)


def merit_at(ctrl: Controller, step: StepProblem, U, start: Start) -> float:
    """The controller's penalised nonconvex objective phi at inputs U, with the rows of `start`."""
    try:
        return float(ctrl.rollout(step, np.asarray(U, dtype=float), start.rows).merit)
    except Exception:
        return math.nan


def time_ipopt(peer_for, car, problem: Problem, models: DynamicsModels, horizon: int) -> Record:
    """IPOPT on the problem the SCP solves: from each start `Controller.plan` would run its SCP
    from, with that start's rows, keeping the lowest merit (as `plan` does). The timed part is what
    `plan` does too: choosing the starts, reference and rows, then the solves.
    `peer_for(mode, H, N, n_pen)` gives the built `IpoptPeer` of that shape."""
    c0, t0 = time.process_time(), time.perf_counter()
    try:
        ctrl = Controller(car=car)
        step, starts = prepared_starts(ctrl, problem, models, horizon)
        best = status = None
        iterations, success = 0, True
        for start in starts:
            result = peer_for(step.config.mode, horizon, models.n_data, start.rows.e.size).solve(step, start, car)
            merit = merit_at(ctrl, step, result.inputs, start)
            iterations += result.iterations
            success &= result.success
            if best is None or merit < best:
                best, status = merit, result.status
    except Exception as exc:  # an IPOPT failure is a result, not a crash of the bench
        error = f"error: {type(exc).__name__}: {exc}"
        return Record(problem, ms=math.nan, cpu_ms=math.nan, iterations=None, status=error, phi=math.nan, success=False)
    return Record(problem, ms=(time.perf_counter() - t0) * 1e3, cpu_ms=(time.process_time() - c0) * 1e3,
                  iterations=iterations, status=status, phi=best, success=success)


ROW_KEYS = ("mode", "backend", "H", "N", "problems", "step_ms_median", "step_ms_p90", "step_cpu_ms_median",
            "iterations_median", "qp_ms_median", "gp_ms_median", "other_ms_median", "kernel_ms_median",
            "objective_gap_median")
"""Keys every row has (ipopt rows and the other SCP rows add a few more; see `rows_for`)."""
GAP_TIE = 1e-4
"""A relative objective gap within this counts as a tie (neither solver better)."""


def _median(x) -> float | None:
    return percentile(x, 50)


def _ratio(a: float | None, b: float | None) -> float | None:
    return a / b if a and b else None


def _gaps(recs: list[Record], ref: dict[Problem, float]) -> list[float]:
    """(phi - ref phi) / max(1, |ref phi|) of each record, where both are finite; with IPOPT's phi as
    the reference, the objective gap (negative = the SCP is better)."""
    return [(r.phi - ref[r.problem]) / max(1.0, abs(ref[r.problem])) for r in recs
            if np.isfinite(r.phi) and np.isfinite(ref.get(r.problem, math.nan))]


def rows_for(mode: str, H: int, N: int, records: dict[str, list[Record]], build_s: float | None) -> list[dict]:
    """One row per solver: medians (kernel_ms: the GP kernels and the QP solves of a step together,
    what the step costs before any Python around them), the 90th percentile of the wall time, statuses and
    the per-problem records; the other rows' time ratios and merit (`_gaps`) to the native default's;
    each SCP row's objective gap to IPOPT. The ipopt row carries the native default's gap, with its
    spread, counts and IPOPT's build time."""
    native = records.get("native", [])
    native_phi = {r.problem: r.phi for r in native}
    ipopt_phi = {r.problem: r.phi for r in records.get("ipopt", [])}
    native_ms, native_cpu = _median([r.ms for r in native]), _median([r.cpu_ms for r in native])
    rows = []
    for name, recs in records.items():
        row = dict(
            mode=mode, backend=name, H=H, N=N, problems=len(recs), step_ms_median=_median([r.ms for r in recs]),
            step_ms_p90=percentile([r.ms for r in recs], 90), step_cpu_ms_median=_median([r.cpu_ms for r in recs]),
            iterations_median=_median([r.iterations for r in recs]), qp_ms_median=_median([r.qp_ms for r in recs]),
            gp_ms_median=_median([r.gp_ms for r in recs]), other_ms_median=_median([r.other_ms for r in recs]),
            kernel_ms_median=_median([r.gp_ms + r.qp_ms for r in recs if r.gp_ms is not None]),
            objective_gap_median=None, merit_median=_median([r.phi for r in recs]),
            statuses={s: sum(r.status == s for r in recs) for s in sorted({r.status for r in recs})},
            per_problem=[dict(problem=f"{r.problem.source}/step{r.problem.step}", ms=r.ms, cpu_ms=r.cpu_ms,
                              iterations=r.iterations, status=r.status, merit=r.phi) for r in recs],
        )
        if name != "native":
            row["time_ratio_vs_native"] = _ratio(row["step_ms_median"], native_ms)
            row["cpu_ratio_vs_native"] = _ratio(row["step_cpu_ms_median"], native_cpu)
        if name == KAPPA_SOLVER:
            row["kappa"] = DEFAULT_KAPPA
        if name not in ("native", "ipopt"):
            row["merit_vs_native_median"] = _median(_gaps(recs, native_phi))
        if name == "cvxpy":
            row["merit_vs_native_max"] = max(map(abs, _gaps(recs, native_phi)), default=None)
        if name != "ipopt" and ipopt_phi:
            row["objective_gap_median"] = _median(_gaps(recs, ipopt_phi))
        if name == "ipopt":
            gaps = _gaps(native, ipopt_phi)
            row.update(objective_gap_median=_median(gaps), objective_gap_min=min(gaps, default=None),
                       objective_gap_max=max(gaps, default=None), ipopt_better=sum(g > GAP_TIE for g in gaps),
                       scp_better=sum(g < -GAP_TIE for g in gaps), compared=len(gaps),
                       failures=sum(not r.success for r in recs), build_s=build_s)
        rows.append(row)
    return rows


def bench_rows(problems: dict[str, list[Problem]], settings: BenchSettings, with_casadi: bool,
               progress=None) -> tuple[list[dict], float, dict[str, float]]:
    """Rows (`rows_for`) for every (mode, H, N) of `settings` over the captured `problems`, and the
    untimed build costs: seconds conditioning the problems' models at every N, IPOPT build seconds
    by 'mode/H/N/rows'. `progress` is a tqdm bar or None."""
    cache = ModelCache()
    ctrls = {b: Controller(b) for b in get_args(Backend)}
    car = ctrls["native"].car
    peers: dict[tuple, IpoptPeer] = {}

    def peer_for(*shape) -> IpoptPeer:
        if shape not in peers:
            peers[shape] = IpoptPeer(*shape)
        return peers[shape]

    rows, warm = [], set()
    for group in row_groups(problems, settings, with_casadi):
        mode, H, N, first = group.mode, group.H, group.N, group.problems[0]
        if progress is not None:
            progress.set_postfix_str(f"{mode} H={H} N={N}")
        # untimed: the models, each QP shape once (cvxpy canonicalises on its first solve), the IPOPT build
        for p in group.problems:
            cache.get(p, N)
        if (mode, H) not in warm:
            warm.add((mode, H))
            for solver in solvers_for(mode):
                time_scp(ctrls[solver.backend], first, cache.get(first, N), H, solver)
        build_s = None
        if group.ipopt is not None:
            _, starts = prepared_starts(Controller(car=car), first, cache.get(first, N), H)
            build_s = peer_for(mode, H, N, starts[0].rows.e.size).build_seconds
        scp = {s.name: s for s in solvers_for(mode)}
        records: dict[str, list[Record]] = {s: [] for s in group.solvers}
        gc.collect()
        for i, problem in enumerate(group.problems):
            models, k = cache.get(problem, N), i % len(group.solvers)
            for name in group.solvers[k:] + group.solvers[:k]:
                if name != "ipopt":
                    records[name].append(time_scp(ctrls[scp[name].backend], problem, models, H, scp[name]))
                elif i in group.ipopt:
                    records[name].append(time_ipopt(peer_for, car, problem, models, H))
                else:
                    continue
                if progress is not None:
                    progress.update()
        rows += rows_for(mode, H, N, records, build_s)
    return rows, cache.seconds, {"/".join(map(str, k)): v.build_seconds for k, v in peers.items()}
