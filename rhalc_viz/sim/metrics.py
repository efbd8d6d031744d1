"""A run's metrics as typed values: `RunMetrics`, what `Simulation.metrics()` returns and metrics.json
holds (`to_dict`, `from_dict`).

A metrics.json of an older version loads: a field it does not have takes the value every run had
before the field existed (kappa 0 before the margins, the paper's GP inputs before mid-speed ones, no
pruned rows, no calibration counts, no lap given up); fields it has that this version does not know
are left out.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any

from .laps import SafetyCount


@dataclasses.dataclass(frozen=True)
class ModelError:
    """One GP's error on the paper's Table I grid (`models.quality.model_quality`)."""

    rmse: float
    """Root mean squared error of the GP mean."""
    mae: float
    """Maximum absolute error, which the paper's Table I calls MAE (not the mean)."""


@dataclasses.dataclass(frozen=True)
class RaceResult:
    """One race lap (`Laps.close`)."""

    completed: bool
    """The lap was finished without a crash."""
    crashed: bool
    crash_step: int | None
    """The lap's step of its first crash (None without one)."""
    crash_s: float | None
    """Arc length of the first crash (m)."""
    steps: int
    tracking_rmse: float
    """RMS distance from the centre line (m)."""
    max_lateral: float
    """Largest distance from the centre line (m)."""
    stalled: bool = False
    """Given up: the car stood still for `stall_steps` steps (never before laps were given up)."""

    @property
    def verdict(self) -> str:
        """completed, crashed, stalled, or given up at the time limit (`lap_time_factor`).

        A race lap is written only when it ends (`Laps.lap_ends`), so a lap that was neither
        completed, crashed nor stalled ran out of time; the run never ends during one."""
        return "completed" if self.completed else "crashed" if self.crashed else "stalled" if self.stalled \
            else "given up at the time limit"


@dataclasses.dataclass(frozen=True)
class PlanStats:
    """The controller's plans in one phase (`Tallies.scp_stats`)."""

    step_ms_median: float
    step_ms_p90: float
    iterations_median: float
    fallbacks: int
    """Plans that fell back to the shifted previous plan (or to braking)."""


@dataclasses.dataclass(frozen=True)
class CoverageCounts:
    """How often the true values fell inside the predicted intervals (`models.calibration.Coverage`)."""

    n: int
    """Predictions graded."""
    inside: dict[str, int]
    """By interval half-width in stds ("0.5" ... "3"): how many fell inside."""
    coverage: dict[str, float | None]
    """The same as shares (None without a prediction)."""
    expected: dict[str, float]
    """The shares a calibrated Gaussian has."""
    mean_sq: float | None
    """Mean squared standardised error (its dimension when calibrated)."""
    band: dict | None = None
    """Whether this run's share inside 2 sigma is within its 99 % band, the steps' correlation
    allowed for: {"sigma", "low", "high", "tau", "holds"} (`models.calibration.coverage_band`);
    None before the first error and in files written before it was recorded."""


@dataclasses.dataclass(frozen=True)
class PhaseCoverage:
    """One phase's calibration (`PhaseCalibration`)."""

    one_step: dict[str, CoverageCounts]
    """By GP: the one-step predictions."""
    horizon: dict[str, CoverageCounts]
    """By horizon step k ("1", "2", ...): the predicted positions against the true car's."""


@dataclasses.dataclass(frozen=True)
class RunMetrics:
    """What a run measured (metrics.json)."""

    scenario: str
    seed: int
    track: str | None
    """The config's track (None: the scenario's)."""
    objective: str
    """The information term at the end of the run."""
    n_data: int
    """Rows in the final dataset."""
    model_quality: dict[str, ModelError]
    """By GP (gp_x, gp_y, gp_theta): the final models on the Table I grid (empty without models)."""
    races: dict[str, RaceResult]
    """By track: its race lap."""
    scp: dict[str, PlanStats]
    """By phase: the controller's plans."""
    learning_crashes: int
    """Crashes while learning."""
    safety: dict[str, SafetyCount]
    """By phase: steps, crashes, steps with the body outside, smallest clearance."""
    kappa: float = 0.0
    """The track margins' factor at the end of the run."""
    calibration: dict[str, PhaseCoverage] = dataclasses.field(default_factory=dict)
    """By phase: the calibration counts."""
    variance_scale: dict[str, float] = dataclasses.field(default_factory=dict)
    """By GP: the factor on its predictive variances (`VarianceScale`)."""
    gp_inputs: str = "paper"
    """The GPs' speed input (`GPInputs`)."""
    pruned_rows: int = 0
    """Rows dropped by pruning."""
    faults: dict[str, int] = dataclasses.field(default_factory=dict)
    """Faults survived, by kind."""
    config: dict | None = None
    """The run's `SimConfig` as JSON (metrics.json of `run`; None from `Simulation.metrics`)."""

    def to_dict(self) -> dict:
        """The JSON of metrics.json (without `config` where there is none)."""
        out = dataclasses.asdict(self)
        if out["config"] is None:
            del out["config"]
        return out

    @classmethod
    def from_dict(cls, values: dict) -> "RunMetrics":
        """Read metrics.json's content (`to_dict`), of this version or an older one."""
        return _build(cls, values)


def _build(kind, value: Any) -> Any:
    """`value` (JSON) as `kind`: a dataclass from its known fields, a dict of them by key."""
    if value is None:
        return None
    if dataclasses.is_dataclass(kind):
        hints = typing.get_type_hints(kind)
        fields = {f.name for f in dataclasses.fields(kind)}
        return kind(**{k: _build(hints[k], v) for k, v in value.items() if k in fields})
    if typing.get_origin(kind) is dict:
        _, item = typing.get_args(kind)
        return {k: _build(item, v) for k, v in value.items()}
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        inner = [a for a in typing.get_args(kind) if a is not type(None)]
        return _build(inner[0], value) if len(inner) == 1 else value
    return value
