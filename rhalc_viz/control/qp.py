"""The convex SCP subproblem (paper eq. 8) as one small QP, and two of the three ways to solve it
(the default, `dense_qp.DenseQP`, solves the subproblems without violated rows by DAQP and hands the
others to `NativeQP`).

Both backends here solve the same problem in the perturbation du (2H) and the penalty slacks s (n_pen):

    minimise   ||W du + w0||^2 + c^T du + tau * 1^T s
    subject to lb <= du <= ub                       (input bounds and input trust region, merged)
               -rho <= T du <= rho                  (trust region on the GP-input perturbations)
               G du - s <= h,  s >= 0               (speed / track / area bounds as exact penalties)

`CvxpyQP` states it once with cvxpy Parameters (DPP: every parameter product is precomputed by
the caller into one parameter) and solves it with Clarabel. `NativeQP` assembles the same matrices
straight into Clarabel's API and only overwrites values between calls.

Accuracy. The penalty weight tau (1e6) makes the objective badly scaled and the captured problems are
degenerate (many weakly active rows), so an interior-point solution alone is only accurate to about
sqrt(gap): even at Clarabel tolerances of 1e-10, du was off the true optimum by up to 2e-3 on the
captured closed-loop problems. Both backends therefore finish with an active-set *polish* (`_polish.polish`):
the rows the IPM found active define an equality-constrained QP in du alone (violated penalty rows
enter the objective with weight tau), which is solved directly, and the result is accepted only
if it passes a full KKT check (primal feasibility, stationarity, multiplier signs / tau bounds,
complementarity). A polished point is the optimum to ~1e-9 and gets status "Solved"; an IPM point
that could not be certified is returned as "AlmostSolved" (usable, accurate to the IPM's tolerance);
anything else is not ok and du/s are NaN.

Invalid data (NaN/inf anywhere, rho < 0 or tau < 0) gives a not-ok result with status "InvalidData" instead of
raising, so the SCP treats it like any failed subproblem; wrong array shapes raise ValueError.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings

import clarabel
import numpy as np
from scipy import sparse
from scipy.linalg import get_lapack_funcs

from ._polish import ActiveSetQP, polish, warm_polish

_dpotrf = get_lapack_funcs("potrf", dtype=np.float64)

_OK = {"Solved", "AlmostSolved"}
_INFEASIBLE = {"PrimalInfeasible", "DualInfeasible", "AlmostPrimalInfeasible", "AlmostDualInfeasible"}
_INVALID = "InvalidData"

# Clarabel settings. Fast (every solve): default tolerances (1e-8), as the polish provides the accuracy;
# no iterative refinement (~40% of the time per iteration, no gain with the polish); static
# regularisation 1e-10 instead of 1e-8, which with tau = 1e6 perturbs the KKT system enough that LPs
# (OED mode) stall (InsufficientProgress) or need twice the iterations. Robust (second attempt, only
# when the fast solution cannot be polished): the previous tight settings, whose more accurate
# multipliers identify the active set of the hardest degenerate problems.
_FAST = dict(iterative_refinement_enable=False, static_regularization_constant=1e-10)
_ROBUST = dict(tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10, tol_ktratio=1e-8)


@dataclasses.dataclass(frozen=True)
class QPData:
    """Values of one subproblem; shapes fixed by (n_du, n_quad, n_trust, n_pen)."""

    W: np.ndarray
    """(n_quad, n_du) square-root weights of the quadratic objective."""
    w0: np.ndarray
    """(n_quad,) residual at du = 0."""
    c: np.ndarray
    """(n_du,) linear objective (the linearised information term)."""
    lb: np.ndarray
    """(n_du,) lower bound on du."""
    ub: np.ndarray
    """(n_du,) upper bound on du."""
    T: np.ndarray
    """(n_trust, n_du) GP-input perturbations as a linear map of du."""
    rho: float
    """Trust radius (infinity norm)."""
    G: np.ndarray
    """(n_pen, n_du) penalised constraint rows."""
    h: np.ndarray
    """(n_pen,) right-hand sides of the penalised rows."""
    tau: float
    """Exact-penalty weight."""


@dataclasses.dataclass(frozen=True)
class QPResult:
    """The solution of one subproblem."""

    du: np.ndarray
    s: np.ndarray
    status: str
    """Solver status; anything but Solved/AlmostSolved means the point must not be used (du, s are NaN)."""
    seconds: float
    """Wall time of the whole `solve` call (assembly, solver, polish)."""

    @property
    def ok(self) -> bool:
        return self.status in _OK


def model_objective(data: QPData, du: np.ndarray, s: np.ndarray) -> float:
    """Value of the QP objective (without constants) at (du, s)."""
    r = data.W @ du + data.w0
    return float(r @ r + data.c @ du + data.tau * s.sum())


_FIELDS = ("W", "w0", "c", "lb", "ub", "T", "G", "h")


def _expected_shapes(shape: tuple[int, int, int, int]) -> tuple:
    n_du, n_quad, n_trust, n_pen = shape
    return ((n_quad, n_du), (n_quad,), (n_du,), (n_du,), (n_du,), (n_trust, n_du), (n_pen, n_du), (n_pen,))


def _check_shapes(data: QPData, expected: tuple) -> None:
    shapes = tuple(np.shape(getattr(data, f)) for f in _FIELDS)
    if shapes != expected:
        bad = [f"{f} {got} (expected {want})" for f, got, want in zip(_FIELDS, shapes, expected) if got != want]
        raise ValueError("QPData has wrong shapes: " + ", ".join(bad))


def _usable(data: QPData, *assembled: np.ndarray) -> bool:
    """Finite data, rho >= 0 and tau >= 0. The assembled arrays contain every field, and a NaN/inf anywhere makes
    their sum non-finite (as does an overflow, which the solver could not handle either)."""
    rho, tau = float(data.rho), float(data.tau)
    if not (math.isfinite(rho) and math.isfinite(tau) and rho >= 0.0 and tau >= 0.0):
        return False
    with np.errstate(all="ignore"):
        return math.isfinite(sum(float(a.sum()) for a in assembled))


def _failed(shape, status: str, t0: float) -> QPResult:
    return QPResult(np.full(shape[0], np.nan), np.full(shape[3], np.nan), status, time.perf_counter() - t0)


def _solve_warm_first(solver, qp: ActiveSetQP, cold, t0: float) -> QPResult:
    """Either backend's solve of `qp`: first the previous solution's active set, certified on `qp`
    (only when P is positive definite, where a certified point is the unique optimum), else
    `cold()` -> (polished, fallback, status); the certified active set is kept for the next call."""
    polished = None
    if solver.warm_set is not None and solver.warm_start and _dpotrf(qp.P)[1] == 0:
        polished = warm_polish(qp, *solver.warm_set)
    solver.warm = polished is not None
    fallback, status = None, "Solved"
    if polished is None:
        polished, fallback, status = cold()
    solver.warm_set = None if polished is None else polished[2:]
    solver.polished = polished is not None
    return _finish(status, polished, fallback, solver.shape, t0)


def _finish(status: str, polished, fallback, shape, t0) -> QPResult:
    """Status mapping shared by both backends: polished -> Solved, uncertified IPM point -> AlmostSolved."""
    if polished is not None:
        return QPResult(polished[0], polished[1], "Solved", time.perf_counter() - t0)
    if fallback is not None:
        return QPResult(fallback[0], fallback[1], "AlmostSolved", time.perf_counter() - t0)
    return _failed(shape, "NumericalError" if status in _OK else status, t0)  # e.g. "Solved" but NaN x


class NativeQP:
    """The subproblem assembled directly in Clarabel, reusing one solver between calls.

    The sparsity pattern is the union of the nonzeros seen so far; the solver is (re)built when a new
    nonzero appears (in practice once per shape), which also computes Clarabel's equilibration from
    real data (Clarabel keeps the setup-time scaling across `update`, so equilibrating a placeholder
    matrix costs ~40% more iterations). Structurally zero rows of T (the step-0 GP inputs do not
    depend on du) are left out.

    Warm start: consecutive SCP subproblems often share their active set (mostly after a rejected
    step, where only rho changes), so when P is positive definite the previous solution's active set
    is tried first; if it passes the KKT check the result is the unique optimum and no IPM is run
    (about 40% of the captured closed-loop problems; a miss costs one small linear solve).
    """

    def __init__(self, n_du: int, n_quad: int, n_trust: int, n_pen: int) -> None:
        self.shape = (n_du, n_quad, n_trust, n_pen)
        self._expected = _expected_shapes(self.shape)
        self._n_du, self._n_trust, self._n_pen = n_du, n_trust, n_pen
        self._n_var = n_du + n_pen
        self._n_hard = 2 * n_du + 2 * n_trust
        n_rows = self._n_hard + 2 * n_pen
        # Dense copy of the canonical rows [du <= ub; -du <= -lb; T du <= rho; -T du <= rho; G du - s <= h; -s <= 0].
        self._A = np.zeros((n_rows, self._n_var))
        self._A[:n_du, :n_du] = np.eye(n_du)
        self._A[n_du : 2 * n_du, :n_du] = -np.eye(n_du)
        r = self._n_hard
        self._A[r : r + n_pen, n_du:] = -np.eye(n_pen)
        self._A[r + n_pen :, n_du:] = -np.eye(n_pen)
        self._b = np.zeros(n_rows)
        self._q = np.zeros(self._n_var)
        self._pat_T = np.zeros((n_trust, n_du), dtype=bool)
        self._pat_G = np.zeros((n_pen, n_du), dtype=bool)
        self._pat_P = np.zeros((n_du, n_du), dtype=bool)
        self._update_free()
        self._solver = None
        self.iterations = 0
        """IPM iterations of the last solve (both attempts, if a second one was needed)."""
        self.polished = False
        """Whether the last solution passed the KKT-checked polish."""
        self.rebuilds = 0
        """How often the Clarabel solver was (re)built."""
        self.warm = False
        """Whether the last solution came from the previous active set (no IPM run)."""
        self.warm_start = True
        """Try the previous solution's active set first (only when P is positive definite)."""
        self.warm_set = None
        """The previous certified solution's active set (`warm_polish`'s arguments), or None."""

    def _update_free(self) -> None:
        """Flat indices (into _A and P) of the T/G/P entries outside the current pattern."""
        n, nt = self._n_du, self._n_trust
        free = np.zeros(self._A.shape, dtype=bool)
        free[2 * n : 2 * n + nt, :n] = ~self._pat_T
        free[self._n_hard : self._n_hard + self._n_pen, :n] = ~self._pat_G
        self._A_free = np.flatnonzero(free)
        self._P_free = np.flatnonzero(~self._pat_P)

    def _settings(self, robust: bool) -> clarabel.DefaultSettings:
        st = clarabel.DefaultSettings()
        st.verbose = False
        st.presolve_enable = False
        st.input_sparse_dropzeros = False
        st.max_threads = 1
        for key, value in (_ROBUST if robust else _FAST).items():
            setattr(st, key, value)
        return st

    def _build(self, P: np.ndarray) -> None:
        n, nt = self._n_du, self._n_trust
        n_rows = self._A.shape[0]
        keep = np.ones(n_rows, dtype=bool)
        zero_T = ~self._pat_T.any(axis=1)
        keep[2 * n : 2 * n + nt] = ~zero_T
        keep[2 * n + nt : 2 * n + 2 * nt] = ~zero_T
        self._rows = np.flatnonzero(keep)
        mask = self._A != 0
        mask[2 * n : 2 * n + nt, :n] = self._pat_T
        mask[2 * n + nt : 2 * n + 2 * nt, :n] = self._pat_T
        mask[self._n_hard : self._n_hard + self._n_pen, :n] = self._pat_G
        mask = mask[self._rows]
        cols, rows = np.nonzero(mask.T)  # column-major = CSC data order
        self._A_flat = self._rows[rows] * self._n_var + cols
        A = sparse.csc_matrix(
            (self._A.ravel()[self._A_flat], rows, np.searchsorted(cols, np.arange(self._n_var + 1))),
            shape=mask.shape,
        )
        pcols, prows = np.nonzero(np.triu(self._pat_P).T)
        self._P_flat = prows * n + pcols
        N = self._n_var
        P_csc = sparse.csc_matrix(
            (P.ravel()[self._P_flat], prows, np.searchsorted(pcols, np.arange(N + 1))), shape=(N, N)
        )
        cones = [clarabel.NonnegativeConeT(self._rows.size)]
        self._solver = clarabel.DefaultSolver(P_csc, self._q, A, self._b[self._rows], cones, self._settings(False))
        self.rebuilds += 1

    def _run(self, robust: bool):
        """One Clarabel solve; returns (status, x, z over all canonical rows)."""
        if robust:
            self._solver.update(settings=self._settings(True))
        try:
            sol = self._solver.solve()
        finally:
            if robust:
                self._solver.update(settings=self._settings(False))
        self.iterations += sol.iterations
        z = np.zeros(self._A.shape[0])
        z[self._rows] = sol.z
        return str(sol.status), np.asarray(sol.x), z

    def solve(self, data: QPData) -> QPResult:
        t0 = time.perf_counter()
        _check_shapes(data, self._expected)
        n, nt, m = self._n_du, self._n_trust, self._n_pen
        A, b, q = self._A, self._b, self._q
        r = 2 * n
        A[r : r + nt, :n] = data.T
        A[r + nt : r + 2 * nt, :n] = -data.T
        r = self._n_hard
        A[r : r + m, :n] = data.G
        b[:n] = data.ub
        b[n : 2 * n] = -data.lb
        b[2 * n : r] = data.rho
        b[r : r + m] = data.h
        W = data.W
        with np.errstate(all="ignore"):  # non-finite data are caught just below
            P = 2.0 * (W.T @ W)
            qdu = 2.0 * (W.T @ data.w0) + data.c
        q[:n] = qdu
        q[n:] = data.tau
        if not _usable(data, A, b, q, P):
            return _failed(self.shape, _INVALID, t0)

        # Track the sparsity pattern; a new nonzero means the Clarabel solver has to be rebuilt.
        if A.ravel()[self._A_free].any() or P.ravel()[self._P_free].any():
            self._pat_T |= data.T != 0
            self._pat_G |= data.G != 0
            self._pat_P |= P != 0
            self._update_free()
            self._solver = None

        self.iterations = 0
        qp = ActiveSetQP(P, qdu, A[: r + m, :n], b[: r + m], r, float(data.tau))
        return _solve_warm_first(self, qp, lambda: self._solve_ipm(q, qp), t0)

    def _solve_ipm(self, q, qp: ActiveSetQP):
        """Clarabel (fast settings, then robust ones if needed) + polish: (polished, fallback, status)."""
        n, P = self._n_du, qp.P
        if self._solver is None:
            self._build(P)
        else:
            # Lists: Clarabel's Python binding converts them ~4x faster than numpy arrays.
            self._solver.update(
                P=P.ravel()[self._P_flat].tolist(),
                q=q.tolist(),
                A=self._A.ravel()[self._A_flat].tolist(),
                b=self._b[self._rows].tolist(),
            )
        polished = fallback = None
        for robust in (False, True):
            status, x, z = self._run(robust)
            if status in _OK and np.isfinite(x).all():
                polished = polish(qp, x[:n], x[n:], z[: qp.C.shape[0]])
                if polished is not None:
                    break
                if fallback is None:
                    fallback = (x[:n].copy(), x[n:].copy())
            elif status in _INFEASIBLE:
                break
        return polished, fallback, status


# cvxpy's failure statuses under Clarabel's names (ok ones are mapped by `_finish`).
_CVXPY_STATUS = {
    "infeasible": "PrimalInfeasible",
    "infeasible_inaccurate": "AlmostPrimalInfeasible",
    "unbounded": "DualInfeasible",
    "unbounded_inaccurate": "AlmostDualInfeasible",
    "solver_error": "NumericalError",
    "user_limit": "MaxIterations",
}


class CvxpyQP:
    """The same subproblem stated once in cvxpy with Parameters (DPP) and solved by Clarabel, with
    `NativeQP`'s warm start (the previous solution's active set, tried first when P is positive
    definite)."""

    def __init__(self, n_du: int, n_quad: int, n_trust: int, n_pen: int) -> None:
        import cvxpy as cp

        self.shape = (n_du, n_quad, n_trust, n_pen)
        self._du = cp.Variable(n_du, name="du")
        self._s = cp.Variable(n_pen, name="s", nonneg=True)
        p = self._params = {
            "W": cp.Parameter((n_quad, n_du), name="W"),
            "w0": cp.Parameter(n_quad, name="w0"),
            "c": cp.Parameter(n_du, name="c"),
            "lb": cp.Parameter(n_du, name="lb"),
            "ub": cp.Parameter(n_du, name="ub"),
            "T": cp.Parameter((n_trust, n_du), name="T"),
            "rho": cp.Parameter(nonneg=True, name="rho"),
            "G": cp.Parameter((n_pen, n_du), name="G"),
            "h": cp.Parameter(n_pen, name="h"),
            "tau": cp.Parameter(nonneg=True, name="tau"),
        }
        du, s = self._du, self._s
        objective = cp.sum_squares(p["W"] @ du + p["w0"]) + p["c"] @ du + p["tau"] * cp.sum(s)
        self._constraints = [
            du <= p["ub"],
            -du <= -p["lb"],
            p["T"] @ du <= p["rho"],
            -(p["T"] @ du) <= p["rho"],
            p["G"] @ du - s <= p["h"],
        ]
        self.problem = cp.Problem(cp.Minimize(objective), self._constraints)
        assert self.problem.is_dpp()
        # Same settings and polish as NativeQP.
        self._solver_opts = dict(_FAST)
        self._robust_opts = dict(_ROBUST)
        self._last: dict[str, np.ndarray] = {}
        self.polished = False
        self.warm = False
        """Whether the last solution came from the previous active set (no cvxpy call; as `NativeQP`)."""
        self.warm_start = True
        self.warm_set = None
        """As `NativeQP.warm_set`."""

    def solve(self, data: QPData) -> QPResult:
        t0 = time.perf_counter()
        _check_shapes(data, _expected_shapes(self.shape))
        n = self.shape[0]
        W = data.W
        with np.errstate(all="ignore"):  # non-finite data are caught just below
            P = 2.0 * (W.T @ W)
            qdu = 2.0 * (W.T @ data.w0) + data.c
        C = np.vstack([np.eye(n), -np.eye(n), data.T, -data.T, data.G])
        bC = np.concatenate([data.ub, -data.lb, np.full(2 * data.T.shape[0], float(data.rho)), data.h])
        if not _usable(data, P, qdu, C, bC):
            return _failed(self.shape, _INVALID, t0)
        qp = ActiveSetQP(P, qdu, C, bC, C.shape[0] - data.G.shape[0], float(data.tau))
        return _solve_warm_first(self, qp, lambda: self._solve_cvxpy(data, qp), t0)

    def _solve_cvxpy(self, data: QPData, qp: ActiveSetQP):
        """cvxpy + Clarabel (fast settings, then robust ones if needed) + polish: (polished, fallback, status)."""
        import cvxpy as cp

        # Assigning a Parameter runs cvxpy's validation (~30 us each); after a rejected SCP step only
        # lb, ub and rho change, so skip the unchanged ones.
        last = self._last
        for name, param in self._params.items():
            value = getattr(data, name)
            old = last.get(name)
            if old is None or not np.array_equal(old, value):
                param.value = value
                last[name] = np.copy(value)
        polished = fallback = None
        status = "NumericalError"
        for opts in (self._solver_opts, self._robust_opts):
            try:
                with warnings.catch_warnings():  # "Solution may be inaccurate": reported as the status
                    warnings.simplefilter("ignore", UserWarning)
                    self.problem.solve(solver=cp.CLARABEL, warm_start=False, **opts)
            except cp.error.SolverError as exc:
                status = f"SolverError: {exc}"
                continue
            status = _CVXPY_STATUS.get(self.problem.status, str(self.problem.status))
            if status in _INFEASIBLE:
                break
            if self.problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or self._du.value is None:
                continue
            du_ipm = np.array(self._du.value, dtype=float)
            s_ipm = np.array(self._s.value, dtype=float)
            if not (np.isfinite(du_ipm).all() and np.isfinite(s_ipm).all()):
                continue
            duals = [con.dual_value for con in self._constraints]
            if all(dv is not None for dv in duals):
                z = np.maximum(np.concatenate([np.atleast_1d(dv) for dv in duals]).astype(float), 0.0)
                polished = polish(qp, du_ipm, s_ipm, z)
                if polished is not None:
                    break
            if fallback is None:
                fallback = (du_ipm, s_ipm)
        return polished, fallback, status

