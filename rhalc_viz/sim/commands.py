"""Commands: how other threads change a running simulation.

`CommandQueue.post` numbers each command; the simulation applies all queued commands together at
the start of its next step and its snapshot says the number of the last one applied, so a caller
knows when its change took effect. The values the setting commands change are `settings.Settings`.
"""

from __future__ import annotations

import dataclasses
import queue
import threading
from typing import Any

from .settings import SETTINGS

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
