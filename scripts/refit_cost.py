"""Time of one in-loop refit of the three GPs: `python scripts/refit_cost.py`.

The loop refits every `SimConfig.refit_every` new rows (every 10 % of growth once the data are
large): a warm start from the previous models, with `FIT_RESTARTS` fresh starts while the data are
new and without them later (`rhalc_viz/sim/learning.py`, `FRESH_UNTIL`). This times both, on rows of
the true car with random admissible inputs and the default observation noise, at N = 75, 150 and
300 (300 = the default `--max-data` bound), warm-started from the models fitted 10 rows earlier.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from rhalc_viz.models.dynamics import FIT_RESTARTS, DynamicsModels, random_dataset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    print(f"one refit of GP_x, GP_y, GP_theta, median (max) ms over {args.repeats} datasets")
    print(f"  {'N':>5}  {f'warm + {FIT_RESTARTS} fresh':>18}  {'warm only':>14}")
    for n in (75, 150, 300):
        times = {FIT_RESTARTS: [], 0: []}
        for r in range(args.repeats):
            data = random_dataset(np.random.default_rng(r), n, noise_std=1e-3)
            warm = DynamicsModels.fit(data.subset(np.arange(n - 10)), seed=r)
            for restarts, out in times.items():
                t0 = time.perf_counter()
                DynamicsModels.fit(data, init=warm, restarts=restarts, seed=r + 1)
                out.append(time.perf_counter() - t0)
        cells = [f"{1e3 * np.median(t):6.0f} ({1e3 * np.max(t):4.0f})" for t in times.values()]
        print(f"  {n:5d}  {cells[0]:>18}  {cells[1]:>14}")


if __name__ == "__main__":
    main()
