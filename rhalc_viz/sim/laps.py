"""Laps and safety: where the car is along the track, when a lap or a race ends, and what went wrong.

`Laps` follows the car along the track of the current phase (arc length, lap progress, lateral
offsets), counts each phase's safety (`SafetyCount`) and crashes, watches for a stall, and writes
each race's result when its lap closes. Its `races`, `safety` and `crashes` are replaced, never
changed in place, so a snapshot can share them.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping

import numpy as np

from ..car import DT, X, Y
from ..track import Track
from .config import SimConfig

RACE_PHASES = ("racing", "test")
"""Phases whose first crash ends the lap's race (the lap goes on in an endless run)."""
STALL_SPEED = 0.05
"""Below this speed (m/s) a step counts towards a stall."""


@dataclasses.dataclass(frozen=True)
class SafetyCount:
    """One phase's safety so far."""

    steps: int = 0
    """Steps on a track."""
    crashes: int = 0
    """Steps that ended with the car's centre beyond a border (it is then put back on the centre line)."""
    steps_body_outside: int = 0
    """Steps that ended with part of the car's body beyond a border."""
    min_clearance: float = math.inf
    """The smallest distance from the car's centre to the nearer border (m; negative: outside)."""

    def counted(self, clearance: float, half_width: float) -> "SafetyCount":
        """These counts with one more step that ended at `clearance`."""
        return dataclasses.replace(
            self, steps=self.steps + 1, steps_body_outside=self.steps_body_outside + int(clearance < half_width),
            min_clearance=min(self.min_clearance, float(clearance)),
        )


@dataclasses.dataclass(frozen=True)
class Progress:
    """Where a step ended relative to the track."""

    lateral: float
    """Signed distance from the centre line, left positive (m; 0 in the free area)."""
    crashed: bool
    """The car's centre is beyond a border."""


FREE_AREA = Progress(0.0, False)


class Laps:
    """Lap progress, race results, crashes and safety counts of one run."""

    def __init__(self, config: SimConfig) -> None:
        self.config = config
        self.s = 0.0
        """Arc length of the car's projection on the track (m; 0 in the free area)."""
        self.lap = 0
        self.lap_progress = 0.0
        """Distance driven along the track in the current lap (m)."""
        self.phase_steps = 0
        self.lap_steps = 0
        self.lap_lateral: list[float] = []
        self.lap_crash: tuple[int, float] | None = None
        """(lap step, s) of the lap's first crash in a race phase."""
        self.lap_stalled = False
        self.standstill = 0
        """Consecutive steps below STALL_SPEED."""
        self.crashes: tuple[tuple[float, float], ...] = ()
        """Where each crash happened (x, y)."""
        self.races: Mapping[str, dict] = {}
        """Per track: the result of its race lap."""
        self.safety: Mapping[str, SafetyCount] = {}
        """Per phase name: the safety counts."""

    def start(self, track: Track | None, position: np.ndarray, fresh: bool) -> None:
        """Begin a phase at `position` (x, y): from the start line (fresh) or where the car is."""
        if fresh:
            self.s = 0.0
            self.lap_progress = 0.0
            self.lap = 0
        elif track is not None:
            self.s = track.project(position, self.s).s
        if track is None:
            self.s = 0.0
        self.phase_steps = 0
        self._start_lap()

    def _start_lap(self) -> None:
        self.lap_steps = 0
        self.lap_lateral = []
        self.lap_crash = None
        self.lap_stalled = False
        self.standstill = 0

    def advance(self, track: Track | None, position: np.ndarray, phase: str, half_width: float) -> Progress:
        """Count a step that ended at `position` (x, y): the lap's progress and the phase's safety."""
        self.phase_steps += 1
        self.lap_steps += 1
        if track is None:
            return FREE_AREA
        prev_s = self.s
        proj = track.project(position, self.s)
        self.s, lateral = proj.s, proj.lateral
        self.lap_progress += track.wrap_delta(self.s, prev_s)
        self.lap_lateral.append(lateral)
        w_left, w_right = track.half_widths(self.s)
        clearance = w_left - lateral if lateral >= 0 else w_right + lateral
        count = self.safety.get(phase) or SafetyCount()
        self.safety = {**self.safety, phase: count.counted(clearance, half_width)}
        return Progress(lateral, clearance < 0)

    def crash(self, phase: str, position: np.ndarray) -> None:
        """Count a crash at `position` (x, y), which `advance` reported."""
        self.crashes = (*self.crashes, (float(position[X]), float(position[Y])))
        if phase in RACE_PHASES and self.lap_crash is None:
            self.lap_crash = (self.lap_steps, float(self.s))
        count = self.safety[phase]
        self.safety = {**self.safety, phase: dataclasses.replace(count, crashes=count.crashes + 1)}

    def watch_stall(self, v: float) -> None:
        """Count consecutive steps at a standstill (a stalled race lap is given up)."""
        self.standstill = self.standstill + 1 if v < STALL_SPEED else 0

    def lap_done(self, track: Track) -> bool:
        return self.lap_progress >= track.length

    def lap_ends(self, track: Track, v_ref: float) -> bool:
        """The race lap is over: driven round, crashed out (not endless), too slow, or stalled."""
        crashed_out = self.lap_crash is not None and not self.config.endless
        too_long = self.lap_steps > self.config.lap_time_factor * track.length / (v_ref * DT)
        self.lap_stalled = self.standstill >= self.config.stall_steps
        return self.lap_done(track) or crashed_out or too_long or self.lap_stalled

    def laps_done(self, track: Track | None) -> int:
        """Laps driven round in this phase, in every phase (the race's endless laps and the learning
        laps alike; 0 in the free area)."""
        if track is None:
            return 0
        return self.lap + max(0, int(self.lap_progress // track.length))

    def next_lap(self, track: Track) -> None:
        """Go on with another lap on the same track (an endless run's last phase)."""
        self.lap += 1
        self.lap_progress -= track.length if self.lap_done(track) else self.lap_progress
        self._start_lap()

    def close(self, track_name: str, track: Track) -> None:
        """Write the race result of the lap that ends now on `track_name`."""
        lat = np.asarray(self.lap_lateral)
        result = {
            "completed": self.lap_crash is None and self.lap_done(track),
            "crashed": self.lap_crash is not None,
            "stalled": self.lap_stalled,
            "crash_step": None if self.lap_crash is None else self.lap_crash[0],
            "crash_s": None if self.lap_crash is None else self.lap_crash[1],
            "steps": self.lap_steps,
            "tracking_rmse": float(np.sqrt(np.mean(lat**2))) if lat.size else float("nan"),
            "max_lateral": float(np.max(np.abs(lat))) if lat.size else float("nan"),
        }
        self.races = {**self.races, track_name: result}
