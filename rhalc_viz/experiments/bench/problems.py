"""The benchmark's problems: the arguments of `Controller.plan` calls recorded in closed-loop runs.

`online-al` on upenn with `ONLINE_STEPS` learning steps gives the RHALC problems (learning phase,
gamma 10) and the tracking problems (the first racing steps after learning, gamma 0, on a fresh
lap); `oed` with `OED_STEPS` learning steps gives the OED problems (area box, gamma 10). Both runs
collect `RUN_ROWS` = 300 rows, the `--max-data` bound. A seeded random subset of the calls is benchmarked, and a
problem's models at data size N are made by `ModelCache` (see `Problem.data_rows`).
"""

from __future__ import annotations

import dataclasses
import time
from typing import get_args

import numpy as np

from ...control import Controller, ControllerConfig, Plan
from ...control.config import Mode
from ...models.dynamics import Dataset, DynamicsModels
from ...models.gp import GPParams
from ...sim.config import SimConfig
from ...sim.scenarios import Scenario, make_scenario


def _initial_points(scenario: str) -> int:
    """Rows a scenario collects before its learning phase."""
    return sum(p.steps for p in make_scenario(scenario).phases if p.name == "initial")

MODES: tuple[str, ...] = tuple(sorted(get_args(Mode)))
"""The controller modes benchmarked, in the order of the rows."""
H_CAPTURE = 5
"""Horizon of the capture runs (the other horizons start from their plans, `Problem.warm_start`)."""
RUN_ROWS = SimConfig().max_data
"""Rows every capture run collects: the largest N, the `--max-data` bound (below 110 % of it no
row is pruned, so the run's rows stay in the order they were collected)."""
ONLINE_STEPS = RUN_ROWS - _initial_points("online-al")
"""Learning steps of the online-al capture run (after its initial points; the scenario's default is 100)."""
OED_STEPS = RUN_ROWS - _initial_points("oed")
"""Learning steps of the oed capture run (after its initial points; the scenario's default is 50)."""
RACING_STEPS = 60
"""Racing steps recorded after the learning phase of online-al (source of the tracking problems)."""


@dataclasses.dataclass(frozen=True, eq=False)
class PlanCall:
    """The arguments of one `Controller.plan` call, and the models' state at that moment."""

    phase: str
    """The run's phase: 'learning', 'racing', ..."""
    step: int
    """The run's step index."""
    state: np.ndarray
    """(x, y, theta, v)."""
    config: ControllerConfig
    track: object | None
    """The track (None in OED)."""
    s_hint: float | None
    """Arc length near the car, for the projection on the track."""
    previous: Plan | None
    """The plan of the step before (None at a phase start)."""
    n_data: int
    """Rows the run's models had at that moment."""
    params: dict[str, GPParams]
    """The hyperparameters of the run's models at that moment, by GP name."""


@dataclasses.dataclass(frozen=True, eq=False)
class PlanArgs:
    """What `Controller.plan` takes for a problem at some horizon, besides the state and models."""

    config: ControllerConfig
    kwargs: dict
    """track, s_hint and either `previous` (the captured plan) or `guess` (its warm start)."""


@dataclasses.dataclass(frozen=True, eq=False)
class Problem(PlanCall):
    """A recorded `Controller.plan` call picked for the benchmark, with the run it came from."""

    mode: str
    source: str
    """Which run: 'online-al/seed0', 'oed/seed0', ..."""
    seed: int
    data: Dataset
    """The whole dataset the run collected (see `data_rows`)."""

    @classmethod
    def from_call(cls, call: PlanCall, mode: str, source: str, seed: int, data: Dataset) -> "Problem":
        fields = {f.name: getattr(call, f.name) for f in dataclasses.fields(call)}
        return cls(mode=mode, source=source, seed=seed, data=data, **fields)

    def data_rows(self, n: int) -> slice:
        """The N rows of the run's dataset behind this problem's models: the N most recent
        before the step, or all so far and the next ones when the run had fewer than N.

        The GPs keep the hyperparameters the run had fitted by then (`DynamicsModels.with_params`),
        which is what the run's models are between two refits; at N = the run's own row count they
        are the run's models. (Refitting the first N rows instead gives models that know nothing of
        the later parts of the run, and many problems become infeasible by a lot, which measures
        the penalty, not the solver.)"""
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
        if horizon <= len(U):
            return U[:horizon].copy()
        return np.vstack([U, np.repeat(U[-1:], horizon - len(U), axis=0)])

    def plan_args(self, horizon: int) -> PlanArgs:
        """Config and keyword arguments of `Controller.plan` for this problem at `horizon`."""
        config = dataclasses.replace(self.config, horizon=horizon)
        kwargs = dict(track=self.track, s_hint=self.s_hint)
        if horizon == self.config.horizon:
            kwargs["previous"] = self.previous  # exactly what the run passed
        else:
            kwargs["guess"] = self.warm_start(horizon)
        return PlanArgs(config, kwargs)


@dataclasses.dataclass(frozen=True, eq=False)
class CapturedRun:
    """A closed-loop run's controller calls and the dataset it collected."""

    source: str
    """'online-al/seed0', ..."""
    seed: int
    calls: tuple[PlanCall, ...]
    data: Dataset


class _Recorder:
    """Stands in for the simulation's controller and records every `plan` call."""

    def __init__(self, inner: Controller, sim, calls: list[PlanCall]) -> None:
        self._inner, self._sim, self._calls = inner, sim, calls

    def plan(self, state, models, config, **kwargs):
        self._calls.append(PlanCall(
            phase=self._sim.phase.name,
            step=self._sim.step_index,
            state=np.array(state, dtype=float),
            config=config,
            track=kwargs.get("track"),
            s_hint=kwargs.get("s_hint"),
            previous=kwargs.get("previous"),
            n_data=models.n_data,
            params=models.params(),
        ))
        return self._inner.plan(state, models, config, **kwargs)

    def __getattr__(self, name):
        return getattr(self._inner, name)


def capture_scenario(scenario: str, steps: int | None = None) -> Scenario:
    """The package's scenario with `steps` learning steps, its racing phases starting a fresh lap at
    the start line: online-al's 250 learning steps end near the end of upenn's lap, which would
    leave its racing phase ("the rest of the lap") no steps to record."""
    base = make_scenario(scenario, steps=steps)
    phases = tuple(dataclasses.replace(p, fresh_start=True) if p.name == "racing" else p for p in base.phases)
    return dataclasses.replace(base, phases=phases)


def capture_run(scenario: str, seed: int, *, steps: int | None = None, racing_steps: int = RACING_STEPS,
                progress=None) -> CapturedRun:
    """Run a scenario closed loop (native backend, H = 5, kappa = 0: the paper's formulation, which
    the IPOPT peer models; the controller's default curvature) and record its controller calls.

    online-al stops after `racing_steps` steps of the racing phase (`capture_scenario`: a fresh
    lap); oed after its learning phase.
    """
    from ...sim.simulation import Simulation

    config = SimConfig(scenario=scenario, seed=seed, steps=steps, horizon=H_CAPTURE, kappa=0.0)
    sim = Simulation(config, scenario=capture_scenario(scenario, steps))
    calls: list[PlanCall] = []
    sim.controller = _Recorder(sim.controller, sim, calls)
    while not sim.done:
        phase = sim.phase.name
        if phase == "test" or (phase == "racing" and (scenario == "oed" or sim.phase_steps >= racing_steps)):
            break
        sim.step()
        if progress is not None:
            progress()
    return CapturedRun(f"{scenario}/seed{seed}", seed, tuple(calls), sim.data)


def sample_problems(run: CapturedRun, mode: str, count: int, rng: np.random.Generator) -> list[Problem]:
    """A seeded random subset (without replacement, in step order) of the run's calls in `mode`."""
    phase = "racing" if mode == "tracking" else "learning"
    eligible = [c for c in run.calls if c.phase == phase and c.config.mode == mode]
    if not eligible:
        raise RuntimeError(f"{run.source}: no controller calls in mode {mode!r} to sample from")
    pick = np.sort(rng.choice(len(eligible), size=min(count, len(eligible)), replace=False))
    return [Problem.from_call(eligible[i], mode, run.source, run.seed, run.data) for i in pick]


def capture_problems(seeds, per_seed: int, *, progress=None, racing_steps: int = RACING_STEPS) -> dict[str, list[Problem]]:
    """Problems of every mode: `per_seed` from each seed's runs, which collect `RUN_ROWS` rows each
    (online-al `ONLINE_STEPS`, oed `OED_STEPS` learning steps)."""
    out: dict[str, list[Problem]] = {m: [] for m in MODES}
    for seed in seeds:
        rng = np.random.default_rng([20211, seed])
        run = capture_run("online-al", seed, steps=ONLINE_STEPS, racing_steps=racing_steps, progress=progress)
        out["rhalc"] += sample_problems(run, "rhalc", per_seed, rng)
        out["tracking"] += sample_problems(run, "tracking", per_seed, rng)
        run = capture_run("oed", seed, steps=OED_STEPS, progress=progress)
        out["oed"] += sample_problems(run, "oed", per_seed, rng)
    return out


class ModelCache:
    """The models of a problem at data size N (`Problem.data_rows`), made once."""

    def __init__(self) -> None:
        self._models: dict[tuple[int, int], tuple[Problem, DynamicsModels]] = {}
        self.seconds = 0.0
        """Time spent making models."""

    def get(self, problem: Problem, n: int) -> DynamicsModels:
        key = (id(problem), n)
        hit = self._models.get(key)
        if hit is None or hit[0] is not problem:
            t0 = time.perf_counter()
            models = DynamicsModels.with_params(problem.data.subset(problem.data_rows(n)), problem.params)
            self.seconds += time.perf_counter() - t0
            hit = self._models[key] = (problem, models)
        return hit[1]
