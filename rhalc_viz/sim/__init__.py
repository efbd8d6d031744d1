"""The simulation: scenarios, the object that owns a run's state, and what leaves it.

`Simulation.step()` advances the run and returns a `Snapshot`; other threads read snapshots and
`post()` commands (`commands.COMMANDS`). `SimLoop` steps a simulation on a thread of its own.
"""

from .config import SimConfig
from .loop import SimLoop
from .records import RecordLog, RecordTail, StepRecord
from .scenarios import PHASE_COLOURS, SCENARIO_NAMES, Phase, Scenario, ScenarioName, make_scenario
from .simulation import Simulation
from .snapshot import Snapshot, Tallies

__all__ = [
    "PHASE_COLOURS",
    "SCENARIO_NAMES",
    "Phase",
    "RecordLog",
    "RecordTail",
    "Scenario",
    "ScenarioName",
    "SimConfig",
    "SimLoop",
    "Simulation",
    "Snapshot",
    "StepRecord",
    "Tallies",
    "make_scenario",
]
