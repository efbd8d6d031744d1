"""How well the horizon's position ellipses hold, per run, phase and horizon step, as recorded and
with a prequential scale per step: `python scripts/horizon_calibration.py RUN_FOLDER ...`.

Each folder is a `python app.py run` output with its replay. For every recorded plan the true car is
driven open loop with the plan's inputs from the state the plan was made at (as `Learner.grade`
does), giving the squared Mahalanobis distance z_k^2 of its position at step k under the plan's
covariance. Printed per run and phase: the share of steps inside the 2-sigma ellipse at k = 1..H (a
calibrated Gaussian: 0.865) and the mean z_k^2 (calibrated: 2), first as recorded, then with each
step's covariance multiplied by a prequential scale s_k: the mean of z_k^2 / 2 over the last
`--window` earlier plans of the run (with `--prior` pseudo-observations at 1, in both directions,
so too wide ellipses shrink as too narrow ones widen), reset at each phase when `--per-phase`.
A scale is only ever fitted on plans before the one it grades.
"""

from __future__ import annotations

import argparse
import collections

import numpy as np
from scipy.stats import binom

from rhalc_viz.car import DT, X, Y, CarParams, step as car_step
from rhalc_viz.models.calibration import coverage_band, expected_coverage, horizon_squared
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


def print_grades(label: str, sq: np.ndarray, gaps: list, outside: list) -> None:
    """One line: the share of the plans' z_k^2 (n, H) inside the ellipse and their mean, per k; the
    shares' gaps from the calibrated value are added to `gaps`, and whether each k's count is outside
    its binomial 99 % band around the calibrated share to `outside`."""
    inside = (sq <= INSIDE**2).mean(axis=0)
    print(f"{label} n={len(sq):3d} inside {' '.join(f'{c:.2f}' for c in inside)}"
          f"  mean z^2 {' '.join(f'{m:.1f}' for m in sq.mean(axis=0))}")
    gaps.append(np.abs(inside - expected_coverage(INSIDE, 2)))
    target = expected_coverage(INSIDE, 2)
    low, high = binom.interval(0.99, len(sq), target)
    hits = sq <= INSIDE**2
    count = hits.sum(axis=0)
    bands = [coverage_band(h, target) for h in hits.T]
    outside.append(np.array([(count < low) | (count > high),
                             [not lo <= c <= hi for (lo, hi, _), c in zip(bands, inside)]], dtype=float))


def print_gaps(gaps: dict, outside: dict) -> None:
    print(f"\nmean |share inside - {expected_coverage(INSIDE, 2):.3f}| over runs and k (worst); the (run, k) cells"
          " outside the 99 % band of a binomial for their count of steps, and outside `coverage_band`'s (the"
          " binomial's widened by the hits' correlation over steps):")

    def counts(blocks: list) -> str:
        out = np.concatenate(blocks, axis=1)
        return f"{int(out[0].sum())}/{out.shape[1]} = {out[0].mean():.0%}, {int(out[1].sum())} = {out[1].mean():.0%}"

    for key, g in sorted(gaps.items()):
        print(f"  {' '.join(f'{k:13s}' for k in key)} {np.mean(np.concatenate(g)):.3f} ({np.max(np.concatenate(g)):.3f})"
              f"  outside {counts(outside[key])}")
    for kind in sorted({k[1] for k in outside}):
        print(f"  all phases {kind:6s} outside {counts([b for k, v in outside.items() if k[1] == kind for b in v])}")


def graded(errors, window: int, prior: float, per_phase: bool, quantile: float | None = None) -> dict[str, dict[str, np.ndarray]]:
    """{phase: {"raw": z^2 (n, H), "scaled": z^2 / s (n, H)}} with the prequential scales (the mean of
    z^2 / 2 with `prior` pseudo-observations at 1, or with `quantile` q the q-quantile of z^2 over its
    calibrated value, -2 ln(1 - q): 2 ln 2 for the median, 4 for q = 0.865, the 2-sigma ellipse's)."""
    recent: collections.deque = collections.deque(maxlen=window)
    out: dict[str, dict[str, list]] = {}
    last_phase = None
    for phase, sq in errors:
        if per_phase and phase != last_phase:
            recent.clear()
        last_phase = phase
        if recent:
            past = np.array([r for r in recent if len(r) == len(sq)])
            if not len(past):
                scale = np.ones(len(sq))
            elif quantile is not None:
                scale = np.quantile(past, quantile, axis=0) / (-2.0 * np.log1p(-quantile))
            else:
                scale = (prior + past.sum(axis=0) / 2.0) / (prior + len(past))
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
    args = parser.parse_args()
    target = expected_coverage(INSIDE, 2)
    print(f"share inside the {INSIDE:g}-sigma ellipse at k = 1..H (calibrated: {target:.3f}); mean z^2 (calibrated: 2)")
    gaps: dict[tuple[str, str], list] = collections.defaultdict(list)
    outside: dict[tuple[str, str], list] = collections.defaultdict(list)
    for folder in args.folders:
        replay = Replay.load(folder)
        for phase, e in graded(plan_errors(replay), args.window, args.prior, args.per_phase, args.quantile).items():
            for kind, sq in e.items():
                print_grades(f"{folder} {phase:9s} {kind:6s}", sq, gaps[(phase, kind)], outside[(phase, kind)])
    print_gaps(gaps, outside)


if __name__ == "__main__":
    main()
