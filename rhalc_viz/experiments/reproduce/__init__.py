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

from ..stats import (
    T_INTERVAL,
    Comparison,
    Paired,
    calibration_block,
    compare,
    fresh_fit_block,
    paired,
    quality_block,
    safety_block,
    t_interval,
)
from ..sweep.engine import load_metrics, read_wall
from .claims import claims
from .driver import reproduce
from .figures import (
    make_calibration_figure,
    make_figures,
    make_kappa_figure,
    read_trajectory,
)
from .report import render_markdown
from .study import (
    ABLATION,
    FRESH_FIT_RESTARTS,
    GPS,
    MAIN_VARIANTS,
    METRICS,
    MODEL_TYPES,
    PAPER_INPUTS,
    SAFETY_TRACKS,
    TABLE_I,
    TRACKS,
    VARIANTS,
    kappa_list,
    reproduce_study,
    safety_variant,
    variant,
    variants,
)
from .table import PAPER_TABLE_I, SCP_PHASES, build_table, kappa_ablation

__all__ = [
    "ABLATION",
    "Comparison",
    "FRESH_FIT_RESTARTS",
    "GPS",
    "MAIN_VARIANTS",
    "METRICS",
    "MODEL_TYPES",
    "PAPER_INPUTS",
    "PAPER_TABLE_I",
    "Paired",
    "SAFETY_TRACKS",
    "SCP_PHASES",
    "TABLE_I",
    "TRACKS",
    "T_INTERVAL",
    "VARIANTS",
    "build_table",
    "calibration_block",
    "claims",
    "compare",
    "fresh_fit_block",
    "kappa_ablation",
    "kappa_list",
    "load_metrics",
    "make_calibration_figure",
    "make_figures",
    "make_kappa_figure",
    "paired",
    "quality_block",
    "read_trajectory",
    "read_wall",
    "render_markdown",
    "reproduce",
    "reproduce_study",
    "safety_block",
    "safety_variant",
    "variant",
    "t_interval",
    "variants",
]
