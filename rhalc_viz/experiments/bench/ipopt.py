"""The IPOPT peer (through CasADi, the optional extra `bench`): the controller's nonconvex problem
solved by an interior-point method from the same starts as the SCP, for the objective gap.

Importing this module does not import casadi; building an `IpoptPeer` does."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ...control import Controller, ControllerConfig
from ...control.controller import Start
from ...models.dynamics import DynamicsModels
from ...models.gp import se_kernel, sq_dist
from .problems import Problem
from .scp import merit_at, prepared_starts

IPOPT_OPTIONS = {
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": False,
    "ipopt.linear_solver": "mumps",
    "ipopt.hessian_approximation": "exact",
    # The default relaxation (1e-8) lets the penalty slacks go slightly negative, which
    # understates the objective by tau * slack.
    "ipopt.bound_relax_factor": 0.0,
    # Gradient-based scaling divides the objective by ~1e4 because of the 1e6 penalty on the
    # slacks, which makes tol meaningless for the tracking and information terms.
    "ipopt.nlp_scaling_method": "none",
    "ipopt.tol": 1e-8,
    "ipopt.acceptable_tol": 1e-6,
    "ipopt.max_iter": 300,
}
_GP_INPUTS = (("x", 4), ("y", 4), ("th", 2))
"""The peer's short GP names (gp_x, gp_y, gp_theta, in `DynamicsModels` order) and input dimensions."""


def casadi_available() -> bool:
    try:
        import casadi  # noqa: F401
    except ImportError:
        return False
    return True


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


@dataclasses.dataclass(frozen=True, eq=False)
class IpoptSolve:
    """IPOPT from every start the SCP runs from, the lowest merit kept (`time_ipopt`)."""

    best: IpoptResult
    merit: float
    """The controller's merit phi at `best.inputs`, with the rows of its start."""
    iterations: int
    """Summed over the starts."""
    success: bool
    """Every start's solve succeeded."""
    starts: int
    wall_s: float
    cpu_s: float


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

    def add(self, name: str, rows: int = 1, cols: int = 1):
        import casadi as ca

        s = ca.MX.sym(name, rows, cols)
        self._syms.append((name, (rows, cols), s))
        return s

    def add_upper(self, name: str, n: int):
        """An upper-triangular n x n parameter that holds its nonzeros only."""
        import casadi as ca

        sparsity = ca.Sparsity.upper(n)
        nz = ca.MX.sym(name, sparsity.nnz())
        self._syms.append((name, "nonzeros", nz))
        return ca.MX(sparsity, nz)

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


@dataclasses.dataclass(frozen=True, eq=False)
class _Rollout:
    """The symbolic GP-mean rollout of one input sequence."""

    px: object
    py: object
    v_next: object
    """v_1 .. v_H."""
    entropy: object
    """H_x + H_y + H_theta (0 without the information term)."""


class IpoptPeer:
    """The controller's nonconvex problem for one (mode, H, N, rows) shape, solved by IPOPT.

    Decision variables: the H inputs and one slack per penalised row. Objective: J (tracking and
    rhalc) minus gamma times the three exact entropies log det(Sigma_g(X_h) + sn2 I) (rhalc, oed),
    plus tau * sum(slacks); the rows g(U) - s <= 0 are the controller's speed bounds, track
    half-planes or OED box. Single shooting: the GP-mean rollout is written out as in
    `Controller.rollout`. All data (GP training inputs, alpha, L^-1, hyperparameters, state,
    reference, rows) are parameters, so one build serves every problem of that shape.
    """

    def __init__(self, mode: str, H: int, N: int, n_pen: int, options: dict | None = None) -> None:
        import casadi as ca

        t0 = time.perf_counter()
        self.mode, self.H, self.N, self.n_pen = mode, H, N, n_pen
        self.info = mode in ("rhalc", "oed")
        self.cost = mode in ("rhalc", "tracking")
        self._params = _Parameters()
        gps = {g: self._gp_symbols(g, d) for g, d in _GP_INPUTS}
        step = self._step_symbols()
        w = ca.MX.sym("w", 2 * H + n_pen)
        f, g = self._nlp(w, gps, step)
        opts = dict(IPOPT_OPTIONS)
        opts.update(options or {})
        nlp = {"x": w, "p": self._params.vector(), "f": f, "g": g}
        self.solver = ca.nlpsol(f"ipopt_{mode}_{H}_{N}", "ipopt", nlp, opts)
        self._gp_cache: dict[int, tuple] = {}
        self.build_seconds = time.perf_counter() - t0

    def _gp_symbols(self, g: str, d: int) -> dict:
        par, N = self._params, self.N
        return dict(
            Z=par.add(f"Z_{g}", N, d),  # training inputs / length scales
            sq=par.add(f"sq_{g}", 1, N),  # |z_n|^2
            inv_l=par.add(f"il_{g}", 1, d),
            alpha=par.add(f"alpha_{g}", N),
            # (L^-1)^T is upper triangular: a sparse parameter halves the N^2 H work per pass
            LinvT=par.add_upper(f"LinvT_{g}", N) if self.info else None,
            sf2=par.add(f"sf2_{g}"),
            sn2=par.add(f"sn2_{g}"),
        )

    def _step_symbols(self) -> dict:
        par, H, n_pen = self._params, self.H, self.n_pen
        return dict(
            x0=par.add("x0", 4), ref=par.add("ref", H, 2), q=par.add("q", 1, 2), r=par.add("r", 1, 2),
            Mv=par.add("Mv", n_pen, H), Mp=par.add("Mp", n_pen, 2 * H), e=par.add("e", n_pen),
            gamma=par.add("gamma"), dt=par.add("dt"),
            mid=par.add("mid"),  # 1 for the mid-speed GP inputs, 0 for the paper's (`feature_speed`)
            tau=par.add("tau"),
        )

    def _rollout(self, a, al, gps: dict, step: dict) -> _Rollout:
        """The GP-mean rollout of `Controller.rollout` (paper eqs. 10-11) in MX."""
        import casadi as ca

        H, x0, dt = self.H, step["x0"], step["dt"]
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
        return _Rollout(px=x0[0] + ca.mtimes(incl, dx), py=x0[1] + ca.mtimes(incl, dy),
                        v_next=x0[3] + dt * ca.mtimes(incl, a), entropy=ent_x + ent_y + ent_th)

    def _nlp(self, w, gps: dict, step: dict):
        """The objective f(w) and the rows g(w) <= 0, w = (u_1 .. u_H, slacks)."""
        import casadi as ca

        H = self.H
        U = ca.reshape(w[: 2 * H], 2, H).T  # rows (a_k, alpha_k)
        s = w[2 * H :]
        a, al = U[:, 0], U[:, 1]
        ro = self._rollout(a, al, gps, step)
        q, r, ref = step["q"], step["r"], step["ref"]
        f = 0
        if self.cost:
            f += ca.sum1(r[0] * a**2 + r[1] * al**2)
            f += ca.sum1(q[0] * (ro.px - ref[:, 0]) ** 2 + q[1] * (ro.py - ref[:, 1]) ** 2)
        if self.info:
            f -= step["gamma"] * ro.entropy
        f += step["tau"] * ca.sum1(s)
        pos_vec = ca.reshape(ca.horzcat(ro.px, ro.py).T, 2 * H, 1)  # x1, y1, x2, y2, ...
        g = ca.mtimes(step["Mv"], ro.v_next) + ca.mtimes(step["Mp"], pos_vec) - step["e"] - s
        return f, g

    def _gp_values(self, models: DynamicsModels) -> dict:
        """The GP parameters' values for `models` (cached per models object)."""
        key = id(models)
        hit = self._gp_cache.get(key)
        if hit is not None and hit[0] is models:
            return hit[1]
        vals = {}
        for (g, _), gp in zip(_GP_INPUTS, models):
            p = gp.params
            inv_l = 1.0 / p.length_scales
            Z = gp.X * inv_l
            alpha, Linv = _factor(gp, Z)
            vals.update({
                f"Z_{g}": Z,
                f"sq_{g}": np.sum(Z * Z, axis=1),
                f"il_{g}": inv_l,
                f"alpha_{g}": alpha,
                # nonzeros of the upper triangle of L^-T in column-major order = tril(L^-1) row by row
                f"LinvT_{g}": np.asarray(Linv)[np.tril_indices(Linv.shape[0])],
                f"sf2_{g}": p.signal_var,
                f"sn2_{g}": p.noise_var,
            })
        self._gp_cache[key] = (models, vals)
        return vals

    def solve(self, state, models: DynamicsModels, config: ControllerConfig, reference, start: Start,
              car) -> IpoptResult:
        """IPOPT from the controller's prepared start (its inputs and violations)."""
        H, n_pen = self.H, self.n_pen
        vals = dict(self._gp_values(models))
        rows = start.rows
        vals.update(
            x0=np.asarray(state, float),
            ref=np.zeros((H, 2)) if reference is None else np.asarray(reference, float),
            q=np.asarray(config.q_weight, float), r=np.asarray(config.r_weight, float),
            Mv=rows.Mv, Mp=rows.Mp, e=rows.e,
            gamma=config.info_weight, dt=config.dt, mid=float(models.input_set == "mid-speed"), tau=config.scp.penalty,
        )
        U0 = np.clip(np.asarray(start.rollout.U, float), car.u_min, car.u_max)
        # slacks start at the violations (the exact penalty of the start), a hair inside s >= 0
        x0 = np.concatenate([U0.ravel(), np.maximum(start.rollout.violation, 0.0) + 1e-6])
        lbx = np.concatenate([np.tile(car.u_min, H), np.zeros(n_pen)])
        ubx = np.concatenate([np.tile(car.u_max, H), np.full(n_pen, np.inf)])
        sol = self.solver(x0=x0, p=self._params.values(vals), lbx=lbx, ubx=ubx, lbg=-np.inf, ubg=0.0)
        stats = self.solver.stats()
        x = np.asarray(sol["x"]).ravel()
        return IpoptResult(
            inputs=np.clip(x[: 2 * H].reshape(H, 2), car.u_min, car.u_max),
            objective=float(sol["f"]),
            iterations=int(stats.get("iter_count", -1)),
            status=str(stats.get("return_status", "")),
            success=bool(stats.get("success", False)),
        )


def _factor(gp, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """alpha = K^-1 y and L^-1 of the GP: its stored factor, or a refactorisation like the GP's."""
    alpha, Linv = getattr(gp, "_alpha", None), getattr(gp, "_Linv", None)
    if alpha is None or Linv is None:
        p = gp.params
        K = se_kernel(sq_dist(Z, Z), p.signal_var)
        K[np.diag_indices_from(K)] += p.noise_var + gp.jitter
        Linv = np.linalg.inv(np.linalg.cholesky(K))
        alpha = Linv.T @ (Linv @ gp.y)
    return alpha, Linv


def time_ipopt(peer_for, car, problem: Problem, models: DynamicsModels, horizon: int) -> IpoptSolve:
    """IPOPT on the problem the SCP solves: from each start the controller would run its SCP
    from, with that start's rows, keeping the lowest merit (as `Controller.plan` does). The timed
    part is what `plan` does too: choosing the starts, reference and rows, then the solves.
    `peer_for(mode, H, N, n_pen)` gives the built `IpoptPeer` of that shape."""
    c0, t0 = time.process_time(), time.perf_counter()
    prep = prepared_starts(car, problem, models, horizon)
    ctrl = Controller(car=car)
    best, best_merit, iterations, success = None, None, 0, True
    for start in prep.starts:
        peer = peer_for(prep.config.mode, horizon, models.n_data, start.rows.e.size)
        result = peer.solve(problem.state, models, prep.config, prep.problem.reference, start, car)
        merit = merit_at(ctrl, result.inputs, prep, start)
        iterations += result.iterations
        success &= result.success
        if best is None or merit < best_merit:
            best, best_merit = result, merit
    return IpoptSolve(best, best_merit, iterations, success, len(prep.starts),
                      wall_s=time.perf_counter() - t0, cpu_s=time.process_time() - c0)
