"""Which dense QP solver should solve the SCP subproblem (`rhalc_viz.control.dense_qp`)?

Records every `NativeQP.solve` call (data and result) of `Controller.plan` on the benchmark's captured
problems (seed 0, N = 75, modes rhalc / tracking / oed, H = 5, 20, 30; see
`rhalc_viz.experiments.bench.problems`), optionally adds a pickled list of (QPData, du, s, status)
tuples recorded elsewhere (--extra), then replays each recorded sequence through every candidate, calls
one candidate at a time, each keeping its own warm start, best of `--passes` per call, and prints a
markdown table: median / p90 microseconds per subproblem (the whole Python call: building the arrays
the solver wants, the slack-free solve, the slack form when needed, and for `dense` the certificate),
the share agreeing with NativeQP's du to 1e-7 (relative to 1 + |du|), the share whose objective (slacks
eliminated) is no worse than NativeQP's to 1e-9 (relative to 1 + |f|; where P is singular, as in OED,
the optimal du need not be unique), the share not ok, and the share that needed the slack form.

Every raw candidate does the same two stages as `DenseQP`: the slack-free problem (G du <= h hard); if
it is infeasible or a G-row multiplier exceeds tau, the slack form (s as variables, Hessian block 1e-6 I),
with the same solver and no certificate. `dense` is `DenseQP` itself (DAQP + KKT check, slack form by
NativeQP), `native` is NativeQP replayed (its "slack form" column: s > 1e-9 in its solution).

    OPENBLAS_NUM_THREADS=1 python scripts/qp_solvers.py [--problems 12] [--horizons 5 20 30]
        [--cache subproblems.pkl] [--extra closed_loop_subproblems.pkl]

About 2.5 min to capture (12 problems per mode) and ~10 min to replay on one free core, most of it
ProxQP's and NativeQP's slack forms at H = 20, 30 (`--horizons 5`: ~1 min in all).
"""

from __future__ import annotations

import argparse
import os
import pickle
import sys
import time
from pathlib import Path

import numpy as np

from rhalc_viz.control import Controller, qp
from rhalc_viz.control.dense_qp import DenseQP
from rhalc_viz.threads import limit_blas_threads

HORIZONS = (5, 20, 30)
N_DATA = 75
S_REG = 1e-6
AGREE = 1e-7


def exact_objective(d: qp.QPData, du: np.ndarray) -> float:
    """The subproblem's objective with the slacks eliminated, s = max(0, G du - h - 1e-9 (1 + |h|)): rows
    count as holding within the KKT check's primal tolerance (otherwise tau = 1e6 turns a 1e-12 violation
    of a few rows into objective differences of ~1e-6, above the 1e-9 relative comparison)."""
    return qp.model_objective(d, du, np.maximum(d.G @ du - d.h - 1e-9 * (1.0 + np.abs(d.h)), 0.0))


def shape_of(d: qp.QPData) -> tuple[int, int, int, int]:
    return d.W.shape[1], d.W.shape[0], d.T.shape[0], d.G.shape[0]


# ---------------------------------------------------------------------------------------- capture


def capture(per_mode: int, horizons=HORIZONS) -> dict[tuple[str, int], list]:
    """{(mode, H): [(QPData, du, s, status), ...]} in call order, from NativeQP inside Controller.plan."""
    from rhalc_viz.experiments.bench.problems import ModelCache, capture_problems

    problems = capture_problems((0,), per_mode, racing_steps=30)
    out, solve = {}, qp.NativeQP.solve
    cache = ModelCache()
    for mode, group in problems.items():
        for H in horizons:
            calls = out[(mode, H)] = []

            def recording(self, data, calls=calls):
                r = solve(self, data)
                calls.append((data, r.du, r.s, r.status))
                return r

            qp.NativeQP.solve = recording
            try:
                for problem in group:
                    args = problem.plan_args(H)
                    # the native backend: every subproblem goes through NativeQP.solve (the dense
                    # default hands it only the slack forms)
                    Controller("native").plan(problem.state, cache.get(problem, N_DATA), args.config, **args.kwargs)
            finally:
                qp.NativeQP.solve = solve
    return out


# ------------------------------------------------------------------------------------- candidates


def _free_form(d):
    """P, q and the slack-free rows as (A = [T; G], upper, lower), bounds of du first."""
    P = 2.0 * (d.W.T @ d.W)
    q = 2.0 * (d.W.T @ d.w0) + d.c
    nt = d.T.shape[0]
    A = np.vstack((d.T, d.G))
    up = np.concatenate((d.ub, np.full(nt, d.rho), d.h))
    lo = np.concatenate((d.lb, np.full(nt, -d.rho), np.full(d.h.size, -np.inf)))
    return P, q, A, up, lo


def _slack_form(d, P, q, A, up, lo):
    """The same with s appended: H = blkdiag(P, S_REG I), rows [T 0; G -I], bounds s >= 0."""
    n, m, nt = P.shape[0], d.h.size, d.T.shape[0]
    H = np.zeros((n + m, n + m))
    H[:n, :n] = P
    H[n:, n:] = S_REG * np.eye(m)
    f = np.concatenate((q, np.full(m, d.tau)))
    A2 = np.zeros((nt + m, n + m))
    A2[:, :n] = A
    A2[nt:, n:] = -np.eye(m)
    up2 = np.concatenate((d.ub, np.full(m, np.inf), up[n:]))
    lo2 = np.concatenate((d.lb, np.zeros(m), lo[n:]))
    return H, f, A2, up2, lo2


class TwoStage:
    """Slack-free first, slack form if infeasible or a G-row multiplier > tau; `_run` is the solver."""

    slack_supported = True
    max_H = None

    def __init__(self, shape):
        self.shape = shape
        self.slack_form = False
        self._warm = {}

    def solve(self, d):
        n, _, nt, m = self.shape
        P, q, A, up, lo = _free_form(d)
        self.slack_form = False
        ok, x, lam_g = self._run(False, P, q, A, up, lo, n)
        if ok and (m == 0 or lam_g.max() <= d.tau):
            return True, x, np.zeros(m)
        self.slack_form = True
        if not self.slack_supported:
            return False, None, None
        ok, x, _ = self._run(True, *_slack_form(d, P, q, A, up, lo), n + m)
        return (True, x[:n], np.maximum(x[n:], 0.0)) if ok else (False, None, None)


class Daqp(TwoStage):
    """daqp.solve, warm-started from the previous working set of the same form (no certificate)."""

    def _run(self, slack, H, f, A, up, lo, nb):
        import daqp

        x, _, flag, info = daqp.solve(H, f, A, up, lo, self._warm.get(slack), primal_tol=1e-10, iter_limit=1000)
        lam = info["lam"]
        self._warm[slack] = ((lam != 0) + 2 * (lam < 0)).astype(np.int32) if flag == 1 else None
        return flag == 1, x, lam[nb + self.shape[2]:]


class ProxQP(TwoStage):
    """proxsuite's dense ProxQP (box constraints), tolerance 1e-9, warm start from the previous result,
    at most 300 iterations. Only run at H = 5: where the slack-free problem is infeasible it takes
    10 ms - 1.1 s to say so cold (max_iter reached at H = 30) and up to 16 s warm-started (OED, H = 20);
    its slack form is not run (counted as not ok): 0.2-1.3 s per call."""

    slack_supported = False
    max_H = 5

    def _run(self, slack, H, f, A, up, lo, nb):
        import proxsuite

        pq = proxsuite.proxqp
        solver = self._warm.get(slack)
        lo_c, up_c = np.maximum(lo[nb:], -1e20), np.minimum(up[nb:], 1e20)
        lo_b, up_b = np.maximum(lo[:nb], -1e20), np.minimum(up[:nb], 1e20)
        if solver is None:
            solver = self._warm[slack] = pq.dense.QP(nb, 0, A.shape[0], True)
            solver.settings.eps_abs = 1e-9
            solver.settings.eps_rel = 0.0
            solver.settings.max_iter = 300
            solver.settings.eps_primal_inf = 1e-9  # the default 1e-4 calls ~20 % of feasible problems infeasible
            solver.settings.initial_guess = pq.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            solver.init(H, f, None, None, A, lo_c, up_c, lo_b, up_b)
        else:
            solver.update(H, f, None, None, A, lo_c, up_c, lo_b, up_b)
        solver.solve()
        ok = solver.results.info.status == pq.PROXQP_SOLVED
        return ok, np.array(solver.results.x), np.array(solver.results.z)[self.shape[2]: A.shape[0]]


class Piqp(TwoStage):
    """PIQP's dense interior-point solver, tolerances 1e-9 (no warm start in PIQP)."""

    def _run(self, slack, H, f, A, up, lo, nb):
        import piqp

        solver = self._warm.get(slack)
        args = dict(P=H, c=f, G=np.asfortranarray(A), h_l=lo[nb:], h_u=up[nb:], x_l=lo[:nb], x_u=up[:nb])
        if solver is None:
            solver = self._warm[slack] = piqp.DenseSolver()
            solver.settings.eps_abs = solver.settings.eps_rel = 1e-9
            solver.setup(**args)
        else:
            solver.update(**args)
        ok = solver.solve() == piqp.PIQP_SOLVED
        return ok, np.array(solver.result.x), np.array(solver.result.z_u)[self.shape[2]:]


class Quadprog(TwoStage):
    """quadprog (Goldfarb-Idnani dual active set; P must be positive definite, no warm start)."""

    def _run(self, slack, H, f, A, up, lo, nb):
        import quadprog

        keep = np.isfinite(up[nb:]), np.isfinite(lo[nb:])
        Cm = np.vstack((np.eye(nb)[np.isfinite(lo[:nb])], -np.eye(nb)[np.isfinite(up[:nb])], A[keep[1]], -A[keep[0]]))
        b = np.concatenate((lo[:nb][np.isfinite(lo[:nb])], -up[:nb][np.isfinite(up[:nb])], lo[nb:][keep[1]],
                            -up[nb:][keep[0]]))
        try:
            x, _, _, _, lagr, _ = quadprog.solve_qp(H, -f, Cm.T, b, 0)
        except ValueError:  # infeasible, or P not positive definite
            return False, None, None
        return True, x, lagr[-self.shape[3]:]


class Dense:
    """rhalc_viz.control.dense_qp.DenseQP: DAQP + KKT certificate (what the controller would run)."""

    def __init__(self, shape):
        self.qp = DenseQP(*shape)

    def solve(self, d):
        r = self.qp.solve(d)
        self.slack_form = self.qp.slack_form
        return r.ok, r.du, r.s


class Native:
    """The reference itself, replayed: NativeQP (Clarabel + polish, warm start)."""

    def __init__(self, shape):
        self.qp = qp.NativeQP(*shape)
        self.slack_form = False

    def solve(self, d):
        r = self.qp.solve(d)
        self.slack_form = bool(np.any(r.s > 1e-9))
        return r.ok, r.du, r.s


CANDIDATES = {"native": Native, "dense (DAQP+KKT)": Dense, "daqp": Daqp, "proxqp": ProxQP, "piqp": Piqp,
              "quadprog": Quadprog}


# ------------------------------------------------------------------------------------------ study


def replay(calls, passes: int) -> dict[str, dict]:
    """Per candidate: per-call seconds (best over passes), agreement, failures, slack-form share."""
    H = shape_of(calls[0][0])[0] // 2
    names = [k for k, c in CANDIDATES.items() if getattr(c, "max_H", None) is None or H <= c.max_H]
    times = {name: np.full((passes, len(calls)), np.inf) for name in names}
    agree = {name: np.zeros(len(calls), dtype=bool) for name in names}
    failed = {name: np.zeros(len(calls), dtype=bool) for name in names}
    slack = {name: np.zeros(len(calls), dtype=bool) for name in names}
    no_worse = {name: np.zeros(len(calls), dtype=bool) for name in names}
    for p in range(passes):
        # One candidate at a time through the whole sequence (interleaving the calls made every small
        # solve 2-3x slower: the other solvers' work evicts the caches), the order rotating per pass.
        for name in names[p % len(names):] + names[: p % len(names)]:
            solvers = {}
            for i, (d, du_ref, _, status) in enumerate(calls):
                shape = shape_of(d)
                s = solvers.get(shape) or solvers.setdefault(shape, CANDIDATES[name](shape))
                t0 = time.perf_counter()
                ok, du, _ = s.solve(d)
                times[name][p, i] = time.perf_counter() - t0
                if p == 0:
                    failed[name][i] = not ok
                    slack[name][i] = s.slack_form
                    ref_ok = status in ("Solved", "AlmostSolved")
                    tol = AGREE * (1.0 + np.abs(du_ref).max())
                    agree[name][i] = ok and ref_ok and bool(np.abs(du - du_ref).max() <= tol)
                    if ok and ref_ok:  # objective (slacks eliminated) no worse than NativeQP's, to 1e-9
                        f, f_ref = exact_objective(d, du), exact_objective(d, du_ref)
                        no_worse[name][i] = f <= f_ref + 1e-9 * (1.0 + abs(f_ref))
    out = {}
    for name in names:
        t = times[name].min(axis=0) * 1e6
        out[name] = dict(median=float(np.median(t)), p90=float(np.percentile(t, 90)), agree=float(agree[name].mean()),
                         no_worse=float(no_worse[name].mean()), failed=float(failed[name].mean()),
                         slack=float(slack[name].mean()))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", type=int, default=12, help="benchmark problems per mode (default 12)")
    ap.add_argument("--cache", type=Path, help="pickle of the captured subproblems (read if present, else written)")
    ap.add_argument("--extra", type=Path, action="append", default=[],
                    help="a pickled list of (QPData, du, s, status) from NativeQP, added as its own row group")
    ap.add_argument("--passes", type=int, default=2, help="replays per group; the best time per call counts")
    ap.add_argument("--horizons", type=int, nargs="+", default=list(HORIZONS), help="horizons to capture (5 20 30)")
    args = ap.parse_args()
    limit_blas_threads(1)
    if args.cache is not None and args.cache.exists():
        groups = pickle.loads(args.cache.read_bytes())
    else:
        t0 = time.perf_counter()
        groups = capture(args.problems, tuple(args.horizons))
        print(f"captured {sum(map(len, groups.values()))} subproblems in {time.perf_counter() - t0:.0f} s")
        if args.cache is not None:
            args.cache.write_bytes(pickle.dumps(groups))
    for path in args.extra:
        calls = pickle.loads(path.read_bytes())
        groups[(path.stem, shape_of(calls[0][0])[0] // 2)] = calls
    print(f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}; times: whole Python call, best of "
          f"{args.passes} passes per subproblem; agree: |du - du_native| <= {AGREE:g} (1 + |du_native|)\n")
    print("| mode | H | subproblems | solver | median us | p90 us | agree du | objective <= native | not ok "
          "| slack form |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for (mode, H), calls in groups.items():
        t0 = time.perf_counter()
        rows = replay(calls, args.passes)
        print(f"{mode} H={H}: {len(calls)} subproblems replayed in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        for name, row in rows.items():
            shares = " | ".join(f"{100 * row[k]:.1f} %" for k in ("agree", "no_worse", "failed", "slack"))
            print(f"| {mode} | {H} | {len(calls)} | {name} | {row['median']:.0f} | {row['p90']:.0f} | {shares} |",
                  flush=True)


if __name__ == "__main__":
    main()
