"""`sweep`: a grid of run settings x seeds, in local processes or on a Dask cluster, with every
metric per cell against a baseline cell (sweep.json, sweep.md) and a figure per axis.

Modules: `grid` (the `Study` and its cells, from the command line or a TOML file), `engine` (the
runs: local processes or Dask, resume, failures; `reproduce` runs on it too), `table` (sweep.json,
from the statistics of `experiments/stats.py`), `report` (sweep.md), `figures`, `driver` (the command,
and `run_study`, which `reproduce` runs its preset with).
"""

from .driver import sweep
from .grid import Study, options

__all__ = ["Study", "options", "sweep"]
