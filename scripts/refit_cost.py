"""Time of one in-loop refit of the three GPs: `python scripts/refit_cost.py`.

The loop refits every `SimConfig.refit_every` new rows: a warm start from the previous models
against `FIT_RESTARTS` fresh starts (`DynamicsModels.fit`). This times exactly that, on rows of the
true car with random admissible inputs and the default observation noise, at N = 75, 150 and 300
(300 = the default `--max-data` bound), warm-started from the models fitted 10 rows earlier.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from rhalc_viz.models.dynamics import FIT_RESTARTS, DynamicsModels, random_dataset  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    print(f"one refit of GP_x, GP_y, GP_theta: warm start + {FIT_RESTARTS} fresh starts "
          f"(OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')})")
    for n in (75, 150, 300):
        times = []
        for r in range(args.repeats):
            data = random_dataset(np.random.default_rng(r), n, noise_std=1e-3)
            warm = DynamicsModels.fit(data.subset(np.arange(n - 10)), seed=r)
            t0 = time.perf_counter()
            DynamicsModels.fit(data, init=warm, seed=r + 1)
            times.append(time.perf_counter() - t0)
        print(f"  N = {n:3d}: median {1e3 * np.median(times):6.0f} ms, max {1e3 * np.max(times):6.0f} ms "
              f"({args.repeats} datasets)")


if __name__ == "__main__":
    main()
