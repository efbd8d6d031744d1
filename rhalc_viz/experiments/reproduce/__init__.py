"""`reproduce`: every scenario over many seeds in parallel, then the paper's Table I, race counts,
SCP timings, the objective ablation, the claims, and figures laid out like the paper's Figs. 2-3.

Layout of the output folder:

    DIR/runs/<scenario>[-<objective>][-<track>][-kappa<k>]/seed<s>/
                                                  one `run_scenario` each (metrics.json last) + wall.json
    DIR/table.md, DIR/table.json                  the tables (written atomically)
    DIR/fig_offline.png, DIR/fig_online.png       seed 0, paper Figs. 2 and 3
    DIR/fig_kappa.png                             the kappa ablation: crashes while learning and RMSE
    DIR/fig_calibration.png                       reliability curves of the learned models

A run whose metrics.json exists and parses is not redone; any other run folder is wiped and redone.

`reproduce` is one fixed sweep: its runs go through the sweep engine (`experiments/sweep/engine.py`:
local processes or a Dask cluster, resume, failures) and its statistics are the sweep's
(`experiments/stats.py`: t-intervals, blocks, comparisons). Modules: `study` (what is run),
`table` (table.json), `claims` (the paper's claims), `report` (table.md), `figures`, `driver` (the
command).
"""

from .driver import reproduce

__all__ = ["reproduce"]
