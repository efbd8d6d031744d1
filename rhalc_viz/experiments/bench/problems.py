"""The benchmark's problems: the arguments of `Controller.plan` calls recorded in closed-loop runs
(`capture_problems`), and their models at any data size N (`ModelCache`)."""

from __future__ import annotations

import dataclasses
import time
from typing import get_args

import numpy as np

from ...control import ControllerConfig, Plan
from ...control.config import Mode
from ...models.dynamics import Dataset, DynamicsModels
from ...models.gp import GPParams
from ...sim.config import SimConfig
from ...sim.scenarios import Scenario, make_scenario


def _initial_points(scenario: str) -> int:
    return sum(p.steps for p in make_scenario(scenario).phases if p.name == "initial")


MODES: tuple[str, ...] = tuple(sorted(get_args(Mode)))
"""The controller modes benchmarked, in the order of the rows."""
H_CAPTURE = 5
"""Horizon of the capture runs (the other horizons start from their plans, `Problem.warm_start`)."""
RUN_ROWS = SimConfig().max_data
"""Rows every capture run collects: the largest N, the `--max-data` bound (below 110 % of it no
row is pruned, so the run's rows stay in the order they were collected)."""
ONLINE_STEPS = RUN_ROWS - _initial_points("online-al")
"""Learning steps of the online-al capture run (the source of the rhalc and tracking problems)."""
OED_STEPS = RUN_ROWS - _initial_points("oed")
"""Learning steps of the oed capture run (the source of the oed problems)."""
RACING_STEPS = 60
"""Racing steps recorded after the learning phase of online-al (source of the tracking problems)."""


@dataclasses.dataclass(frozen=True, eq=False)
class PlanArgs:
    """What `Controller.plan` takes for a problem at some horizon, besides the state and models."""

    config: ControllerConfig
    kwargs: dict
    """track, s_hint and either `previous` (the captured plan) or `guess` (its warm start)."""


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """The arguments of one `Controller.plan` call of a capture run, and the models' state then."""

    source: str
    """Which run: 'online-al/seed0', 'oed/seed0', ..."""
    phase: str
    step: int
    state: np.ndarray
    """(x, y, theta, v)."""
    config: ControllerConfig
    track: object | None
    """The track (None in OED)."""
    s_hint: float | None
    previous: Plan | None
    """The plan of the step before (None at a phase start)."""
    n_data: int
    """Rows the run's models had at that moment."""
    params: dict[str, GPParams]
    """The hyperparameters of the run's models at that moment, by GP name."""
    data: Dataset | None = None
    """The whole dataset the run collected (see `data_rows`)."""

    def data_rows(self, n: int) -> slice:
        """The N rows of the run's dataset behind this problem's models: the N most recent before the
        step, or all so far and the next ones when the run had fewer than N. The GPs keep the run's
        hyperparameters of then, as the run's models are between two refits (refitting the first N
        rows instead gives models that know nothing of the later parts of the run: many problems
        become infeasible by a lot, which measures the penalty, not the solver)."""
        if len(self.data) < n:
            raise ValueError(f"{self.source} collected {len(self.data)} rows, fewer than N = {n}")
        end = min(len(self.data), max(self.n_data, n))
        return slice(end - n, end)

    def warm_start(self, horizon: int) -> np.ndarray | None:
        """The previous plan shifted by one step, truncated or padded (last input) to `horizon`."""
        prev = self.previous
        if prev is None or not np.all(np.isfinite(prev.inputs)):
            return None
        U = prev.shifted()
        return np.vstack([U[:horizon], np.repeat(U[-1:], max(0, horizon - len(U)), axis=0)])

    def plan_args(self, horizon: int) -> PlanArgs:
        """Config and keyword arguments of `Controller.plan` for this problem at `horizon`."""
        kwargs = dict(track=self.track, s_hint=self.s_hint)
        if horizon == self.config.horizon:
            kwargs["previous"] = self.previous  # exactly what the run passed
        else:
            kwargs["guess"] = self.warm_start(horizon)
        return PlanArgs(dataclasses.replace(self.config, horizon=horizon), kwargs)


def capture_scenario(scenario: str, steps: int | None = None) -> Scenario:
    """The package's scenario with `steps` learning steps, its racing phases starting a fresh lap at
    the start line: online-al's 250 learning steps end near the end of upenn's lap, which would
    leave its racing phase ("the rest of the lap") no steps to record."""
    base = make_scenario(scenario, steps=steps)
    phases = tuple(dataclasses.replace(p, fresh_start=True) if p.name == "racing" else p for p in base.phases)
    return dataclasses.replace(base, phases=phases)


def capture_run(scenario: str, seed: int, *, steps: int | None = None, racing_steps: int = RACING_STEPS,
                progress=None) -> list[Problem]:
    """Run a scenario closed loop (native backend, H = 5, kappa = 0: the paper's formulation, which
    the IPOPT peer models) and record its controller calls, up to `racing_steps` steps of
    online-al's racing phase and to the end of oed's learning phase."""
    from ...sim.simulation import Simulation

    sim = Simulation(SimConfig(scenario=scenario, seed=seed, steps=steps, horizon=H_CAPTURE, kappa=0.0),
                     scenario=capture_scenario(scenario, steps))
    calls, plan = [], sim.controller.plan

    def recording_plan(state, models, config, **kwargs):
        calls.append(Problem(
            source=f"{scenario}/seed{seed}", phase=sim.phase.name, step=sim.step_index,
            state=np.array(state, dtype=float), config=config, track=kwargs.get("track"), s_hint=kwargs.get("s_hint"),
            previous=kwargs.get("previous"), n_data=models.n_data, params=models.params()))
        return plan(state, models, config, **kwargs)

    sim.controller.plan = recording_plan
    while not sim.done:
        phase = sim.phase.name
        if phase == "test" or (phase == "racing" and (scenario == "oed" or sim.phase_steps >= racing_steps)):
            break
        sim.step()
        if progress is not None:
            progress()
    return [dataclasses.replace(call, data=sim.data) for call in calls]


def sample_problems(calls: list[Problem], mode: str, count: int, rng: np.random.Generator) -> list[Problem]:
    """A seeded random subset (without replacement, in step order) of the calls in `mode`."""
    phase = "racing" if mode == "tracking" else "learning"
    eligible = [c for c in calls if c.phase == phase and c.config.mode == mode]
    if not eligible:
        raise RuntimeError(f"no controller calls in mode {mode!r} to sample from")
    return [eligible[i] for i in np.sort(rng.choice(len(eligible), size=min(count, len(eligible)), replace=False))]


def capture_problems(seeds, per_seed: int, *, progress=None,
                     racing_steps: int = RACING_STEPS) -> dict[str, list[Problem]]:
    """Problems of every mode, `per_seed` from each seed's runs: online-al on upenn with
    `ONLINE_STEPS` learning steps gives the rhalc problems (gamma 10) and the tracking ones (its
    racing steps, gamma 0); oed with `OED_STEPS` learning steps the oed ones (gamma 10)."""
    out: dict[str, list[Problem]] = {m: [] for m in MODES}
    for seed in seeds:
        rng = np.random.default_rng([20211, seed])
        calls = capture_run("online-al", seed, steps=ONLINE_STEPS, racing_steps=racing_steps, progress=progress)
        out["rhalc"] += sample_problems(calls, "rhalc", per_seed, rng)
        out["tracking"] += sample_problems(calls, "tracking", per_seed, rng)
        calls = capture_run("oed", seed, steps=OED_STEPS, progress=progress)
        out["oed"] += sample_problems(calls, "oed", per_seed, rng)
    return out


class ModelCache:
    """The models of a problem at data size N (`Problem.data_rows`), made once."""

    def __init__(self) -> None:
        self._models: dict[tuple[Problem, int], DynamicsModels] = {}
        self.seconds = 0.0
        """Time spent making models."""

    def get(self, problem: Problem, n: int) -> DynamicsModels:
        if (problem, n) not in self._models:
            t0 = time.perf_counter()
            data = problem.data.subset(problem.data_rows(n))
            self._models[problem, n] = DynamicsModels.with_params(data, problem.params)
            self.seconds += time.perf_counter() - t0
        return self._models[problem, n]
