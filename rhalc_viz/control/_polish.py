"""The active-set polish of an interior-point solution of the SCP subproblem (see `qp`'s docstring,
"Accuracy"): the rows the IPM found active define an equality-constrained QP, solved directly and
accepted only if it passes a full KKT check."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.linalg import get_lapack_funcs

# Tolerances of the polished KKT check: primal rows to 1e-9 (relative to 1 + |rhs|), stationarity and
# multiplier signs to 1e-12 of the objective scale max(1, tau, |q|). A multiplier of -eps on a row c
# moves du by at most eps |c| / lambda_min(P), so this keeps du within ~1e-8 of the optimum.
_POLISH_TOL_P = 1e-9
_POLISH_TOL_D = 1e-12
_POLISH_ROUNDS = 2
# Repairs of the previous active set before giving up on it: on the benchmark's captured problems
# (scripts/qp_warm_rounds.py) four rounds raise the share of subproblems solved without the IPM from
# 15 % to 49 % (rhalc) and from 60 % to 85 % (tracking), 0.53 to 0.46 and 0.34 to 0.28 ms per
# subproblem, the same du to 1e-12. (OED's P is singular where the curvature is clipped: no warm start.)
_WARM_ROUNDS = 4

_dgesv = get_lapack_funcs("gesv", dtype=np.float64)
_dgelsy, _dgelsy_lwork = get_lapack_funcs(("gelsy", "gelsy_lwork"), dtype=np.float64)
_LWORK: dict[tuple[int, int], int] = {}


def _lstsq(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Minimum-norm least-squares solution (LAPACK gelsy: ~3x less overhead than np.linalg.lstsq)."""
    m, n = A.shape
    lwork = _LWORK.get((m, n))
    if lwork is None:
        lwork = _LWORK[(m, n)] = int(_dgelsy_lwork(m, n, 1, 1e-12)[0]) + 1
    bb = np.zeros((max(m, n), 1))
    bb[:m, 0] = b
    _, x, _, _, info = _dgelsy(A, bb, np.zeros(n, dtype=np.int32), 1e-12, lwork)
    if info != 0:
        return np.full(n, np.nan)
    return x[:n, 0]


@dataclasses.dataclass(frozen=True, eq=False)
class ActiveSetQP:
    """The du-block of the subproblem for the polish: minimise 1/2 du^T P du + qdu^T du subject to
    C du <= bC, where the first `n_hard` rows are hard and the others are penalty rows that may be
    violated at cost tau * (C du - bC)."""

    P: np.ndarray
    qdu: np.ndarray
    C: np.ndarray
    bC: np.ndarray
    n_hard: int
    tau: float

    @property
    def tol_p(self) -> np.ndarray:
        """Primal tolerance of each row."""
        return _POLISH_TOL_P * (1.0 + np.abs(self.bC))

    def certified(self, du: np.ndarray, act, viol) -> tuple:
        """(du, s = max(0, G du - h), act, viol): the polished result."""
        return du, np.maximum(self.C[self.n_hard:] @ du - self.bC[self.n_hard:], 0.0), act, viol


def _kkt_step(qp: ActiveSetQP, act, viol, z, tol_p, cheap=False):
    """Solve the equality-constrained QP of one active set and check its KKT conditions.

    act: rows of C held as equalities (hard rows at their bound, penalty rows at g = h);
    viol: rows of C (penalty rows only) with s > 0: their multiplier is tau, they enter the objective.
    Returns (du, None) if every KKT condition holds, (None, (add, drop, over)) for a repair, or
    (None, None) if the active set gives an inconsistent system. cheap: skip the least-squares
    fallbacks for degenerate active sets (for the warm start, where a miss only costs an IPM run).
    """
    P, qdu, C, bC, n_hard, tau = qp.P, qp.qdu, qp.C, qp.bC, qp.n_hard, qp.tau
    n = P.shape[0]
    qe = qdu + tau * C[viol].sum(axis=0) if viol.any() else qdu
    tol_d = _POLISH_TOL_D * max(1.0, tau, np.abs(qe).max())
    ia = np.flatnonzero(act)
    k = ia.size
    Ca = C[ia]
    K = np.zeros((n + k, n + k))
    K[:n, :n] = P
    K[:n, n:] = Ca.T
    K[n:, :n] = Ca
    rhs = np.concatenate((-qe, bC[ia]))
    tol_r = np.concatenate((np.full(n, tol_d), tol_p[ia]))
    _, _, sol, info = _dgesv(K, rhs)
    if info != 0 or not (np.abs(K @ sol - rhs) <= tol_r).all():
        # Singular or ill-conditioned: dependent active rows (degenerate vertex) or an LP face.
        if cheap:
            return None, None
        sol = _lstsq(K, rhs)
        if not (np.abs(K @ sol - rhs) <= tol_r).all():
            return None, None
    du = sol[:n]
    lam = sol[n:]
    v = C @ du - bC
    # Rows not in `viol` must hold (active ones do, to tol_r); rows in `viol` must really be violated.
    primal_ok = (np.where(viol, -v, v) <= tol_p).all()
    is_pen = ia >= n_hard
    hi = tau + tol_d

    def lam_ok(lam):
        return k == 0 or (lam.min() >= -tol_d and (not is_pen.any() or lam[is_pen].max() <= hi))

    good = lam_ok(lam)
    if not good and not cheap:
        # With dependent active rows the multipliers are not unique: take the ones nearest the IPM's.
        za = z[ia]
        r = -(P @ du + qe)
        lam2 = za + _lstsq(Ca.T, r - Ca.T @ za)
        if np.abs(Ca.T @ lam2 - r).max() <= tol_d:
            lam = lam2
            good = lam_ok(lam)
    if good and primal_ok:
        return du, None
    add = ((v > tol_p) & ~viol) | (viol & (v < -tol_p))
    return None, (add, ia[lam < -tol_d], ia[is_pen & (lam > hi)])


def polish(qp: ActiveSetQP, du, s, z):
    """Active-set polish of an IPM solution, or None if no certified KKT point was found.

    Rows of C (du-block) are [hard rows (n_hard); penalty rows G], all of the form C du <= bC except that
    the penalty rows may be violated at cost tau * (G du - h). z are the IPM's multipliers of these rows
    (>= 0); the multipliers of s >= 0 follow from stationarity in s as tau - z_G.
    Returns (du, s, act, viol) with s = max(0, G du - h) and the certified active set, or None.
    """
    n_hard = qp.n_hard
    slack = qp.bC - qp.C @ du
    slack[n_hard:] += s
    z_s = qp.tau - z[n_hard:]
    tol_p = qp.tol_p
    big = max(1.0, qp.tau)
    tried = set()
    # Which rows count as active depends on how multipliers (objective units, up to tau) compare with
    # slacks (constraint units); try the scale of tau first, then milder ones.
    for zscale in (big, math.sqrt(big), 1.0):
        act = z > zscale * slack
        viol = np.zeros_like(act)
        viol[n_hard:] = act[n_hard:] & (z_s <= zscale * s)
        act ^= viol
        for _ in range(_POLISH_ROUNDS + 1):
            key = act.tobytes() + viol.tobytes()
            if key in tried:
                break
            tried.add(key)
            du_p, repair = _kkt_step(qp, act, viol, z, tol_p)
            if du_p is not None:
                return qp.certified(du_p, act, viol)
            if repair is None:
                break
            _repair(act, viol, repair)
    return None


def _repair(act, viol, repair) -> None:
    add, drop, over = repair
    act |= add  # violated rows become equalities (a "violated" penalty row moves to g = h)
    viol &= ~add
    act[drop] = False
    act[over] = False
    viol[over] = True


def warm_polish(qp: ActiveSetQP, act, viol):
    """Try the active set of the previous solution (SCP iterates change little) without any IPM.

    Only used when P is positive definite: then du is unique and a point passing the KKT check is the
    same optimum the IPM + polish would find.
    """
    tol_p = qp.tol_p
    z = np.zeros(act.size)
    act, viol = act.copy(), viol.copy()
    for _ in range(_WARM_ROUNDS + 1):
        du_p, repair = _kkt_step(qp, act, viol, z, tol_p, cheap=True)
        if du_p is not None:
            return qp.certified(du_p, act, viol)
        if repair is None:
            return None
        _repair(act, viol, repair)
    return None
