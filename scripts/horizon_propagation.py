"""Is the horizon's first-order propagation what makes its ellipses miss? `python
scripts/horizon_propagation.py RUN_FOLDER ...` grades each plan's predicted positions two ways.

Each folder is a `python app.py run` output with its replay, made with `--recalibrate-horizon false`
(so that the plans' position covariances are the controller's first-order ones, unscaled). For every
plan, from the state it was made at and with the models it was made with (the replay's models of
the step before):

- **first order**: the plan's own mean and covariance (`control.margins.position_covariance`);
- **exact moments**: the mean and covariance of the positions over `--samples` joint draws of the
  three GPs' posterior functions along each draw's own rollout (`control.sampling.sample_positions`:
  every GP error fed through the later inputs).
  This is the Gaussian that moment matching (exact moments for the SE kernel) approximates, so it
  bounds what any propagation scheme can give.

The truth is the true car driven open loop with the plan's inputs (as `Learner.grade` does). Printed
per run and phase: the share of plans whose true position lies inside the 2-sigma ellipse at k = 1..H
(calibrated: 0.865) and the mean squared Mahalanobis distance (calibrated: 2), for both, then the
mean gap from 0.865 over runs and k. If the exact moments are not better calibrated than the first
order, the misses come from the models (a systematic error the posterior does not cover), not from
the propagation.
"""

from __future__ import annotations

import argparse
import collections

import numpy as np

from horizon_calibration import graded_plans, print_grades, print_summary

from rhalc_viz.car import DT
from rhalc_viz.control.sampling import sample_positions
from rhalc_viz.models.calibration import expected_coverage, horizon_squared
from rhalc_viz.sim.replay import Replay


def exact_moments(models, state: np.ndarray, U: np.ndarray, samples: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """(H, 2) mean and (H, 2, 2) covariance of the positions over joint draws of the GPs."""
    P = sample_positions(models, state, U, DT, samples, rng)
    D = P - P.mean(axis=0)
    return P.mean(axis=0), np.einsum("shi,shj->hij", D, D) / (samples - 1)


def graded(replay: Replay, S: int, every: int, rng) -> dict[str, dict[str, list]]:
    """{phase: {"first order" | "exact moments": [z_k^2 (H,) per plan]}}."""
    out: dict[str, dict[str, list]] = collections.defaultdict(lambda: collections.defaultdict(list))
    for i, phase, plan, truth in graded_plans(replay, every):
        before = replay.frame(i - 1)  # the state and the models the plan was made with
        out[phase]["first order"].append(horizon_squared(truth, plan.states[1:, :2], plan.position_cov))
        mean, cov = exact_moments(before.models, before.state, plan.inputs, S, rng)
        out[phase]["exact moments"].append(horizon_squared(truth, mean, cov))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+")
    parser.add_argument("--samples", type=int, default=400, help="joint GP draws per plan")
    parser.add_argument("--every", type=int, default=1, help="grade every n-th plan")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    print(f"share inside the 2-sigma ellipse at k = 1..H (calibrated: {expected_coverage(2.0, 2):.3f}); "
          "mean z^2 (calibrated: 2)")
    hits: dict[tuple[str, str, str], list[np.ndarray]] = collections.defaultdict(list)
    for folder in args.folders:
        for phase, kinds in graded(Replay.load(folder), args.samples, args.every, rng).items():
            for kind, rows in kinds.items():
                hits["all", phase, kind].append(print_grades(f"{folder} {phase:9s} {kind:13s}", np.array(rows)))
    print_summary(hits)


if __name__ == "__main__":
    main()
