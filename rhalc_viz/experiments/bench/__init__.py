"""`app.py bench`: per-step time of the SCP controller by mode, QP backend, horizon and data size,
with IPOPT (through CasADi) as a peer on the same nonconvex problems.

How the problems are made (everything seeded; `problems`):

* Closed-loop runs of the package's own scenarios record the arguments of every
  `Controller.plan` call (state, ControllerConfig, track, s_hint, previous plan):
  `online-al` on upenn gives the RHALC problems (learning phase, gamma 10) and the tracking
  problems (the first racing steps after learning, gamma 0); `oed` with 125 learning steps gives
  the OED problems (area box, gamma 10). A seeded random subset of those calls is benchmarked.
* Data size N: a problem's models are the run's models of that moment with their training set
  cut down or extended to N rows of the same run (`Problem.data_rows`), conditioned with the
  hyperparameters the run had fitted by then.
* Warm start: the captured previous plan, shifted by one step (as the controller does), for every
  backend and for IPOPT alike. For H != 5 the shifted 5-step plan is truncated or padded by
  repeating its last input (passed as `guess`). When the run had no previous plan (a phase start)
  every solver gets the controller's own start. On a track the controller also rolls out its
  pure-pursuit start and its `second_start` policy picks one start or runs from both. IPOPT runs
  from exactly the starts the SCP runs from, each with the same penalised rows (speed bounds,
  track half-planes at that start's nominal positions, or the OED box): they are read off
  `Controller.plan` itself with a probe in place of its SCP loop (`scp`), and the lower merit is kept.
* Objectives are compared through the controller's merit phi (`Controller._evaluate` +
  `set_constraints`): the SCP's `plan.merit`, and phi at IPOPT's inputs with its start's rows.

The capture runs use kappa = 0 (the paper's formulation, which the IPOPT peer models); on the track
modes a `native-kappa` row solves the same problems with the default uncertainty margins (kappa =
DEFAULT_KAPPA), to show what the margins cost per step.

Each problem is solved by the SCP backends and by IPOPT back to back (the order rotates from
problem to problem) so that load from other processes hits all of them alike (`solves`).

Modules: `problems` (capture), `scp` (the SCP probe and timing), `ipopt` (the IPOPT peer; imports
casadi only when a peer is built), `solves` (settings and the interleaved solves), `stats` (the
rows), `report` (the table and the targets), `driver` (the command).
"""

from .driver import BlasNote, bench, limit_and_describe_blas
from .ipopt import IPOPT_OPTIONS, IpoptPeer, IpoptResult, IpoptSolve, casadi_available, time_ipopt
from .problems import (
    H_CAPTURE,
    MODES,
    OED_STEPS,
    RACING_STEPS,
    RUN_ROWS,
    CapturedRun,
    ModelCache,
    PlanArgs,
    PlanCall,
    Problem,
    capture_problems,
    capture_run,
    sample_problems,
)
from .report import format_table, summarize
from .scp import KAPPA_SOLVER, SCP_BACKENDS, PreparedStarts, Start, TimedPlan, merit_at, prepared_starts, time_scp
from .solves import H_SIZES, N_FOR_H, N_SIZES, BenchRows, BenchSettings, RowGroup, bench_rows, count_solves, run_config
from .stats import ROW_KEYS, Record, rows_for

__all__ = [
    "BenchRows",
    "BenchSettings",
    "BlasNote",
    "CapturedRun",
    "H_CAPTURE",
    "H_SIZES",
    "IPOPT_OPTIONS",
    "IpoptPeer",
    "IpoptResult",
    "IpoptSolve",
    "KAPPA_SOLVER",
    "MODES",
    "ModelCache",
    "N_FOR_H",
    "N_SIZES",
    "OED_STEPS",
    "PlanArgs",
    "PlanCall",
    "PreparedStarts",
    "Problem",
    "RACING_STEPS",
    "ROW_KEYS",
    "RUN_ROWS",
    "Record",
    "RowGroup",
    "SCP_BACKENDS",
    "Start",
    "TimedPlan",
    "bench",
    "bench_rows",
    "capture_problems",
    "capture_run",
    "casadi_available",
    "count_solves",
    "format_table",
    "limit_and_describe_blas",
    "merit_at",
    "prepared_starts",
    "rows_for",
    "run_config",
    "sample_problems",
    "summarize",
    "time_ipopt",
    "time_scp",
]
