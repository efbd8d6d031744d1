"""The SCP side of the benchmark: the SCP solvers compared (a backend and a change of the captured
config each), one timed `Controller.plan` call, the starts its SCP loop runs from
(`Controller.starts`), and its merit phi at any inputs (`Controller.rollout`)."""

from __future__ import annotations

import dataclasses
import math
import time
from typing import get_args

import numpy as np

from ...control import DEFAULT_KAPPA
from ...control.config import Backend
from ...control.controller import Controller, ControllerConfig, Plan, Start, StepProblem
from ...control.curvature import Curvature
from ...control.engine import Engine
from ...models.dynamics import DynamicsModels
from .problems import Problem

SCP_BACKENDS: tuple[str, ...] = get_args(Backend)
"""The controller's QP backends, each timed on every problem."""
KAPPA_SOLVER = "native-kappa"
"""The native backend with the default uncertainty margins (track modes only)."""


@dataclasses.dataclass(frozen=True)
class SCPSolver:
    """One SCP row of the benchmark: a QP backend and what it changes in the captured config."""

    name: str
    backend: Backend
    curvature: Curvature | None = None
    """`SCPParams.curvature` instead of the config's default (None = keep it)."""
    max_iterations: int | None = None
    """Real-time mode: `ControllerConfig.max_iterations` (None = until converged)."""
    kappa: float | None = None
    """Uncertainty margins instead of the capture's kappa = 0 (None = keep it)."""
    second_order: bool | None = None
    """`SCPParams.second_order` instead of the config's default (None = keep it)."""
    engine: Engine | None = None
    """`ControllerConfig.engine` instead of the default, compiled (None = keep it)."""
    track_only: bool = False
    """Only on the track modes (rhalc, tracking)."""

    def config(self, config: ControllerConfig) -> ControllerConfig:
        """The captured config with this solver's changes."""
        changes, scp = {}, {}
        if self.curvature is not None:
            scp["curvature"] = self.curvature
        if self.second_order is not None:
            scp["second_order"] = self.second_order
        if scp:
            changes["scp"] = dataclasses.replace(config.scp, **scp)
        if self.max_iterations is not None:
            changes["max_iterations"] = self.max_iterations
        if self.kappa is not None:
            changes["kappa"] = self.kappa
        if self.engine is not None:
            changes["engine"] = self.engine
        return dataclasses.replace(config, **changes) if changes else config


SCP_SOLVERS: tuple[SCPSolver, ...] = (
    SCPSolver("native", "dense"),
    SCPSolver("native-numpy", "dense", engine="numpy"),
    SCPSolver("native-linear", "dense", curvature="none"),
    SCPSolver("native-rt1", "dense", max_iterations=1),
    SCPSolver("native-rt3", "dense", max_iterations=3),
    SCPSolver("native-soc", "dense", second_order=True, track_only=True),
    SCPSolver("clarabel", "native"),
    SCPSolver("cvxpy", "cvxpy"),
    *((SCPSolver(KAPPA_SOLVER, "dense", kappa=DEFAULT_KAPPA, track_only=True),) if DEFAULT_KAPPA > 0 else ()),
)
"""Every SCP row, in the order of the table: native, the controller's default (the compiled engine,
the dense QP backend, the config's curvature, until converged), native-numpy (the numpy reference
engine), native-linear (curvature none: the paper's linear model of the information term),
native-rt1 / -rt3 (real-time mode, at most 1 / 3 iterations from one start), native-soc (the
second-order correction; track modes only), the other QP backends (clarabel: the native backend,
Clarabel through its own API; cvxpy), and native-kappa (the default margins; track modes only)."""
SOLVER_NAMES: tuple[str, ...] = tuple(s.name for s in SCP_SOLVERS) + ("ipopt",)
"""Every solver name of the rows, IPOPT last."""


def solvers_for(mode: str) -> tuple[SCPSolver, ...]:
    """The SCP solvers timed in `mode`."""
    return tuple(s for s in SCP_SOLVERS if mode != "oed" or not s.track_only)


@dataclasses.dataclass(frozen=True, eq=False)
class PreparedStarts:
    """The config, the step's problem and the starts `Controller.plan` runs its SCP loop from."""

    config: ControllerConfig
    problem: StepProblem
    starts: tuple[Start, ...]


@dataclasses.dataclass(frozen=True, eq=False)
class TimedPlan:
    """One timed `Controller.plan` call."""

    plan: Plan
    wall_s: float
    """Wall time (perf_counter)."""
    cpu_s: float
    """CPU time of this process (process_time)."""


def prepared_starts(car, problem: Problem, models: DynamicsModels, horizon: int) -> PreparedStarts:
    """The config, the step's problem and the starts `Controller.plan` would run its SCP loop from."""
    ctrl = Controller(car=car)
    args = problem.plan_args(horizon)
    kwargs = dict(args.kwargs)
    step = ctrl.problem(problem.state, models, args.config, kwargs.pop("track"), kwargs.pop("s_hint"))
    return PreparedStarts(args.config, step, ctrl.starts(step, **kwargs))


def merit_at(ctrl: Controller, U, prep: PreparedStarts, start: Start) -> float:
    """The controller's penalised nonconvex objective phi at inputs U, with the rows of `start`."""
    try:
        return float(ctrl.rollout(prep.problem, np.asarray(U, dtype=float), start.rows).merit)
    except Exception:
        return math.nan


def time_scp(ctrl: Controller, problem: Problem, models: DynamicsModels, horizon: int,
             solver: SCPSolver | None = None) -> TimedPlan:
    """One `Controller.plan` call on the problem (with `solver`'s changes to the captured config)."""
    args = problem.plan_args(horizon)
    config = args.config if solver is None else solver.config(args.config)
    c0, t0 = time.process_time(), time.perf_counter()
    plan = ctrl.plan(problem.state, models, config, **args.kwargs)
    return TimedPlan(plan, time.perf_counter() - t0, time.process_time() - c0)
