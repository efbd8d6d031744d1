"""The paper's experiments (Sec. IV-B) as lists of phases, fixed before any result is seen (docs/modelling.md, "Scenarios")."""

from __future__ import annotations

import dataclasses
from typing import Literal, get_args

from ..control.config import Mode

ScenarioName = Literal["online-al", "online-noal", "oed", "random", "race"]
"""The scenarios `make_scenario` builds (the CLI's and the app's choices)."""
SCENARIO_NAMES: tuple[str, ...] = get_args(ScenarioName)
"""The scenario names, in the order the menus list them."""
PhaseName = Literal["initial", "learning", "racing", "test"]
PHASE_NAMES: tuple[str, ...] = get_args(PhaseName)
PHASE_COLOURS: dict[str, str] = {"initial": "#5f5f5f", "learning": "#e67814", "racing": "#1e963c", "test": "#8c3cc8"}
"""Colour of each phase in every picture (grey, orange, green, purple): the app's trail, the run and
reproduce figures."""
Driver = Literal["pilot", "controller", "random"]


@dataclasses.dataclass(frozen=True)
class Phase:
    """One stretch of a run with one driver."""

    name: PhaseName
    driver: Driver
    """pilot: speed loop + small random steering (+ pure pursuit on a track); controller: the SCP
    controller; random: uniform random admissible inputs."""
    track: str | None
    """Track name or file; None = the free area around where the phase starts."""
    steps: int | None
    """Number of control steps; None = until the lap ends."""
    learning: bool
    """Add the collected data to the models."""
    mode: Mode = "tracking"
    """Controller mode (`ControllerConfig.mode`); on a track gamma > 0 makes it rhalc, 0 tracking."""
    gamma: float = 0.0
    """Information weight of the controller."""
    fresh_start: bool = False
    """Start at rest at the track's start line instead of continuing from the current state."""

    def __post_init__(self) -> None:
        if self.driver not in get_args(Driver):
            raise ValueError(f"phase {self.name!r}: driver {self.driver!r} is not one of {', '.join(get_args(Driver))}")
        if self.steps is None and self.track is None:
            raise ValueError(f"phase {self.name!r}: a phase in the free area (track None) needs a number of steps")
        if self.steps is not None and self.steps < 0:
            raise ValueError(f"phase {self.name!r}: steps must be >= 0 (or None: until the lap ends), got {self.steps}")
        if self.gamma < 0:
            raise ValueError(f"phase {self.name!r}: gamma must be >= 0, got {self.gamma}")


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A run's phases, in order: one of `make_scenario`'s or your own (`Simulation(config, scenario=...)`)."""

    name: str
    """A `ScenarioName`, or any name of your own."""
    description: str
    """One line for people."""
    phases: tuple[Phase, ...]
    model_type: str
    """Label in the paper's Table I (OE, RE, AL, non-AL), or '' when not one of them."""

    def __post_init__(self) -> None:
        if not self.phases or not all(isinstance(p, Phase) for p in self.phases):
            raise ValueError(f"scenario {self.name!r}: phases must be a non-empty tuple of Phase")


def make_scenario(
    name: ScenarioName,
    *,
    track: str | None = None,
    gamma: float | None = None,
    steps: int | None = None,
    learning_only: bool = False,
) -> Scenario:
    """The scenario `name`, with optional overrides of its learning track, gamma and learning steps;
    `learning_only` ends it after the learning phase."""
    scenario = _scenario(name, track, gamma, steps)
    if not learning_only or name == "race":
        return scenario
    names = [p.name for p in scenario.phases]
    return dataclasses.replace(scenario, description=scenario.description + "; here it ends after the learning phase",
                               phases=scenario.phases[: names.index("learning") + 1])


def _scenario(name, track, gamma, steps) -> Scenario:
    if name in ("oed", "random"):
        learn = Phase(
            "learning",
            "controller" if name == "oed" else "random",
            None,
            steps if steps is not None else 50,
            True,
            mode="oed",
            gamma=10.0 if gamma is None else gamma,
        )
        races = tuple(
            Phase("racing", "controller", t, None, False, fresh_start=True)
            for t in ((track,) if track else ("ucb", "upenn"))
        )
        return Scenario(
            name,
            "25 initial points, 50 steps of "
            + ("optimal experiment design" if name == "oed" else "random inputs")
            + " in a free area, then one race lap per track",
            (Phase("initial", "pilot", None, 25, True), learn) + races,
            "OE" if name == "oed" else "RE",
        )
    if name in ("online-al", "online-noal"):
        g = (10.0 if name == "online-al" else 0.0) if gamma is None else gamma
        t = track or "upenn"
        return Scenario(
            name,
            f"50 initial points, {steps if steps is not None else 100} learning steps on {t} with gamma {g:g}, "
            "the rest of the lap without learning, then a test lap on ucb",
            (
                Phase("initial", "pilot", t, 50, True, fresh_start=True),
                Phase("learning", "controller", t, steps if steps is not None else 100, True, mode="rhalc", gamma=g),
                Phase("racing", "controller", t, None, False),
                Phase("test", "controller", "ucb", None, False, fresh_start=True),
            ),
            "AL" if name == "online-al" else "non-AL",
        )
    if name == "race":
        return Scenario(
            name,
            f"one lap on {track or 'ucb'} with models from a saved dataset",
            (Phase("racing", "controller", track or "ucb", None, False, fresh_start=True),),
            "",
        )
    raise ValueError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIO_NAMES)}")
