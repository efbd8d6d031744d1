"""What defines a run (`SimConfig`)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import get_args

from ..car import CarParams, GPInputs
from ..control import DEFAULT_ALLOWANCE_SPEED, DEFAULT_KAPPA, Backend, ControllerConfig, Objective, SCPParams
from ..control.engine import Engine
from .scenarios import Scenario, ScenarioName, make_scenario

@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Everything that defines a run; the same seed gives the same run."""

    scenario: ScenarioName = "online-al"
    """online-al / online-noal: 50 initial points, 100 learning steps on upenn with gamma 10 / 0, the
    rest of the lap without learning, then a test lap on ucb; oed / random: 25 initial points, 50 steps
    of optimal experiment design / random inputs in a free 8 m x 8 m area, then one race lap on ucb and
    on upenn; race: one lap with models from --dataset."""
    seed: int = 0
    """Seed of the initial data, the random inputs and the observation noise."""
    track: str | None = None
    """Track name in tracks/ or a track file: the learning track (online) or the race track."""
    gamma: float | None = None
    """Information weight while learning (default: the scenario's, 10 or 0)."""
    steps: int | None = None
    """Learning steps (default: the scenario's, 50 or 100)."""
    learning_only: bool = False
    """End the run after the learning phase, without the races: Table I and the learning phase's
    safety and timing in about half the time (studies of the learning itself)."""
    objective: Objective = "logdet"
    """Information term: logdet (the paper's exact entropy), marginal, variance or none."""
    v_ref: float = 1.0
    """Reference speed (m/s)."""
    kappa: float = DEFAULT_KAPPA
    """Uncertainty-aware track margins: the borders of each horizon step move inwards by kappa times
    the predicted position std along the track normal (0 = the paper's formulation)."""
    allowance_speed: float = DEFAULT_ALLOWANCE_SPEED
    """Margins: the uncertainty of a pure-pursuit rollout at this fraction of v_ref is not
    penalised (`ControllerConfig.allowance_speed`)."""
    horizon: int = 5
    """Control horizon H."""
    max_iterations: int | None = None
    """Real-time mode: at most K SCP iterations per control step, from the shifted previous plan
    (default: iterate until converged). Fewer iterations explore less and leave the track less."""
    backend: Backend = "dense"
    """QP backend: dense (DAQP, and Clarabel where rows must be violated), native (Clarabel's API) or
    cvxpy (Clarabel through cvxpy)."""
    engine: Engine = "compiled"
    """Who runs the controller's SCP iteration: compiled (numba) or numpy, the reference it is tested
    against (`ControllerConfig.engine`)."""
    recalibrate: bool = True
    """Widen each GP's predictive variances by the prequential scale of its one-step errors
    (`VarianceScale`), so that the margins and the exploration see calibrated uncertainty; False =
    the maximum-likelihood variances as they are."""
    recalibrate_horizon: bool = True
    """Scale the position covariance of each horizon step by the mean size of its own past errors
    times a factor that tracks their misses of the 2-sigma ellipse (`HorizonScale`), so that the
    margins and the drawn ellipses hold as often as they say; False = the first-order covariances as
    they are."""
    gp_inputs: GPInputs = "mid-speed"
    """Speed input of the GPs: mid-speed, v_mid = (v_k + v_{k+1}) / 2, which carries the acceleration
    held over the step, or paper, v_k (paper Sec. IV-A). A loaded --dataset keeps its own."""
    dataset: Path | None = None
    """Models for the race scenario: an .npz written by a run (dataset.npz)."""
    noise_std: float = 1e-3
    """Std of the observation noise on the increments."""
    refit_every: int = 10
    """Refit the GP hyperparameters after this many new points (re-condition in between)."""
    refit_fraction: float = 0.1
    """Once the data are large, refit only when they have grown by this fraction since the last
    refit: a refit every max(refit_every, refit_fraction * N) new rows (0 = every refit_every)."""
    refit_delay: int = 0
    """Rows between the start of a refit and the step its models take over, at most refit_every.
    0: the loop refits on its own thread and waits. Else the refit runs in a worker thread on the
    data up to its start, and its models take over exactly refit_delay rows later, conditioned on the
    rows since (the loop waits only if it is not done by then): the same seed gives the same run on
    any machine."""
    lap_time_factor: float = 3.0
    """A lap that takes longer than this times length / v_ref is given up."""
    stall_steps: int = 25
    """A race lap is given up after this many consecutive steps below 0.05 m/s."""
    free_area: float = 8.0
    """Side of the square free area for the offline experiments (m)."""
    endless: bool = False
    """After the last phase keep racing laps on the last track (the web app)."""
    quality_every: int = 0
    """Grade the models on the Table I grid every this many steps (0 = only at the end)."""
    max_data: int = 300
    """Bound on the training set: past 110 % of it, keep the max_data rows of largest joint
    entropy (greedy log det), so the per-step time stays bounded in long runs."""
    scp: SCPParams = SCPParams()
    """SCP parameters."""

    def make_scenario(self) -> Scenario:
        """The run's phases: the scenario with this config's track, gamma, steps and learning_only."""
        return make_scenario(self.scenario, track=self.track, gamma=self.gamma, steps=self.steps,
                             learning_only=self.learning_only)

    def __post_init__(self) -> None:
        for name, choices in (("scenario", ScenarioName), ("backend", Backend), ("gp_inputs", GPInputs)):
            if getattr(self, name) not in get_args(choices):
                raise ValueError(f"{name} ({_flag(name)}) must be one of {', '.join(get_args(choices))}, "
                                 f"got {getattr(self, name)!r}")
        try:  # the controller's fields are checked where they are used
            ControllerConfig(gamma=self.gamma or 0.0, **{name: getattr(self, name) for name in CONTROLLER_OPTIONS})
        except ValueError as exc:
            name, rest = str(exc).split(" ", 1)
            raise ValueError(f"{name} ({_flag(name)}) {rest}") from None
        if self.steps is not None and self.steps < 0:
            raise ValueError(f"steps (--steps) must be >= 0, got {self.steps}")
        if not self.v_ref <= CarParams().v_max:
            raise ValueError(f"v_ref (--v-ref) must be at most the car's top speed {CarParams().v_max}, got {self.v_ref}")
        if self.noise_std < 0 or self.refit_every < 1:
            raise ValueError("noise_std must be >= 0 and refit_every >= 1")
        if not 0 <= self.refit_fraction <= 1:
            raise ValueError(f"refit_fraction (--refit-fraction) must be in [0, 1], got {self.refit_fraction}")
        if not 0 <= self.refit_delay <= self.refit_every:
            raise ValueError(f"refit_delay (--refit-delay) must be in [0, refit_every = {self.refit_every}], "
                             f"got {self.refit_delay}")
        if self.max_data < 10:
            raise ValueError(f"max_data (--max-data) must be >= 10, got {self.max_data}")
        if self.dataset is not None and self.scenario != "race":
            raise ValueError("--dataset only goes with --scenario race")
        if self.scenario == "race" and self.dataset is None:
            raise ValueError("the race scenario needs --dataset FILE (a dataset.npz written by `run`)")


CONTROLLER_OPTIONS = ("objective", "v_ref", "kappa", "allowance_speed", "horizon", "max_iterations", "engine", "scp")
"""The `SimConfig` fields that are `ControllerConfig` fields of the same name (gamma aside: None there
means the scenario's)."""


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")
