"""The snapshot: what a simulation looks like after a step, the one way its state leaves the loop.

Everything in a `Snapshot` is a value the simulation replaces rather than changes (the dataset, the
models, the record tail, the counts), so building one each step copies only the car's state, and
any thread may read it, the metrics included, without racing the loop.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping

import numpy as np

from ..car import CarParams
from ..control import Plan
from ..models.dynamics import GP_NAMES, Dataset, DynamicsModels
from ..models.quality import model_quality
from ..track import Track
from .config import SimConfig
from .laps import SafetyCount
from .learning import PhaseCalibration
from .metrics import RunMetrics
from .scenarios import Scenario
from .settings import Settings
from .records import RecordTail, StepRecord, Timing

Area = tuple[float, float, float, float]
"""(x_min, x_max, y_min, y_max) of the free area (m)."""


@dataclasses.dataclass(frozen=True)
class Tallies:
    """What a run has counted so far, the metrics' inputs besides the models and the data."""

    races: Mapping[str, dict]
    """Per track: the result of its race lap (`Laps.close`)."""
    safety: Mapping[str, SafetyCount]
    """Per phase: the safety counts."""
    timings: Mapping[str, RecordTail[Timing]]
    """Per phase: the controller's plans' costs."""
    calibration: Mapping[str, PhaseCalibration]
    """Per phase: the calibration counts."""
    variance_scale: np.ndarray
    """(3,) the factor on each GP's variances (`VarianceScale`)."""
    pruned_rows: int
    """Rows dropped by pruning."""

    def scp_stats(self) -> dict:
        """{phase: {step_ms_median, step_ms_p90, iterations_median, fallbacks}} of the controller's plans."""
        out = {}
        for name, timings in self.timings.items():
            ms = np.asarray([t.ms for t in timings])
            iterations = [t.iterations for t in timings]
            out[name] = {
                "step_ms_median": float(np.median(ms)) if ms.size else float("nan"),
                "step_ms_p90": float(np.percentile(ms, 90)) if ms.size else float("nan"),
                "iterations_median": float(np.median(iterations)) if iterations else float("nan"),
                "fallbacks": int(np.sum([t.fallback for t in timings])),
            }
        return out

    def calibration_summary(self) -> dict:
        """{phase: {"one_step": {gp: coverage}, "horizon": {k: coverage}}} (`Coverage.to_dict`)."""
        return {phase: cal.to_dict() for phase, cal in self.calibration.items()}


@dataclasses.dataclass(frozen=True)
class Snapshot:
    """What the simulation looks like after a step; immutable, safe to read from any thread."""

    step: int
    """Steps taken in this run."""
    time: float
    """Simulated time (s)."""
    phase: str
    """Name of the current phase."""
    track: str | None
    """Name (or file) of the current track; None in the free area."""
    geometry: Track | None
    """The current track itself; None in the free area."""
    area: Area | None
    """The free area of the current phase; None on a track."""
    state: np.ndarray
    """(4,) the car's state (x, y, theta, v) after the step."""
    control: np.ndarray
    """(2,) the input (a, alpha) applied over the step."""
    s: float
    """Arc length along the track (m; 0 in the free area)."""
    lateral: float
    """Signed distance from the centre line (m; 0 in the free area)."""
    lap: int
    """Laps driven round in the current phase (`Laps.laps_done`)."""
    plan: Plan | None
    """The controller's last plan (None while the pilot or random inputs drive, or after a crash)."""
    n_data: int
    """Rows in the dataset."""
    settings: Settings
    """The live settings in force (`Settings.resolved`: gamma and learning are the phase's where not overridden)."""
    done: bool
    """The scenario has ended."""
    crashes: tuple[tuple[float, float], ...]
    """Where each crash happened (x, y)."""
    faults: dict
    """Faults survived so far, by kind (a copy)."""
    data: Dataset
    """The GP training data."""
    data_xy: np.ndarray
    """(N, 2) where each data row was collected (NaN for loaded rows)."""
    models: DynamicsModels | None
    """The GPs the next step plans with (None before the first fit)."""
    records: RecordTail[StepRecord]
    """The step records so far (the newest RECORDS_KEPT_ENDLESS of an endless run): index them by step
    count, `records[seen:]` gives those after the first `seen`."""
    tallies: Tallies
    """The counts behind `metrics()`."""
    config: SimConfig
    """The configuration of this run."""
    scenario: Scenario
    """The phases of this run."""
    car: CarParams
    """The true car."""
    run: int
    """Resets before this run (0 for the first run of a simulation)."""
    applied: int
    """Id of the last command applied (`Simulation.post` returns the ids; 0 = none yet)."""
    message: str = ""
    """The last notable event (a crash, a fault, an ignored command)."""
    refit_due: int | None = None
    """The row count at which a pending refit's models take over (None: none pending)."""

    def metrics(self) -> RunMetrics:
        """The run's metrics (metrics.json): model quality, races, SCP times, safety, calibration, faults."""
        t = self.tallies
        quality = model_quality(self.models, self.car) if self.models is not None else {}
        learning = t.safety.get("learning")
        return RunMetrics.from_dict({
            "scenario": self.scenario.name,
            "seed": self.config.seed,
            "track": self.config.track,
            "objective": self.settings.objective,
            "n_data": self.n_data,
            "model_quality": quality,
            "races": dict(t.races),
            "scp": t.scp_stats(),
            "learning_crashes": learning.crashes if learning is not None else 0,
            "safety": {phase: dataclasses.asdict(st) for phase, st in t.safety.items()},
            "calibration": t.calibration_summary(),
            "variance_scale": dict(zip(GP_NAMES, t.variance_scale.tolist())),
            "kappa": self.settings.kappa,
            "gp_inputs": self.data.input_set,
            "pruned_rows": t.pruned_rows,
            "faults": dict(self.faults),
        })
