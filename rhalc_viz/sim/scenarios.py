"""The paper's experiments (Sec. IV-B) as lists of phases, fixed before any result is seen (DESIGN §5)."""

from __future__ import annotations

import dataclasses
from typing import Literal

PhaseName = Literal["initial", "learning", "racing", "test"]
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
    mode: Literal["rhalc", "tracking", "oed"] = "tracking"
    gamma: float = 0.0
    fresh_start: bool = False
    """Start at rest at the track's start line instead of continuing from the current state."""


@dataclasses.dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    phases: tuple[Phase, ...]
    model_type: str
    """Label in the paper's Table I (OE, RE, AL, non-AL), or '' when not one of them."""


SCENARIO_NAMES = ("online-al", "online-noal", "oed", "random", "race")


def make_scenario(
    name: str,
    *,
    track: str | None = None,
    gamma: float | None = None,
    steps: int | None = None,
) -> Scenario:
    """The scenario `name`, with optional overrides of its learning track, gamma and learning steps."""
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
