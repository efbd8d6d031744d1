"""Experiment tooling, apart from the numerical core: one headless run (`run`), every scenario over
many seeds with the paper's tables and figures (`reproduce`), the per-step benchmark of the SCP
controller against IPOPT (`bench`), and a long online-learning run (`soak`).

Entry points: `run_scenario` (re-exported here from `run`), `reproduce.reproduce`, `bench.bench`
and `soak.soak`; each subpackage's `__init__` re-exports its public names.
"""

from .run import run_scenario

__all__ = ["run_scenario"]
