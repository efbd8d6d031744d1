"""Experiment tooling, apart from the numerical core: one headless run (`run_scenario`, re-exported
here from `run`), a grid of run settings over seeds in local processes or on a Dask cluster
(`sweep.sweep`), every scenario over many seeds with the paper's tables and figures
(`reproduce.reproduce`, one fixed sweep), the per-step benchmark of the SCP controller against IPOPT
(`bench.bench`) and a long online-learning run (`soak.soak`).
"""

from .run import run_scenario

__all__ = ["run_scenario"]
