"""The IPOPT peer (through CasADi, the optional extra `bench`): the controller's nonconvex problem
solved by an interior-point method from the same starts as the SCP, for the objective gap.

Importing this module does not import casadi; building an `IpoptPeer` does."""

from __future__ import annotations

import dataclasses
import importlib.util
import time

import numpy as np

from ...control.controller import Start, StepProblem
from ...models.dynamics import DynamicsModels
from ...models.gp import se_kernel

IPOPT_OPTIONS = {
    "ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False,
    "ipopt.linear_solver": "mumps", "ipopt.hessian_approximation": "exact",
    # The default relaxation (1e-8) lets the penalty slacks go slightly negative, which
    # understates the objective by tau * slack.
    "ipopt.bound_relax_factor": 0.0,
    # Gradient-based scaling divides the objective by ~1e4 because of the 1e6 penalty on the
    # slacks, which makes tol meaningless for the tracking and information terms.
    "ipopt.nlp_scaling_method": "none",
    "ipopt.tol": 1e-8, "ipopt.acceptable_tol": 1e-6, "ipopt.max_iter": 300,
}
_GP_INPUTS = (("x", 4), ("y", 4), ("th", 2))
"""The peer's short GP names (gp_x, gp_y, gp_theta, in `DynamicsModels` order) and input dimensions."""


def casadi_available() -> bool:
    return importlib.util.find_spec("casadi") is not None


@dataclasses.dataclass(frozen=True, eq=False)
class IpoptResult:
    """One IPOPT solve from one start."""

    inputs: np.ndarray
    """(H, 2) inputs, clipped to the input box."""
    objective: float
    """IPOPT's objective: the merit phi at `inputs` (slacks at their optimum), to its tolerance."""
    iterations: int
    status: str
    """IPOPT's return status."""
    success: bool


def _logdet_function(H: int):
    """log det of an H x H SPD matrix by an LDL^T factorisation written in SX (no sqrt); called
    from the MX graph so that the small dense algebra is scalar code and the rest stays matrix ops."""
    import casadi as ca

    A = ca.SX.sym("A", H, H)
    L = [[None] * H for _ in range(H)]
    D = [None] * H
    for j in range(H):
        d = A[j, j]
        for k in range(j):
            d -= L[j][k] * L[j][k] * D[k]
        D[j] = d
        for i in range(j + 1, H):
            t = A[i, j]
            for k in range(j):
                t -= L[i][k] * L[j][k] * D[k]
            L[i][j] = t / d
    return ca.Function(f"logdet{H}", [A], [sum(ca.log(d) for d in D)])


class _Parameters:
    """The NLP's parameters: named CasADi symbols, stacked into one vector p in a fixed order."""

    def __init__(self) -> None:
        self._syms: list[tuple[str, object, object]] = []

    def add(self, name: str, rows: int = 1, cols: int = 1, upper: bool = False):
        """A rows x cols parameter; `upper`: an upper-triangular square one that holds its nonzeros only."""
        import casadi as ca

        if not upper:
            self._syms.append((name, (rows, cols), ca.MX.sym(name, rows, cols)))
            return self._syms[-1][2]
        sparsity = ca.Sparsity.upper(rows)
        self._syms.append((name, "nonzeros", ca.MX.sym(name, sparsity.nnz())))
        return ca.MX(sparsity, self._syms[-1][2])

    def vector(self):
        import casadi as ca

        return ca.vertcat(*[ca.vec(s) for _, _, s in self._syms])

    def values(self, vals: dict) -> np.ndarray:
        """p for numeric `vals` by name (matrices column-major, as `casadi.vec` stacks them)."""
        return np.concatenate([
            vals[name] if shape == "nonzeros"
            else np.reshape(np.asarray(vals[name], float), shape, order="C").ravel(order="F")
            for name, shape, _ in self._syms
        ])


def _gp_terms(gp: dict, Xq, logdet):
    """The GP's posterior mean at the H query rows Xq and, with `logdet`, the entropy
    log det(Sigma(Xq) + sn2 I), Sigma = Kss - Ksx K^-1 Kxs (RW2006 eq. 2.26)."""
    import casadi as ca

    H, N = Xq.shape[0], gp["Z"].shape[0]
    Zq = Xq * ca.repmat(gp["inv_l"], H, 1)
    sq = ca.sum2(Zq * Zq)
    # the expansion of `sq_dist`, written in MX
    Ksx = se_kernel(ca.repmat(sq, 1, N) - 2 * ca.mtimes(Zq, gp["Z"].T) + ca.repmat(gp["sq"], H, 1), gp["sf2"], ca.exp)
    mean = ca.mtimes(Ksx, gp["alpha"])
    if logdet is None:
        return mean, 0
    Kss = se_kernel(ca.repmat(sq, 1, H) - 2 * ca.mtimes(Zq, Zq.T) + ca.repmat(sq.T, H, 1), gp["sf2"], ca.exp)
    Vt = ca.mtimes(Ksx, gp["LinvT"])
    A = Kss - ca.mtimes(Vt, Vt.T)
    A = 0.5 * (A + A.T) + gp["sn2"] * ca.DM.eye(H)
    return mean, logdet(A)


class IpoptPeer:
    """The controller's nonconvex problem for one (mode, H, N, rows) shape, solved by IPOPT.

    Decision variables: the H inputs and one slack per penalised row. Objective: J (tracking and
    rhalc) minus gamma times the three exact entropies log det(Sigma_g(X_h) + sn2 I) (rhalc, oed),
    plus tau * sum(slacks); the rows g(U) - s <= 0 are the controller's speed bounds, track
    half-planes or OED box. Single shooting: the GP-mean rollout is written out as in
    `Controller.rollout`. All data (GP training inputs, alpha, L^-1, hyperparameters, state,
    reference, rows) are parameters, so one build serves every problem of that shape.
    """

    def __init__(self, mode: str, H: int, N: int, n_pen: int) -> None:
        import casadi as ca

        t0 = time.perf_counter()
        self.H, self.n_pen = H, n_pen
        self.info = mode in ("rhalc", "oed")
        self.cost = mode in ("rhalc", "tracking")
        par = self._params = _Parameters()
        # Z: training inputs / length scales, sq: |z_n|^2; (L^-1)^T is upper triangular: a sparse
        # parameter halves the N^2 H work per pass
        gps = {g: dict(Z=par.add(f"Z_{g}", N, d), sq=par.add(f"sq_{g}", 1, N), inv_l=par.add(f"il_{g}", 1, d),
                       alpha=par.add(f"alpha_{g}", N),
                       LinvT=par.add(f"LinvT_{g}", N, N, upper=True) if self.info else None,
                       sf2=par.add(f"sf2_{g}"), sn2=par.add(f"sn2_{g}")) for g, d in _GP_INPUTS}
        # mid: 1 for the mid-speed GP inputs, 0 for the paper's (`feature_speed`)
        step = dict(x0=par.add("x0", 4), ref=par.add("ref", H, 2), q=par.add("q", 1, 2), r=par.add("r", 1, 2),
                    Mv=par.add("Mv", n_pen, H), Mp=par.add("Mp", n_pen, 2 * H), e=par.add("e", n_pen),
                    gamma=par.add("gamma"), dt=par.add("dt"), mid=par.add("mid"), tau=par.add("tau"))
        w = ca.MX.sym("w", 2 * H + n_pen)
        f, g = self._nlp(w, gps, step)
        self.solver = ca.nlpsol(f"ipopt_{mode}_{H}_{N}", "ipopt", {"x": w, "p": par.vector(), "f": f, "g": g},
                                IPOPT_OPTIONS)
        self._gp_values: dict[DynamicsModels, dict] = {}
        self.build_seconds = time.perf_counter() - t0

    def _nlp(self, w, gps: dict, step: dict):
        """The objective f(w) and the rows g(w) <= 0, w = (u_1 .. u_H, slacks), through the
        GP-mean rollout of `Controller.rollout` (paper eqs. 10-11) in MX."""
        import casadi as ca

        H, x0, dt = self.H, step["x0"], step["dt"]
        U = ca.reshape(w[: 2 * H], 2, H).T  # rows (a_k, alpha_k)
        s = w[2 * H :]
        a, al = U[:, 0], U[:, 1]
        strict = ca.DM(np.tril(np.ones((H, H)), -1))
        incl = ca.DM(np.tril(np.ones((H, H))))
        v_in = x0[3] + dt * ca.mtimes(strict, a)  # v_0 .. v_{H-1}
        v_gp = v_in + step["mid"] * 0.5 * dt * a
        logdet = _logdet_function(H) if self.info else None
        dth, ent_th = _gp_terms(gps["th"], ca.horzcat(v_gp, al), logdet)
        theta_in = x0[2] + ca.mtimes(strict, dth)
        xp = ca.horzcat(ca.cos(theta_in), ca.sin(theta_in), v_gp, al)
        dx, ent_x = _gp_terms(gps["x"], xp, logdet)
        dy, ent_y = _gp_terms(gps["y"], xp, logdet)
        px, py = x0[0] + ca.mtimes(incl, dx), x0[1] + ca.mtimes(incl, dy)
        v_next = x0[3] + dt * ca.mtimes(incl, a)  # v_1 .. v_H
        q, r, ref = step["q"], step["r"], step["ref"]
        f = 0
        if self.cost:
            f += ca.sum1(r[0] * a**2 + r[1] * al**2)
            f += ca.sum1(q[0] * (px - ref[:, 0]) ** 2 + q[1] * (py - ref[:, 1]) ** 2)
        if self.info:
            f -= step["gamma"] * (ent_x + ent_y + ent_th)
        f += step["tau"] * ca.sum1(s)
        pos_vec = ca.reshape(ca.horzcat(px, py).T, 2 * H, 1)  # x1, y1, x2, y2, ...
        g = ca.mtimes(step["Mv"], v_next) + ca.mtimes(step["Mp"], pos_vec) - step["e"] - s
        return f, g

    def _values(self, models: DynamicsModels) -> dict:
        """The GP parameters' values for `models` (`GP.posterior`), made once per models."""
        if models not in self._gp_values:
            vals = {}
            for (g, _), gp in zip(_GP_INPUTS, models):
                post, p = gp.posterior, gp.params
                Z = post.Zt.T
                vals.update({
                    f"Z_{g}": Z, f"sq_{g}": np.sum(Z * Z, axis=1), f"il_{g}": post.inv_l, f"alpha_{g}": post.alpha,
                    # nonzeros of the upper triangle of L^-T in column-major order = tril(L^-1) row by row
                    f"LinvT_{g}": post.Linv[np.tril_indices(gp.n)], f"sf2_{g}": p.signal_var, f"sn2_{g}": p.noise_var,
                })
            self._gp_values[models] = vals
        return self._gp_values[models]

    def solve(self, step: StepProblem, start: Start, car) -> IpoptResult:
        """IPOPT from one of the controller's starts (its inputs and violations), with its rows."""
        H, n_pen, config, rows = self.H, self.n_pen, step.config, start.rows
        vals = dict(
            self._values(step.models),
            x0=step.state, ref=np.zeros((H, 2)) if step.reference is None else step.reference,
            q=config.q_weight, r=config.r_weight, Mv=rows.Mv, Mp=rows.Mp, e=rows.e, gamma=config.info_weight,
            dt=config.dt, mid=float(step.models.input_set == "mid-speed"), tau=config.scp.penalty,
        )
        U0 = np.clip(np.asarray(start.rollout.U, float), car.u_min, car.u_max)
        # slacks start at the violations (the exact penalty of the start), a hair inside s >= 0
        x0 = np.concatenate([U0.ravel(), np.maximum(start.rollout.violation, 0.0) + 1e-6])
        lbx = np.concatenate([np.tile(car.u_min, H), np.zeros(n_pen)])
        ubx = np.concatenate([np.tile(car.u_max, H), np.full(n_pen, np.inf)])
        sol = self.solver(x0=x0, p=self._params.values(vals), lbx=lbx, ubx=ubx, lbg=-np.inf, ubg=0.0)
        stats = self.solver.stats()
        x = np.asarray(sol["x"]).ravel()
        return IpoptResult(inputs=np.clip(x[: 2 * H].reshape(H, 2), car.u_min, car.u_max), objective=float(sol["f"]),
                           iterations=int(stats.get("iter_count", -1)), status=str(stats.get("return_status", "")),
                           success=bool(stats.get("success", False)))
