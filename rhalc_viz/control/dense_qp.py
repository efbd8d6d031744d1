"""The SCP subproblem (see `qp`) solved by DAQP, a dense dual active-set solver, before any IPM.

Why DAQP (scripts/qp_solvers.py: NativeQP's subproblems recorded in Controller.plan on the benchmark's
problems at H = 5, 20, 30 and in a closed loop at H = 5, replayed with one BLAS thread): the
subproblems are small and dense (2H variables, 3H trust rows, 4H-6H penalised rows) and consecutive
ones share most of their active set. Warm-started from the previous working set DAQP needs ~3
iterations on the closed-loop problems at H = 5 (24 cold), and its point solves the final active
set's KKT system exactly: with the KKT check below it agrees with NativeQP's du to 1e-7 wherever the
optimum is unique (rhalc, tracking: 100 %, except 1 % at H = 30 where NativeQP's replay disagrees
with its own record as often) and matches its objective where P is singular (OED, where du is not
unique). Raw solver calls (building the arrays + the slack-free solve, no certificate), medians: DAQP
25-61 us at H = 5, 89-334 us at H = 20, 215-1015 us at H = 30; PIQP (an IPM) 2-5x that, and it stops
at a tolerance (du within 1e-7 of NativeQP's on only 77-99 %); quadprog ~2x at H = 5, 1-6x at H = 20,
30, no warm start, and it refuses OED's singular P; ProxQP 4-13x at H = 5, wrongly "infeasible" at
its default tolerance, and seconds per infeasible problem. DenseQP as a whole: 62-137 us at H = 5,
142-699 us at H = 20, 279-1969 us at H = 30, against NativeQP's 110-624, 163-4600 and 286-10881 us
(one run on a shared 2-core machine; NativeQP's times varied up to 2x between runs).

Two stages. (1) The slack-free problem (G du <= h as hard rows): if it is feasible and its
multipliers on the G rows are all <= tau, it is also the optimum of the penalised problem (exact
penalty) with s = 0: 99.7 % of the closed-loop subproblems, 94-100 % of the benchmark's at H = 5, 20
and 73 % (rhalc) to 95 % at H = 30. DAQP's point and multipliers are checked against the KKT
conditions with `_polish`'s tolerances (`_kkt_ok`); if that fails, `warm_polish` / `polish` certify
DAQP's active set. (2) Otherwise (infeasible, or a multiplier > tau) the slack form goes to `NativeQP`
(Clarabel + polish). These are the hard subproblems (many rows violated, degenerate, tau = 1e6): DAQP
on the slack form (s as variables with a Hessian block of 1e-6..1) needed 60-860 iterations and
cycled on up to 80 % of them (8-30 ms each); HiGHS' QP solver and PIQP + polish took ~10 ms and did
not always succeed; NativeQP took ~12 ms and solved all of them.

Statuses as `NativeQP`: a certified point is "Solved" (the optimum to ~1e-9), an uncertified optimum
is "AlmostSolved", a failure gives NaN du / s and a non-ok status, NaN/inf data give "InvalidData",
and wrong shapes raise ValueError.
"""

from __future__ import annotations

import functools
import time

import daqp
import numpy as np

from ._polish import _POLISH_TOL_D, _POLISH_TOL_P, ActiveSetQP, polish, warm_polish
from .engine import kernels
from .qp import NativeQP, QPData, QPResult, _check_shapes, _dpotrf, _expected_shapes, _failed, _finish, _usable

_PRIMAL_TOL = 1e-10
"""DAQP's primal tolerance. Its default (1e-6) leaves inactive rows violated by up to 1e-6, which the
KKT check (1e-9 of 1 + |bound|) rejects; 1e-10 costs no measurable time."""


class DenseQP:
    """The subproblem solved by DAQP (see the module docstring), with the same interface as `NativeQP`.

    Warm start: DAQP starts from the previous slack-free solution's working set (3 instead of 24
    iterations on the captured closed-loop problems at H = 5), only when P is positive definite, as in
    NativeQP: then the optimum is unique and the warm start changes the iterations, not the answer.
    (With a singular P, OED mode, it would save 10-45 % of the time at H = 5..30, but land on other
    points of the optimal face, their objective up to 8e-9 relative above the cold solve's, which is
    within 2e-11 of NativeQP's where certified.) The slack form's `NativeQP` has its own warm start.
    """

    def __init__(self, n_du: int, n_quad: int, n_trust: int, n_pen: int, compiled: bool = True) -> None:
        self.shape = (n_du, n_quad, n_trust, n_pen)
        self._kernels = kernels() if compiled else None
        """The compiled assembly and KKT check (`_kernels.qp_assemble`, `kkt_ok`), or None: numpy's."""
        self._expected = _expected_shapes(self.shape)
        n, nt, m = n_du, n_trust, n_pen
        # DAQP's rows: simple bounds on du, then A = [T; G] with lower bounds [-rho; -inf].
        # M = [I; A] (A is a view into it) for the KKT check.
        self._M = np.vstack((np.eye(n), np.zeros((nt + m, n))))
        self._A = self._M[n:]
        self._bu = np.zeros(n + nt + m)
        self._bl = np.full(n + nt + m, -np.inf)
        self._sense = None
        self._slack_qp = None
        self.iterations = 0
        """DAQP iterations of the last solve (plus Clarabel's, if the slack form was needed)."""
        self.polished = False
        """Whether the last solution passed a KKT certificate."""
        self.warm = False
        """Whether the last solution came from a warm start (DAQP from the previous working set, or the
        slack form's NativeQP from its previous active set)."""
        self.warm_start = True
        """Use the warm starts (only when P is positive definite)."""
        self.slack_form = False
        """Whether the last solve needed the slack form."""

    def solve(self, data: QPData) -> QPResult:
        t0 = time.perf_counter()
        _check_shapes(data, self._expected)
        n, _, nt, m = self.shape
        A, bu, bl = self._A, self._bu, self._bl
        k = self._kernels
        if k is not None:
            f = functools.partial(np.ascontiguousarray, dtype=float)  # what the kernel was compiled for
            P, q, finite = k.qp_assemble(f(data.W), f(data.w0), f(data.c), f(data.lb), f(data.ub), f(data.T),
                                         float(data.rho), f(data.G), f(data.h), A, bu, bl)
            usable = finite and _usable(data)
        else:
            W = data.W
            with np.errstate(all="ignore"):  # non-finite data are caught just below
                P = 2.0 * (W.T @ W)
                q = 2.0 * (W.T @ data.w0) + data.c
            A[:nt] = data.T
            A[nt:] = data.G
            bu[:n] = data.ub
            bl[:n] = data.lb
            bu[n : n + nt] = data.rho
            bl[n : n + nt] = -data.rho
            bu[n + nt :] = data.h
            usable = _usable(data, P, q, A, bu, bl[:n])
        if not usable:
            return _failed(self.shape, "InvalidData", t0)
        tau = float(data.tau)
        sense = self._sense if self.warm_start and _dpotrf(P)[1] == 0 else None
        x, _, flag, info = daqp.solve(P, q, A, bu, bl, sense, primal_tol=_PRIMAL_TOL)
        lam = info["lam"]
        self.iterations = info["iterations"]
        self.warm = sense is not None
        if flag == 1:  # the next warm start; DAQP's sense bits: 1 = active, 2 = at the lower bound
            self._sense = ((lam != 0) + 2 * (lam < 0)).astype(np.int32)
        optimal = flag == 1 and np.isfinite(x).all()
        self.slack_form = not (optimal and (m == 0 or lam[n + nt :].max() <= tau))
        if self.slack_form:
            return self._solve_slack(data, t0)
        s = np.maximum(A[nt:] @ x - data.h, 0.0)
        if self._kkt_ok(P, q, x, lam, tau):
            polished = (x, s)
        else:
            qp = self._active_set_qp(data, P, q)
            z = self._z(lam[:n], lam[n : n + nt], lam[n + nt :])
            polished = warm_polish(qp, z > 0, np.zeros_like(z, dtype=bool)) or polish(qp, x, np.zeros(m), z)
        self.polished = polished is not None
        return _finish("Solved", polished, (x, s), self.shape, t0)

    def _solve_slack(self, data: QPData, t0: float) -> QPResult:
        """The slack form, by NativeQP (Clarabel + polish; see the module docstring)."""
        if self._slack_qp is None:
            self._slack_qp = NativeQP(*self.shape)
        native = self._slack_qp
        native.warm_start = self.warm_start
        r = native.solve(data)
        self.iterations += native.iterations
        self.warm, self.polished = native.warm, native.polished
        return QPResult(r.du, r.s, r.status, time.perf_counter() - t0)

    def _kkt_ok(self, P, q, x, lam, tau: float) -> bool:
        """The KKT conditions of DAQP's slack-free optimum (x, lam) as an optimum of the penalised
        problem with s = 0, with `_polish`'s tolerances (rows to 1e-9 of 1 + |bound|, stationarity and
        multipliers to 1e-12 of max(1, tau, |q|)): primal feasibility; lam > 0 only on a row at its
        upper, lam < 0 only at its lower bound; G-row multipliers in [0, tau] (the slacks' multipliers
        tau - lam_G >= 0); stationarity P x + q + [I; T; G]^T lam = 0.

        The conditions `warm_polish` checks, but on DAQP's own point instead of a re-solve of its
        active set: measured at H = 5, warm_polish took ~50-90 us, this check ~20 us, DAQP ~7 us."""
        n, nt = self.shape[0], self.shape[2]
        M, bu, bl = self._M, self._bu, self._bl
        if self._kernels is not None:
            return self._kernels.kkt_ok(P, q, self._A, x, lam, bu, bl, nt, tau, _POLISH_TOL_P, _POLISH_TOL_D)
        r = M @ x
        tol_u = _POLISH_TOL_P * (1.0 + np.abs(bu))
        tol_l = _POLISH_TOL_P * (1.0 + np.abs(bl))  # inf for the G rows' -inf: no lower bound
        slack_u, slack_l = bu - r, r - bl
        primal = (slack_u >= -tol_u).all() and (slack_l >= -tol_l).all()
        if not (primal and ((lam <= 0) | (slack_u <= tol_u)).all() and ((lam >= 0) | (slack_l <= tol_l)).all()):
            return False
        tol_d = _POLISH_TOL_D * max(1.0, tau, np.abs(q).max())
        lam_g = lam[n + nt :]
        if lam_g.size and (lam_g.min() < -tol_d or lam_g.max() > tau + tol_d):
            return False
        return bool(np.abs(P @ x + q + M.T @ lam).max() <= tol_d)

    def _active_set_qp(self, data: QPData, P, q) -> ActiveSetQP:
        """The subproblem in `_polish`'s form, rows [du <= ub; -du <= -lb; T du <= rho; -T du <= rho;
        G du <= h] as in NativeQP."""
        n = self.shape[0]
        C = np.vstack((np.eye(n), -np.eye(n), data.T, -data.T, data.G))
        rho = np.full(2 * data.T.shape[0], float(data.rho))
        bC = np.concatenate((data.ub, -data.lb, rho, data.h))
        return ActiveSetQP(P, q, C, bC, C.shape[0] - data.G.shape[0], float(data.tau))

    @staticmethod
    def _z(lam_box, lam_T, lam_G) -> np.ndarray:
        """DAQP's signed multipliers (negative = lower bound) as ActiveSetQP's one-sided ones (>= 0)."""
        return np.concatenate((np.maximum(lam_box, 0), np.maximum(-lam_box, 0), np.maximum(lam_T, 0),
                               np.maximum(-lam_T, 0), np.maximum(lam_G, 0)))
