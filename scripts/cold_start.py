"""Time to the first plan in a fresh process, for every mode and objective: with an empty numba
cache (a new NUMBA_CACHE_DIR per process) and with a warm one (docs/speed.md, "Cold start"); the
first plan either straight away (numba compiles what it calls, on one core) or after `warm_up`, as
the command line and the app start (on two cores where the cache is empty).

    python scripts/cold_start.py [--modes rhalc tracking oed] [--objectives logdet marginal variance none]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

CHILD = r"""
import time
t0 = time.perf_counter()
import numpy as np
from rhalc_viz.control import Controller, ControllerConfig
from rhalc_viz.models.dynamics import DynamicsModels, random_dataset
from rhalc_viz.track import Track
t1 = time.perf_counter()
models = DynamicsModels.fit(random_dataset(np.random.default_rng(0), 75, noise_std=1e-3), restarts=0)
track = Track.from_name("ucb")
f = track.frame(1.0)
state = np.array([*f.point, np.arctan2(f.tangent[1], f.tangent[0]), 0.8])
t2 = time.perf_counter()
if {warm!r}:
    from rhalc_viz.control import warm_up
    warm_up()
plan = Controller().plan(state, models, ControllerConfig(mode={mode!r}, objective={objective!r}),
                         track=None if {mode!r} == "oed" else track, s_hint=1.0)
t3 = time.perf_counter()
print(f"{{t1 - t0:.2f}} {{t3 - t2:.2f}} {{plan.status}}")
"""


def first_plan(mode: str, objective: str, cache: str, warm: bool) -> tuple[float, float, str]:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache)
    out = subprocess.run([sys.executable, "-c", CHILD.format(mode=mode, objective=objective, warm=warm)], env=env,
                         capture_output=True, text=True, check=True).stdout.split()
    return float(out[0]), float(out[1]), out[2]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--modes", nargs="+", default=["rhalc", "tracking", "oed"])
    parser.add_argument("--objectives", nargs="+", default=["logdet", "marginal", "variance", "none"])
    parser.add_argument("--no-warm-up", dest="warm_up", action="store_false",
                        help="plan straight away, without `warm_up` first")
    args = parser.parse_args()
    first = "warm_up and first plan" if args.warm_up else "first plan"
    print(f"| mode | objective | import (s) | {first}, empty cache (s) | {first}, warm cache (s) |")
    print("|---|---|---|---|---|")
    for mode in args.modes:
        for objective in args.objectives:
            with tempfile.TemporaryDirectory() as cache:
                _, cold, status = first_plan(mode, objective, cache, args.warm_up)
                imp, warm, _ = first_plan(mode, objective, cache, args.warm_up)
            print(f"| {mode} | {objective} | {imp:.2f} | {cold:.1f} | {warm:.2f} |  {status}", flush=True)


if __name__ == "__main__":
    main()
