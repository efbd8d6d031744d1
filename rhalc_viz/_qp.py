"""The convex SCP subproblem (paper eq. 8) as one small QP, and two ways to solve it.

Both backends solve the same problem in the perturbation du (2H) and the penalty slacks s (n_pen):

    minimise   ||W du + w0||^2 + c^T du + tau * 1^T s
    subject to lb <= du <= ub                       (input bounds and input trust region, merged)
               -rho <= T du <= rho                  (trust region on the GP-input perturbations)
               G du - s <= h,  s >= 0               (speed / track / area bounds as exact penalties)

`CvxpyQP` states it once with cvxpy Parameters (DPP: every parameter product is precomputed by
the caller into one parameter) and solves it with Clarabel. `NativeQP` assembles the same matrices
straight into Clarabel's API with a fixed sparsity pattern and only overwrites values.
"""

from __future__ import annotations

import dataclasses
import time

import clarabel
import numpy as np
from scipy import sparse

# Tight tolerances so both backends land on the same optimum to ~1e-8.
_TOL = 1e-10
_OK = {"Solved", "AlmostSolved"}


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
    """Solver status; anything but Solved/AlmostSolved means the point must not be used."""
    seconds: float

    @property
    def ok(self) -> bool:
        return self.status in _OK


def model_objective(data: QPData, du: np.ndarray, s: np.ndarray) -> float:
    """Value of the QP objective (without constants) at (du, s)."""
    r = data.W @ du + data.w0
    return float(r @ r + data.c @ du + data.tau * s.sum())


class NativeQP:
    """The subproblem assembled directly in Clarabel, sparsity fixed at construction."""

    def __init__(self, n_du: int, n_quad: int, n_trust: int, n_pen: int) -> None:
        self.shape = (n_du, n_quad, n_trust, n_pen)
        n_var = n_du + n_pen
        self._n_du, self._n_pen = n_du, n_pen
        # Rows: [du <= ub; -du <= -lb; T du <= rho; -T du <= rho; G du - s <= h; -s <= 0].
        rows_du = 2 * n_du + 2 * n_trust + n_pen
        self._rows = rows_du + n_pen
        self._A = np.zeros((self._rows, n_var))
        self._A[:n_du, :n_du] = np.eye(n_du)
        self._A[n_du : 2 * n_du, :n_du] = -np.eye(n_du)
        r = 2 * n_du + 2 * n_trust
        self._A[r : r + n_pen, n_du:] = -np.eye(n_pen)
        self._A[r + n_pen :, n_du:] = -np.eye(n_pen)
        # Fixed pattern: the whole du block of every row that can involve du, plus the slack diagonals.
        mask = np.zeros_like(self._A, dtype=bool)
        mask[:rows_du, :n_du] = True
        mask[r:, n_du:] = self._A[r:, n_du:] != 0
        self._mask_t = mask.T
        rows, cols = np.nonzero(self._mask_t)  # column-major order = CSC data order
        self._A_csc = sparse.csc_matrix(
            (np.ones(rows.size), (cols, rows)), shape=self._A.shape
        )
        iu = np.triu_indices(n_du)
        self._P_pattern = iu
        P = sparse.csc_matrix((np.ones(iu[0].size), iu), shape=(n_var, n_var))
        self._P_order = np.lexsort((iu[0], iu[1]))  # CSC order: by column, then row
        self._b = np.zeros(self._rows)
        self._q = np.zeros(n_var)
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.presolve_enable = False
        settings.input_sparse_dropzeros = False
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = _TOL
        settings.tol_ktratio = 1e-8
        self._solver = clarabel.DefaultSolver(
            P, self._q, self._A_csc, self._b, [clarabel.NonnegativeConeT(self._rows)], settings
        )

    def solve(self, data: QPData) -> QPResult:
        n_du, n_pen = self._n_du, self._n_pen
        n_trust = data.T.shape[0]
        A = self._A
        r = 2 * n_du
        A[r : r + n_trust, :n_du] = data.T
        A[r + n_trust : r + 2 * n_trust, :n_du] = -data.T
        r += 2 * n_trust
        A[r : r + n_pen, :n_du] = data.G
        b = self._b
        b[:n_du] = data.ub
        b[n_du : 2 * n_du] = -data.lb
        b[2 * n_du : 2 * n_du + 2 * n_trust] = data.rho
        b[r : r + n_pen] = data.h
        P = 2.0 * (data.W.T @ data.W)
        q = self._q
        q[:n_du] = 2.0 * (data.W.T @ data.w0) + data.c
        q[n_du:] = data.tau
        t0 = time.perf_counter()
        self._solver.update(
            P=P[self._P_pattern][self._P_order], q=q, A=A.T[self._mask_t], b=b
        )
        sol = self._solver.solve()
        seconds = time.perf_counter() - t0
        x = np.asarray(sol.x)
        return QPResult(du=x[:n_du].copy(), s=x[n_du:].copy(), status=str(sol.status), seconds=seconds)


class CvxpyQP:
    """The same subproblem stated once in cvxpy with Parameters (DPP) and solved by Clarabel."""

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
        constraints = [
            du <= p["ub"],
            -du <= -p["lb"],
            p["T"] @ du <= p["rho"],
            -(p["T"] @ du) <= p["rho"],
            p["G"] @ du - s <= p["h"],
        ]
        self.problem = cp.Problem(cp.Minimize(objective), constraints)
        assert self.problem.is_dpp()
        self._solver_opts = dict(tol_gap_abs=_TOL, tol_gap_rel=_TOL, tol_feas=_TOL, tol_ktratio=1e-8)

    def solve(self, data: QPData) -> QPResult:
        import cvxpy as cp

        for name, param in self._params.items():
            param.value = getattr(data, name)
        t0 = time.perf_counter()
        try:
            self.problem.solve(solver=cp.CLARABEL, warm_start=False, **self._solver_opts)
        except cp.error.SolverError as exc:
            return QPResult(np.zeros(self.shape[0]), np.zeros(self.shape[3]), f"SolverError: {exc}", time.perf_counter() - t0)
        seconds = time.perf_counter() - t0
        status = self.problem.status
        ok = status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and self._du.value is not None
        return QPResult(
            du=np.array(self._du.value) if ok else np.zeros(self.shape[0]),
            s=np.array(self._s.value) if ok else np.zeros(self.shape[3]),
            status="Solved" if status == cp.OPTIMAL else ("AlmostSolved" if ok else str(status)),
            seconds=seconds,
        )


BACKENDS = {"native": NativeQP, "cvxpy": CvxpyQP}
