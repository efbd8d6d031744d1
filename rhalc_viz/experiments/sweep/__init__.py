"""`sweep`: a grid of run settings x seeds, in local processes or on a Dask cluster, with every
metric per cell against a baseline cell (sweep.json, sweep.md) and a figure per axis.

Modules: `grid` (the `Study` and its cells, from the command line or a TOML file), `engine` (the
runs: local processes or Dask, resume, failures; `run_study`, which `reproduce` runs its preset
with), `report` (sweep.json from the statistics of `experiments/stats.py`, sweep.md and the
figures), `driver` (the command).
"""

from .driver import sweep
from .grid import Study, options

__all__ = ["Study", "options", "sweep"]
