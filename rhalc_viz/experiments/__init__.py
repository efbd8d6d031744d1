"""Experiment tooling, apart from the numerical core: one headless run (`run`), a grid of run
settings over seeds in local processes or on a Dask cluster (`sweep`), every scenario over many
seeds with the paper's tables and figures (`reproduce`, one fixed sweep), the per-step benchmark of
the SCP controller against IPOPT (`bench`), and a long online-learning run (`soak`).

Entry points: `run_scenario` (re-exported here from `run`), `sweep.sweep`, `reproduce.reproduce`,
`bench.bench` and `soak.soak`; each subpackage's `__init__` re-exports its public names.
"""

from .run import run_scenario

__all__ = ["run_scenario"]
