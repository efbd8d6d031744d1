"""`sweep`: a grid of run settings x seeds, in local processes or on a Dask cluster, with every
metric per cell against a baseline cell (sweep.json, sweep.md) and a figure per axis.

Modules: `grid` (the `Study` and its cells, from the command line or a TOML file), `engine` (the
runs: local processes or Dask, resume, failures; `reproduce` runs on it too), `table` (sweep.json,
from the statistics of `experiments/stats.py`), `report` (sweep.md), `figures`, `driver` (the command,
and `run_study`, which `reproduce` runs its preset with).
"""

from .driver import StudyRuns, run_study, sweep, tasks
from .engine import (
    DaskEngine,
    Engine,
    Executed,
    LocalEngine,
    Outcome,
    Task,
    engine_for,
    execute,
    load_metrics,
    run_tasks,
)
from .grid import Cell, Option, Study, options
from .table import build_sweep_table, flatten, metric_block, versus

__all__ = [
    "Cell",
    "DaskEngine",
    "Engine",
    "Executed",
    "LocalEngine",
    "Option",
    "Outcome",
    "Study",
    "StudyRuns",
    "Task",
    "build_sweep_table",
    "engine_for",
    "execute",
    "flatten",
    "load_metrics",
    "metric_block",
    "options",
    "run_study",
    "run_tasks",
    "sweep",
    "tasks",
    "versus",
]
