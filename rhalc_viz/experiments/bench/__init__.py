"""`app.py bench`: per-step time of the SCP controller by mode, QP backend, horizon and data size,
with IPOPT (through CasADi) as a peer on the same nonconvex problems.

How the problems are made (everything seeded; `problems`):

* Closed-loop runs of the package's own scenarios record the arguments of every
  `Controller.plan` call (state, ControllerConfig, track, s_hint, previous plan):
  `online-al` on upenn with 250 learning steps gives the RHALC problems (learning phase, gamma 10)
  and the tracking problems (the first racing steps after learning, gamma 0, on a fresh lap);
  `oed` with 275 learning steps gives the OED problems (area box, gamma 10). Each run collects
  300 rows, the `--max-data` bound. A seeded random subset of those calls is benchmarked.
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
* Objectives are compared through the controller's merit phi (`Controller.rollout` with the
  start's rows): the SCP's `plan.merit`, and phi at IPOPT's inputs with its start's rows.

Solvers (`scp.SCP_SOLVERS`): the native default (the controller's curvature, until converged),
`native-linear` (curvature none: the paper's linear model, for the before/after ratio in one run),
the real-time `native-rt1` / `native-rt3` (max_iterations 1 / 3), `native-soc` (the second-order
correction, track modes), cvxpy, native-kappa, and IPOPT. Rows: H = 5 at N = 25 .. 300 and
H = 5 .. 30 at N = 75, with the growth exponents time ~ N^a and ~ H^b fitted per mode and solver
(`rows.growth_fits`) and the speed targets evaluated on them (`report.TARGETS`).

The capture runs use kappa = 0 (the paper's formulation, which the IPOPT peer models); on the track
modes a `native-kappa` row solves the same problems with the default uncertainty margins (kappa =
DEFAULT_KAPPA), to show what the margins cost per step.

Each problem is solved by the SCP backends and by IPOPT back to back (the order rotates from
problem to problem) so that load from other processes hits all of them alike (`solves`).

Modules: `problems` (capture), `scp` (the SCP probe and timing), `ipopt` (the IPOPT peer; imports
casadi only when a peer is built), `solves` (settings and the interleaved solves), `rows` (the
rows), `report` (the table and the targets), `driver` (the command).
"""

from .driver import BlasNote, bench, limit_and_describe_blas
from .ipopt import (
    IPOPT_OPTIONS,
    IpoptPeer,
    IpoptResult,
    IpoptSolve,
    casadi_available,
    time_ipopt,
)
from .problems import (
    H_CAPTURE,
    MODES,
    OED_STEPS,
    ONLINE_STEPS,
    RACING_STEPS,
    RUN_ROWS,
    CapturedRun,
    ModelCache,
    PlanArgs,
    PlanCall,
    Problem,
    capture_problems,
    capture_run,
    capture_scenario,
    sample_problems,
)
from .report import (
    TARGETS,
    Target,
    TargetResult,
    evaluate_target,
    evaluate_targets,
    format_growth,
    format_table,
    summarize,
)
from .rows import ROW_KEYS, GrowthFit, Record, growth_exponent, growth_fits, rows_for
from .scp import (
    KAPPA_SOLVER,
    SCP_BACKENDS,
    SCP_SOLVERS,
    SOLVER_NAMES,
    PreparedStarts,
    SCPSolver,
    TimedPlan,
    merit_at,
    prepared_starts,
    solvers_for,
    time_scp,
)
from .solves import (
    H_SIZES,
    N_FOR_H,
    N_SIZES,
    BenchRows,
    BenchSettings,
    RowGroup,
    bench_rows,
    count_solves,
    ipopt_coverage,
    run_config,
    solver_names,
)

__all__ = [
    "bench",
    "bench_rows",
    "BenchRows",
    "BenchSettings",
    "BlasNote",
    "capture_problems",
    "capture_run",
    "capture_scenario",
    "CapturedRun",
    "casadi_available",
    "count_solves",
    "evaluate_target",
    "evaluate_targets",
    "format_growth",
    "format_table",
    "growth_exponent",
    "growth_fits",
    "GrowthFit",
    "H_CAPTURE",
    "H_SIZES",
    "ipopt_coverage",
    "IPOPT_OPTIONS",
    "IpoptPeer",
    "IpoptResult",
    "IpoptSolve",
    "KAPPA_SOLVER",
    "limit_and_describe_blas",
    "merit_at",
    "ModelCache",
    "MODES",
    "N_FOR_H",
    "N_SIZES",
    "OED_STEPS",
    "ONLINE_STEPS",
    "PlanArgs",
    "PlanCall",
    "prepared_starts",
    "PreparedStarts",
    "Problem",
    "RACING_STEPS",
    "Record",
    "ROW_KEYS",
    "RowGroup",
    "rows_for",
    "run_config",
    "RUN_ROWS",
    "sample_problems",
    "SCP_BACKENDS",
    "SCP_SOLVERS",
    "SCPSolver",
    "SOLVER_NAMES",
    "solver_names",
    "solvers_for",
    "summarize",
    "Target",
    "TargetResult",
    "TARGETS",
    "time_ipopt",
    "time_scp",
    "TimedPlan",
]
