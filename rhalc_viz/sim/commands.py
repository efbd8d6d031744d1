"""Commands: how other threads change a running simulation.

`CommandQueue.post` numbers each command; the simulation applies all queued commands together at
the start of its next step and its snapshot says the number of the last one applied, so a caller
knows when its change took effect. `Settings` are the values the commands change, clamped to the
ranges of `sim.config`.
"""

from __future__ import annotations

import dataclasses
import queue
import threading
from typing import Any, get_args

import numpy as np

from ..control import Objective
from .config import GAMMA_RANGE, HORIZON_RANGE, KAPPA_RANGE, MAX_ITERATIONS_RANGE, V_REF_RANGE, SimConfig

OBJECTIVES: tuple[str, ...] = get_args(Objective)
"""The information terms the `objective` command takes."""
SETTINGS = ("gamma", "learning", "objective", "kappa", "v_ref", "horizon", "max_iterations")
"""Commands that change a `Settings` field of the same name."""
COMMANDS = (*SETTINGS, "reset", "fault")
"""Every command `post` takes: the settings; `reset` (value: a SimConfig, or None for the current
one); `fault` (value: one of REPORTED_FAULTS, counted in the run's faults)."""
REPORTED_FAULTS = ("callback_errors", "render_errors", "loop_errors")
"""Faults met outside a step (the app's callbacks and render thread, the loop thread), counted
through `fault` commands."""


@dataclasses.dataclass(frozen=True)
class Command:
    """One posted change."""

    id: int
    """Its number: 1 for the first command posted, then counting up."""
    name: str
    """One of COMMANDS."""
    value: Any
    """The new value."""


class CommandQueue:
    """Commands posted from any thread, taken in posting order by the simulation's thread."""

    def __init__(self) -> None:
        self._queue: queue.SimpleQueue[Command] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._last_id = 0

    def post(self, name: str, value: Any = None) -> int:
        """Queue a command and return its id. Thread-safe: ids follow the queue's order."""
        if name not in COMMANDS:
            raise ValueError(f"unknown command {name!r}; expected one of {', '.join(COMMANDS)}")
        if name == "fault" and value not in REPORTED_FAULTS:
            raise ValueError(f"unknown fault {value!r}; expected one of {', '.join(REPORTED_FAULTS)}")
        with self._lock:
            self._last_id += 1
            self._queue.put(Command(self._last_id, name, value))
            return self._last_id

    def take(self) -> list[Command]:
        """Every command queued so far, oldest first."""
        taken = []
        while True:
            try:
                taken.append(self._queue.get_nowait())
            except queue.Empty:
                return taken


@dataclasses.dataclass(frozen=True)
class Settings:
    """The run's values the commands change: the controller's knobs and overrides of the phase's."""

    objective: Objective
    """Information term of the controller."""
    v_ref: float
    """Reference speed (m/s)."""
    kappa: float
    """Weight of the uncertainty-aware track margins."""
    horizon: int
    """Control horizon H."""
    max_iterations: int | None = None
    """Real-time mode's SCP iteration cap (None = until converged)."""
    gamma: float | None = None
    """Information weight instead of the phase's (None = the phase's)."""
    learning: bool | None = None
    """Collect data or not, instead of the phase's choice (None = the phase's)."""

    @classmethod
    def from_config(cls, config: SimConfig) -> "Settings":
        return cls(config.objective, config.v_ref, config.kappa, config.horizon, config.max_iterations)

    def changed(self, name: str, value: Any) -> "Settings":
        """These settings with command `name` applied, its value clamped to the range of `sim.config`.

        Raises ValueError for a value that cannot be used (an unknown objective, not a number).
        """
        if name == "gamma":
            return dataclasses.replace(self, gamma=float(np.clip(np.nan_to_num(float(value)), *GAMMA_RANGE)))
        if name == "learning":
            return dataclasses.replace(self, learning=bool(value))
        if name == "objective":
            if value not in OBJECTIVES:
                raise ValueError(f"unknown objective {value!r}; expected one of {', '.join(OBJECTIVES)}")
            return dataclasses.replace(self, objective=value)
        if name == "kappa":
            return dataclasses.replace(self, kappa=float(np.clip(np.nan_to_num(float(value)), *KAPPA_RANGE)))
        if name == "v_ref":
            return dataclasses.replace(self, v_ref=float(np.clip(float(value), *V_REF_RANGE)))
        if name == "horizon":
            return dataclasses.replace(self, horizon=int(np.clip(int(value), *HORIZON_RANGE)))
        if name == "max_iterations":  # None or 0: until converged
            k = 0 if value is None else int(np.clip(int(value), *MAX_ITERATIONS_RANGE))
            return dataclasses.replace(self, max_iterations=k or None)
        raise ValueError(f"{name!r} is not a setting; expected one of {', '.join(SETTINGS)}")
