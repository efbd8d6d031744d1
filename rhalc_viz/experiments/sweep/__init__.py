"""`sweep`: a grid of run settings x seeds, in local processes or on a Dask cluster, with every
metric per cell against a baseline cell (sweep.json, sweep.md) and a figure per axis.

Modules: `grid` (the `Study` and its cells, from the command line or a TOML file), `engine` (the
runs: local processes or Dask, resume, failures; `reproduce` runs on it too), `stats` (t-intervals,
blocks, paired comparisons; `reproduce`'s tables use them too), `table` (sweep.json), `report`
(sweep.md), `figures`, `driver` (the command).
"""

from .driver import sweep, tasks
from .engine import DaskEngine, Engine, Executed, LocalEngine, Outcome, Task, engine_for, execute, load_metrics, run_tasks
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
    "Task",
    "build_sweep_table",
    "engine_for",
    "execute",
    "flatten",
    "load_metrics",
    "metric_block",
    "options",
    "run_tasks",
    "sweep",
    "tasks",
    "versus",
]
