"""The SCP side of the benchmark: one timed `Controller.plan` call, the starts its SCP loop runs
from (read off `plan` itself with a probe in place of the loop), and its merit phi at any inputs."""

from __future__ import annotations

import dataclasses
import math
import time
from typing import get_args

import numpy as np

from ...control.config import Backend
from ...control.controller import Controller, ControllerConfig, Plan, SCPResult
from ...control.margins import PenalisedRows
from ...models.dynamics import DynamicsModels
from .problems import Problem

SCP_BACKENDS: tuple[str, ...] = get_args(Backend)
"""The controller's QP backends, each timed on every problem."""
KAPPA_SOLVER = "native-kappa"
"""The native backend with the default uncertainty margins (track modes only)."""


@dataclasses.dataclass(frozen=True, eq=False)
class Start:
    """One start of the controller's SCP loop, as `Controller.plan` prepared it for this step."""

    rollout: object
    """The start's GP-mean rollout (the controller's `_Eval`: inputs `U`, `violation`, `merit`)."""
    reference: np.ndarray | None
    """The tracking reference (None in OED)."""
    constraints: PenalisedRows
    """The penalised rows fixed for the step: speed bounds and track half-planes, or the OED box."""


@dataclasses.dataclass(frozen=True, eq=False)
class PreparedStarts:
    """The config and the starts `Controller.plan` runs its SCP loop from on a problem."""

    config: ControllerConfig
    starts: tuple[Start, ...]


@dataclasses.dataclass(frozen=True, eq=False)
class TimedPlan:
    """One timed `Controller.plan` call."""

    plan: Plan
    wall_s: float
    """Wall time (perf_counter)."""
    cpu_s: float
    """CPU time of this process (process_time)."""


class _StartProbe(Controller):
    """A controller whose SCP loop only records where it would start: `plan` then yields the
    starts it would run Algorithm 1 from (the rollout, the reference and the penalised rows
    fixed for the step), whatever its start policy (`second_start`) decides."""

    def __init__(self, car) -> None:
        super().__init__("native", car)
        self.seen: list[Start] = []

    def _scp(self, ev, state, models, config, reference, constraints, timer, *args, **kwargs):
        self.seen.append(Start(ev, reference, constraints))
        return SCPResult(ev, 0, 0, 0, config.scp.rho0, "converged", (ev.merit,))


def prepared_starts(car, problem: Problem, models: DynamicsModels, horizon: int) -> PreparedStarts:
    """The config and the starts `Controller.plan` would run its SCP loop from on this problem."""
    probe = _StartProbe(car)
    args = problem.plan_args(horizon)
    plan = probe.plan(problem.state, models, args.config, **args.kwargs)
    if not probe.seen:
        raise RuntimeError(f"the controller did not reach its SCP loop ({plan.reason})")
    return PreparedStarts(args.config, tuple(probe.seen))


def merit_at(ctrl: Controller, U, problem: Problem, models: DynamicsModels, config: ControllerConfig,
             start: Start) -> float:
    """The controller's penalised nonconvex objective phi at inputs U, with the rows of `start`."""
    timer = {"gp": 0.0, "qp": 0.0}
    try:
        ev = ctrl._evaluate(np.asarray(U, dtype=float), problem.state, models, config, start.reference,
                            start.constraints, timer)
    except Exception:
        return math.nan
    return float(ev.merit)


def time_scp(ctrl: Controller, problem: Problem, models: DynamicsModels, horizon: int,
             kappa: float | None = None) -> TimedPlan:
    """One `Controller.plan` call on the problem (with `kappa` instead of the captured one)."""
    args = problem.plan_args(horizon)
    config = args.config if kappa is None else dataclasses.replace(args.config, kappa=kappa)
    c0, t0 = time.process_time(), time.perf_counter()
    plan = ctrl.plan(problem.state, models, config, **args.kwargs)
    return TimedPlan(plan, time.perf_counter() - t0, time.process_time() - c0)
