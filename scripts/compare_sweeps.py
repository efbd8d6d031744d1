"""Table I and learning safety of two sweeps of one study, paired by cell and seed:
`python scripts/compare_sweeps.py BEFORE AFTER`.

A code change that can move results is checked by running the same study before and after it
(a `git worktree` of the commit before, e.g. `python app.py sweep --grid-file STUDY --out BEFORE`
there) and comparing the two output folders. For every cell, GP and Table I error it prints the
means, the paired difference with its 95 % t-interval, whether that interval lies within +-25 % of
the before mean, and the share of seeds where after is lower; then the learning runs with a crash.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rhalc_viz.experiments.stats import GPS, METRICS, safety_block
from rhalc_viz.experiments.sweep.report import metric_block, versus
from rhalc_viz.sim.metrics import RunMetrics

TOLERANCE = 0.25
"""The paired difference's interval must lie within this fraction of the before mean."""


def runs(folder: Path) -> dict[tuple[str, str], dict]:
    """{(cell, seed folder): metrics} of a sweep's output folder."""
    return {(str(p.parent.parent.relative_to(folder / "runs")), p.parent.name): RunMetrics.from_dict(json.loads(p.read_text()))
            for p in sorted((folder / "runs").glob("**/seed*/metrics.json"))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    args = ap.parse_args()
    before, after = runs(args.before), runs(args.after)
    for cell in sorted({c for c, _ in before}):
        keys = sorted((k for k in before if k[0] == cell and k in after), key=lambda k: int(k[1][4:]))
        if not keys:
            continue
        print(f"{cell}: {len(keys)} paired seeds")
        print(f"  {'GP':8s} {'error':5s} {'before':>8s} {'after':>8s}  paired difference [95 %]       "
              f"within {TOLERANCE:.0%}  after lower")
        before_block = metric_block([before[k] for k in keys])
        after_block = metric_block([after[k] for k in keys])
        differences = versus(after_block, before_block)
        for gp in GPS:
            for metric in METRICS:
                name = f"model_quality.{gp}.{metric}"
                mean, d = before_block[name]["mean"], differences[name]
                if mean is None or d["diff"]["lo"] is None:
                    continue
                lo, hi = d["diff"]["lo"], d["diff"]["hi"]
                within = max(abs(lo), abs(hi)) <= TOLERANCE * mean
                print(f"  {gp:8s} {metric:5s} {mean:8.4f} {after_block[name]['mean']:8.4f}  "
                      f"{d['diff']['mean']:+.4f} [{lo:+.4f}, {hi:+.4f}]  {'yes' if within else 'NO':>9s}  "
                      f"{d['lower'] / d['pairs']:10.2f}")
        for name, ms in (("before", before), ("after", after)):
            s = safety_block([ms[k] for k in keys])
            print(f"  {name}: learning runs with a crash {s['runs_with_crash']}/{s['runs']}")


if __name__ == "__main__":
    main()
