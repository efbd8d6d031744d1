"""How many repairs of the previous active set the native QP should try before its interior-point
solve (`control/_polish.py`, `_WARM_ROUNDS`).

Records every SCP subproblem of the benchmark's captured problems (seed 0, H = 5, N = 75; see
`rhalc_viz.experiments.bench.problems`), then solves the recorded sequences again with 0, 1, 2, 4
and 8 repair rounds, interleaved and best of three, and prints per mode the share of subproblems
solved without the IPM, the mean ms per subproblem and the largest difference in du from 0 rounds.

    python scripts/qp_warm_rounds.py
"""

from __future__ import annotations

import time

import numpy as np

from rhalc_viz.control import Controller, _polish, qp
from rhalc_viz.experiments.bench.problems import ModelCache, capture_problems
from rhalc_viz.threads import limit_blas_threads

ROUNDS = (0, 1, 2, 4, 8)


def record(problems, n: int = 75) -> list:
    """The (shape, QPData) sequence of one `Controller.plan` call per problem."""
    calls, solve = [], qp.NativeQP.solve

    def recording(self, data):
        calls.append((self.shape, data))
        return solve(self, data)

    cache = ModelCache()
    qp.NativeQP.solve = recording
    try:
        for problem in problems:
            args = problem.plan_args(5)
            Controller().plan(problem.state, cache.get(problem, n), args.config, **args.kwargs)
    finally:
        qp.NativeQP.solve = solve
    return calls


def replay(calls) -> tuple[float, float, list]:
    """(share solved from the previous active set, seconds per subproblem, du of each)."""
    solvers, warm, out = {}, 0, []
    t0 = time.perf_counter()
    for shape, data in calls:
        solver = solvers.get(shape) or solvers.setdefault(shape, qp.NativeQP(*shape))
        out.append(solver.solve(data).du)
        warm += solver.warm
    return warm / len(calls), (time.perf_counter() - t0) / len(calls), out


def main() -> None:
    limit_blas_threads(1)
    print("capturing the benchmark's problems (seed 0) ...")
    problems = capture_problems((0,), 12, racing_steps=30)
    default = _polish._WARM_ROUNDS
    for mode, group in problems.items():
        calls = record(group)
        best: dict[int, tuple] = {}
        for _ in range(3):
            for rounds in ROUNDS:
                _polish._WARM_ROUNDS = rounds
                result = replay(calls)
                if rounds not in best or result[1] < best[rounds][1]:
                    best[rounds] = result
        _polish._WARM_ROUNDS = default
        reference = best[0][2]
        print(f"\n{mode}: {len(calls)} subproblems")
        for rounds, (share, seconds, du) in best.items():
            diff = max((float(np.nanmax(np.abs(a - b))) for a, b in zip(du, reference) if a.size), default=0.0)
            print(f"  {rounds} rounds: {100 * share:5.1f} % without the IPM, {1e3 * seconds:.3f} ms per subproblem, "
                  f"max |du - du(0 rounds)| {diff:.1e}")


if __name__ == "__main__":
    main()
