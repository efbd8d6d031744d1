"""The simulation thread: steps a `Simulation` at real time x speed, or as fast as it can.

It never touches the viewer; the viewer reads `sim.snapshot()` and posts commands. Pausing,
single steps and the speed are the only things the viewer sets here, each a plain attribute
or an event, so neither side ever waits on the other. A step that raises pauses the loop and is
counted in the run's faults (a `fault` command, as the viewer's own errors are).
"""

from __future__ import annotations

import math
import threading
import time
import traceback
from typing import Callable

from ..car import DT
from .simulation import Simulation

SPEEDS = {"1x": 1.0, "2x": 2.0, "5x": 5.0, "10x": 10.0, "max": math.inf}
"""Speed choices of the GUI: simulated seconds per wall-clock second."""
SPEED_RANGE = (0.01, 1000.0)
"""Speeds a typed-in factor is clamped to (the choices' max runs flat out)."""


def speed_label(speed: float) -> str:
    """The GUI label of a speed factor (0 or inf = "max")."""
    if speed <= 0 or math.isinf(speed):
        return "max"
    for label, value in SPEEDS.items():
        if value == speed:
            return label
    return f"{speed:g}x"


class SimLoop:
    """Runs `sim.step()` on a daemon thread until `stop()`."""

    def __init__(self, sim: Simulation, speed: float = 1.0,
                 on_error: Callable[[str], None] | None = None) -> None:
        self.sim = sim
        self.speed = speed
        self.on_error = on_error
        """Called (on the loop thread) with a one-line message when a step raises."""
        self._running = threading.Event()
        self._running.set()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._step_requests = 0
        self._thread: threading.Thread | None = None
        self.steps_done = 0
        """Steps this loop has taken (for the steps-per-second measurement)."""
        self.step_wall = 0.0
        """Wall-clock seconds spent inside sim.step()."""

    # -------------------------------------------------------------- controls (any thread)

    @property
    def speed(self) -> float:
        return self._speed

    @speed.setter
    def speed(self, value: float) -> None:
        """Simulated seconds per wall-clock second; 0 or inf = as fast as possible."""
        value = float(value)
        if math.isnan(value) or value < 0:
            raise ValueError(f"speed must be >= 0 (0 = as fast as possible), got {value}")
        self._speed = math.inf if value == 0 else value
        if hasattr(self, "_wake"):
            self._wake.set()

    @property
    def paused(self) -> bool:
        return not self._running.is_set()

    def play(self) -> None:
        self._running.set()
        self._wake.set()

    def pause(self) -> None:
        self._running.clear()

    def request_step(self, n: int = 1) -> None:
        """Take n more steps even while paused."""
        with self._lock:
            self._step_requests += n
        self._wake.set()

    # -------------------------------------------------------------- lifecycle

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("SimLoop.start() called twice")
        self._thread = threading.Thread(target=self._run, name="rhalc-sim-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Ask the loop to finish its current step and join it."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                raise RuntimeError(f"the simulation thread did not stop within {timeout} s")

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -------------------------------------------------------------- the loop

    def _take_request(self) -> bool:
        with self._lock:
            if self._step_requests > 0:
                self._step_requests -= 1
                return True
        return False

    def _run(self) -> None:
        dt = DT
        deadline = time.perf_counter()
        while not self._stop.is_set():
            forced = False
            if not self._running.is_set():
                forced = self._take_request()
                if not forced:
                    self._wake.wait(0.05)
                    self._wake.clear()
                    deadline = time.perf_counter()
                    continue
            t0 = time.perf_counter()
            try:
                self.sim.step()
            except Exception as exc:  # keep the thread alive; the user sees the error and can reset
                self.sim.post("fault", "loop_errors")
                traceback.print_exc()
                self.pause()
                if self.on_error is not None:
                    try:
                        self.on_error(f"step {self.sim.snapshot().step}: {type(exc).__name__}: {exc}")
                    except Exception:
                        traceback.print_exc()
                continue
            t1 = time.perf_counter()
            self.steps_done += 1
            self.step_wall += t1 - t0
            if forced or math.isinf(self.speed):
                deadline = t1
                time.sleep(0)  # let the render and server threads take the GIL between steps
                continue
            # Real time x speed: one step every dt / speed seconds; after an overrun the next
            # step starts at once, without racing to catch up the lost time.
            deadline = max(deadline + dt / self.speed, t1)
            wait = deadline - time.perf_counter()
            if wait > 0:
                self._wake.wait(wait)
                self._wake.clear()
