"""How well the horizon's position ellipses hold, per run, phase and horizon step, as recorded and
with a prequential scale per step: `python scripts/horizon_calibration.py RUN_FOLDER ...`.

Each folder is a `python app.py run` output with its replay. For every recorded plan the true car is
driven open loop with the plan's inputs from the state the plan was made at (as `Learner.grade`
does), giving the squared Mahalanobis distance z_k^2 of its position at step k under the plan's
covariance. Printed per run and phase: the share of steps inside the 2-sigma ellipse at k = 1..H (a
calibrated Gaussian: 0.865) and the mean z_k^2 (calibrated: 2), first as recorded, then with each
step's covariance multiplied by a prequential scale s_k: the mean of z_k^2 / 2 over the last
`--window` earlier plans of the run (with `--prior` pseudo-observations at 1, in both directions,
so too wide ellipses shrink as too narrow ones widen), reset at each phase when `--per-phase`;
or a quantile of z_k^2 (`--quantile`, the larger of the two with `--at-least`); or with `--tracking
RATE` the loop's own scale (`HorizonScale`: the mean times a quantile tracker at that rate). A scale
is only ever fitted on plans before the one it grades. Then per phase (and per scenario with `--by-scenario`):
the runs' gaps from 0.865, the pooled share's, and the (run, k) cells outside the binomial 99 % band
for their count of steps and outside `coverage_band`'s, which allows for steps correlated in time.
"""

from __future__ import annotations

import argparse
import collections
import json
from pathlib import Path

import numpy as np
from scipy.stats import binom

from rhalc_viz.car import DT, X, Y, CarParams, step as car_step
from rhalc_viz.models.calibration import HorizonScale, coverage_band, expected_coverage, horizon_squared, step_factors
from rhalc_viz.sim.drivers import admissible
from rhalc_viz.sim.replay import Replay

INSIDE = 2.0
"""The ellipse graded: 2 sigma."""


def graded_plans(replay: Replay, every: int = 1):
    """(step index, phase, plan, the true car's positions p_1..p_H) of every `every`-th plan with a
    position covariance: the true car driven open loop with the plan's inputs from the state the plan
    was made at (as `Learner.grade` does)."""
    car = CarParams()
    for i in range(1, replay.n, every):
        frame = replay.frame(i, models=False)
        plan = frame.plan
        if plan is None or plan.position_cov is None or plan.status == "fallback":
            continue
        state = replay.frame(i - 1, models=False).state  # where the plan was made
        positions = []
        for u in plan.inputs:
            state = car_step(state, admissible(state, u, car), DT, car)
            positions.append(state[[X, Y]])
        yield i, frame.records[-1].phase, plan, np.array(positions)


def plan_errors(replay: Replay) -> list[tuple[str, np.ndarray]]:
    """(phase, z_k^2 for k = 1..H) of every plan with a position covariance, in step order."""
    return [(phase, horizon_squared(truth, plan.states[1:, :2], plan.position_cov))
            for _, phase, plan, truth in graded_plans(replay)]


def print_grades(label: str, sq: np.ndarray) -> np.ndarray:
    """One line: the share of the plans' z_k^2 (n, H) inside the ellipse and their mean, per k.
    Returns the hits (n, H)."""
    hits = sq <= INSIDE**2
    print(f"{label} n={len(sq):3d} inside {' '.join(f'{c:.2f}' for c in hits.mean(axis=0))}"
          f"  mean z^2 {' '.join(f'{m:.1f}' for m in sq.mean(axis=0))}")
    return hits


def print_summary(hits: dict[tuple[str, str, str], list[np.ndarray]]) -> None:
    """Per group of runs, phase and kind, over the runs' hits (n, H): the mean and worst gap of the runs'
    shares from the calibrated one over runs and k; the worst gap of the share pooled over the runs; and the
    (run, k) cells outside the 99 % band of a binomial for their count of steps and outside
    `coverage_band`'s (the binomial's widened by the hits' correlation over steps)."""
    target = expected_coverage(INSIDE, 2)
    print(f"\nper phase: |share inside - {target:.3f}| over runs and k, mean (worst); the pooled share's worst gap"
          " over k; the (run, k) cells outside the binomial 99 % band, and outside coverage_band's")
    total = collections.defaultdict(lambda: np.zeros(3))
    for (group, phase, kind), runs in sorted(hits.items()):
        gaps = np.concatenate([np.abs(h.mean(axis=0) - target) for h in runs])
        H = min(h.shape[1] for h in runs)
        pooled = np.concatenate([h[:, :H] for h in runs]).mean(axis=0)
        binomial = widened = cells = 0
        for h in runs:
            low, high = binom.interval(0.99, len(h), target)
            for column in h.T:
                lo, hi, _ = coverage_band(column, target)
                binomial += not low <= column.sum() <= high
                widened += not lo <= column.mean() <= hi
                cells += 1
        total[kind] += (binomial, widened, cells)
        print(f"  {group:12s} {phase:9s} {kind:6s} {gaps.mean():.3f} ({gaps.max():.3f})"
              f"  pooled {np.abs(pooled - target).max():.3f}"
              f"  outside {binomial}/{cells} = {binomial / cells:.0%}, {widened} = {widened / cells:.0%}")
    for kind, (binomial, widened, cells) in sorted(total.items()):
        print(f"  all phases {kind:6s} outside {binomial:.0f}/{cells:.0f} = {binomial / cells:.0%},"
              f" {widened:.0f} = {widened / cells:.0%}")


def graded(errors, window: int, prior: float, per_phase: bool, quantile: float | None = None,
           at_least: bool = False, rate: float | None = None) -> dict[str, dict[str, np.ndarray]]:
    """{phase: {"raw": z^2 (n, H), "scaled": z^2 / s (n, H)}} with the prequential scales (the mean of
    z^2 / 2 with `prior` pseudo-observations at 1, or with `quantile` q the q-quantile of z^2 over its
    calibrated value, -2 ln(1 - q): 2 ln 2 for the median, 4 for q = 0.865, the 2-sigma ellipse's;
    with `at_least` the larger of the two; with `rate` the loop's `HorizonScale`)."""
    recent: collections.deque = collections.deque(maxlen=window)
    tracker = HorizonScale(rate, window, prior) if rate else None
    out: dict[str, dict[str, list]] = {}
    last_phase = None
    for phase, sq in errors:
        if per_phase and phase != last_phase:
            recent.clear()
            tracker = HorizonScale(rate, window, prior) if rate else None
        last_phase = phase
        if tracker is not None:
            scale = step_factors(tracker.value, len(sq))
            tracker.add(sq)
        elif recent:
            past = np.array([r for r in recent if len(r) == len(sq)])
            if not len(past):
                scale = np.ones(len(sq))
            else:
                scale = (prior + past.sum(axis=0) / 2.0) / (prior + len(past))
                if quantile is not None:
                    by_quantile = np.quantile(past, quantile, axis=0) / (-2.0 * np.log1p(-quantile))
                    scale = np.maximum(scale, by_quantile) if at_least else by_quantile
        else:
            scale = np.ones(len(sq))
        entry = out.setdefault(phase, {"raw": [], "scaled": []})
        entry["raw"].append(sq)
        entry["scaled"].append(sq / scale)
        recent.append(sq)
    return {phase: {k: np.array(v) for k, v in e.items()} for phase, e in out.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+")
    parser.add_argument("--window", type=int, default=50)
    parser.add_argument("--prior", type=float, default=3.0)
    parser.add_argument("--per-phase", action="store_true", help="start the scales again at each phase")
    parser.add_argument("--quantile", type=float, default=None,
                        help="scale by this quantile of z^2 (0.5: the median; 0.865: the 2-sigma share), not the mean")
    parser.add_argument("--by-scenario", action="store_true", help="pool the runs of each scenario apart")
    parser.add_argument("--at-least", action="store_true", help="with --quantile: the larger of the two scales")
    parser.add_argument("--tracking", type=float, default=None, metavar="RATE",
                        help="the loop's scale (HorizonScale: the mean times a quantile tracker at this rate)")
    args = parser.parse_args()
    target = expected_coverage(INSIDE, 2)
    print(f"share inside the {INSIDE:g}-sigma ellipse at k = 1..H (calibrated: {target:.3f}); mean z^2 (calibrated: 2)")
    hits: dict[tuple[str, str, str], list[np.ndarray]] = collections.defaultdict(list)
    for folder in args.folders:
        replay = Replay.load(folder)
        group = json.loads((Path(folder) / "metrics.json").read_text())["scenario"] if args.by_scenario else "all"
        errors = plan_errors(replay)
        for phase, e in graded(errors, args.window, args.prior, args.per_phase, args.quantile, args.at_least,
                               args.tracking).items():
            for kind, sq in e.items():
                hits[group, phase, kind].append(print_grades(f"{folder} {phase:9s} {kind:6s}", sq))
    print_summary(hits)


if __name__ == "__main__":
    main()
