"""`app.py bench`: per-step time of the SCP controller by mode, QP backend, horizon and data size,
with IPOPT (through CasADi) as a peer on the same nonconvex problems.

How the problems are made (everything seeded):

* Closed-loop runs of the package's own scenarios record the arguments of every
  `Controller.plan` call (state, ControllerConfig, track, s_hint, previous plan):
  `online-al` on upenn gives the RHALC problems (learning phase, gamma 10) and the tracking
  problems (the first racing steps after learning, gamma 0); `oed` with 125 learning steps gives
  the OED problems (area box, gamma 10). A seeded random subset of those calls is benchmarked.
* Data size N: a problem's models are the run's models of that moment with their training set
  cut down or extended to N rows of the same run: the N most recent rows before the step (a
  sliding window) when the run had more than N, else all rows so far plus the next ones the run
  collected. The GPs keep the hyperparameters the run had fitted by then and are conditioned on
  those N rows (`DynamicsModels.with_params`), which is what the run's models are between two
  refits. At N = the run's own row count they are the run's models. (Refitting the first N rows
  of the run instead gives models that know nothing about the later parts of the run, and many
  problems become infeasible by a lot, which measures the penalty, not the solver.)
* Warm start: the captured previous plan, shifted by one step (as the controller does), for every
  backend and for IPOPT alike. For H != 5 the shifted 5-step plan is truncated or padded by
  repeating its last input (passed as `guess`). When the run had no previous plan (a phase start)
  every solver gets the controller's own start. On a track the controller also rolls out its
  pure-pursuit start and its `second_start` policy picks one start or runs from both. IPOPT runs
  from exactly the starts the SCP runs from, each with the same penalised rows (speed bounds,
  track half-planes at that start's nominal positions, or the OED box): they are read off
  `Controller.plan` itself with a probe in place of its SCP loop, and the lower merit is kept.
* Objectives are compared through the controller's merit phi (`Controller._evaluate` +
  `set_constraints`): the SCP's `plan.merit`, and phi at IPOPT's inputs with its start's rows.

The capture runs use kappa = 0 (the paper's formulation, which the IPOPT peer models); on the track
modes a `native-kappa` row solves the same problems with the default uncertainty margins (kappa =
DEFAULT_KAPPA), to show what the margins cost per step.

Each problem is solved by the SCP backends and by IPOPT back to back (the order rotates from
problem to problem) so that load from other processes hits all of them alike.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from ..control.controller import DEFAULT_KAPPA, Controller, ControllerConfig, Plan
from ..models.dynamics import Dataset, DynamicsModels

MODES = ("oed", "rhalc", "tracking")
SCP_BACKENDS = ("native", "cvxpy")
N_SIZES = (25, 75, 150)
H_SIZES = (5, 10, 20)
H_CAPTURE = 5
N_FOR_H = 75
RUN_ROWS = 150
"""Rows every capture run collects (the largest N)."""
OED_STEPS = RUN_ROWS - 25
RACING_STEPS = 60
"""Racing steps recorded after the learning phase of online-al (source of the tracking problems)."""
ROW_KEYS = (
    "mode",
    "backend",
    "H",
    "N",
    "problems",
    "step_ms_median",
    "step_ms_p90",
    "step_cpu_ms_median",
    "iterations_median",
    "qp_ms_median",
    "gp_ms_median",
    "objective_gap_median",
)
"""Keys every row has (ipopt rows and cvxpy rows add a few more; see `_rows`)."""

IPOPT_OPTIONS = {
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": False,
    "ipopt.linear_solver": "mumps",
    "ipopt.hessian_approximation": "exact",
    # The default relaxation (1e-8) lets the penalty slacks go slightly negative, which
    # understates the objective by tau * slack (DESIGN §7).
    "ipopt.bound_relax_factor": 0.0,
    # Gradient-based scaling divides the objective by ~1e4 because of the 1e6 penalty on the
    # slacks, which makes tol meaningless for the tracking and information terms.
    "ipopt.nlp_scaling_method": "none",
    "ipopt.tol": 1e-8,
    "ipopt.acceptable_tol": 1e-6,
    "ipopt.max_iter": 300,
}


# ============================================================================ problems


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """The inputs of one `Controller.plan` call of a closed-loop run."""

    mode: str
    source: str
    """Which run: 'online-al/seed0', 'oed/seed0', ..."""
    seed: int
    step: int
    phase: str
    state: np.ndarray
    config: ControllerConfig
    track: object | None
    s_hint: float | None
    previous: Plan | None
    n_data: int
    """Rows the run's models had at that moment."""
    params: dict
    """The hyperparameters of the run's models at that moment, by GP name."""
    data: Dataset
    """The whole dataset the run collected (see `data_rows`)."""

    def data_rows(self, n: int) -> slice:
        """The N rows of the run's dataset behind this problem's models: the N most recent
        before the step, or all so far and the next ones when the run had fewer than N."""
        if len(self.data) < n:
            raise ValueError(f"{self.source} collected {len(self.data)} rows, fewer than N = {n}")
        end = min(len(self.data), max(self.n_data, n))
        return slice(end - n, end)

    def warm_start(self, horizon: int) -> np.ndarray | None:
        """The previous plan shifted by one step, truncated or padded (last input) to `horizon`."""
        prev = self.previous
        if prev is None or not np.all(np.isfinite(prev.inputs)):
            return None
        U = prev.shifted()
        if horizon <= len(U):
            return U[:horizon].copy()
        return np.vstack([U, np.repeat(U[-1:], horizon - len(U), axis=0)])

    def plan_args(self, horizon: int) -> tuple[ControllerConfig, dict]:
        """Config and keyword arguments of `Controller.plan` for this problem at `horizon`."""
        config = dataclasses.replace(self.config, horizon=horizon)
        kwargs = dict(track=self.track, s_hint=self.s_hint)
        if horizon == self.config.horizon:
            kwargs["previous"] = self.previous  # exactly what the run passed
        else:
            kwargs["guess"] = self.warm_start(horizon)
        return config, kwargs


class _Recorder:
    """Stands in for the simulation's controller and records every `plan` call."""

    def __init__(self, inner: Controller, sim, calls: list) -> None:
        self._inner, self._sim, self._calls = inner, sim, calls

    def plan(self, state, models, config, **kwargs):
        self._calls.append(
            dict(
                phase=self._sim.phase.name,
                step=self._sim.step_index,
                state=np.array(state, dtype=float),
                config=config,
                track=kwargs.get("track"),
                s_hint=kwargs.get("s_hint"),
                previous=kwargs.get("previous"),
                n_data=models.n_data,
                params=models.params(),
            )
        )
        return self._inner.plan(state, models, config, **kwargs)

    def __getattr__(self, name):
        return getattr(self._inner, name)


def capture_run(scenario: str, seed: int, *, steps: int | None = None, racing_steps: int = RACING_STEPS,
                progress=None) -> tuple[list[dict], Dataset]:
    """Run a scenario closed loop (native backend, H = 5) and record its controller calls.

    online-al stops after `racing_steps` steps of the racing phase; oed after its learning phase.
    Returns the recorded calls and the dataset the run collected.
    """
    from ..sim.config import SimConfig
    from ..sim.simulation import Simulation

    sim = Simulation(SimConfig(scenario=scenario, seed=seed, steps=steps, horizon=H_CAPTURE, kappa=0.0))
    calls: list[dict] = []
    sim.controller = _Recorder(sim.controller, sim, calls)
    while not sim.done:
        phase = sim.phase.name
        if phase == "test" or (phase == "racing" and (scenario == "oed" or sim.phase_steps >= racing_steps)):
            break
        sim.step()
        if progress is not None:
            progress()
    return calls, sim.data


def sample_problems(calls: list[dict], data: Dataset, mode: str, source: str, seed: int, count: int,
                    rng: np.random.Generator) -> list[Problem]:
    """A seeded random subset (without replacement, in step order) of the calls in `mode`."""
    phase = "racing" if mode == "tracking" else "learning"
    eligible = [c for c in calls if c["phase"] == phase and c["config"].mode == mode]
    if not eligible:
        raise RuntimeError(f"{source}: no controller calls in mode {mode!r} to sample from")
    pick = np.sort(rng.choice(len(eligible), size=min(count, len(eligible)), replace=False))
    return [Problem(mode=mode, source=source, seed=seed, data=data, **eligible[i]) for i in pick]


def capture_problems(seeds, per_seed: int, *, progress=None, racing_steps: int = RACING_STEPS) -> dict[str, list[Problem]]:
    """Problems of every mode: `per_seed` from each seed's runs."""
    out: dict[str, list[Problem]] = {m: [] for m in MODES}
    for seed in seeds:
        rng = np.random.default_rng([20211, seed])
        calls, data = capture_run("online-al", seed, racing_steps=racing_steps, progress=progress)
        src = f"online-al/seed{seed}"
        out["rhalc"] += sample_problems(calls, data, "rhalc", src, seed, per_seed, rng)
        out["tracking"] += sample_problems(calls, data, "tracking", src, seed, per_seed, rng)
        calls, data = capture_run("oed", seed, steps=OED_STEPS, progress=progress)
        out["oed"] += sample_problems(calls, data, "oed", f"oed/seed{seed}", seed, per_seed, rng)
    return out


class ModelCache:
    """The models of a problem at data size N (see the module docstring), made once."""

    def __init__(self) -> None:
        self._models: dict[tuple[int, int], tuple[Problem, DynamicsModels]] = {}
        self.seconds = 0.0

    def get(self, problem: Problem, n: int) -> DynamicsModels:
        key = (id(problem), n)
        hit = self._models.get(key)
        if hit is None or hit[0] is not problem:
            t0 = time.perf_counter()
            models = DynamicsModels.with_params(problem.data.subset(problem.data_rows(n)), problem.params)
            self.seconds += time.perf_counter() - t0
            hit = self._models[key] = (problem, models)
        return hit[1]


# ============================================================================ the SCP side


class _StartProbe(Controller):
    """A controller whose SCP loop only records where it would start: `plan` then yields the
    starts it would run Algorithm 1 from (the rollout, the reference and the penalised rows
    fixed for the step), whatever its start policy (`second_start`) decides."""

    def __init__(self, car) -> None:
        super().__init__("native", car)
        self.seen: list[tuple] = []

    def _scp(self, ev, state, models, config, reference, constraints, timer, *args, **kwargs):
        self.seen.append((ev, reference, constraints))
        return ev, 0, 0, 0, config.scp.rho0, "converged", (ev.merit,)


def prepared_starts(car, problem: Problem, models: DynamicsModels, horizon: int):
    """The config and the starts `Controller.plan` would run its SCP loop from on this problem:
    a list of (start rollout, reference, penalised rows: speed bounds and track half-planes or
    the OED box)."""
    probe = _StartProbe(car)
    config, kwargs = problem.plan_args(horizon)
    plan = probe.plan(problem.state, models, config, **kwargs)
    if not probe.seen:
        raise RuntimeError(f"the controller did not reach its SCP loop ({plan.reason})")
    return config, probe.seen


def merit_at(ctrl: Controller, U, problem: Problem, models, config, reference, constraints) -> float:
    """The controller's penalised nonconvex objective phi at inputs U, for the given rows."""
    timer = {"gp": 0.0, "qp": 0.0}
    try:
        ev = ctrl._evaluate(np.asarray(U, dtype=float), problem.state, models, config, reference, constraints, timer)
    except Exception:
        return math.nan
    return float(ev.merit)


KAPPA_SOLVER = "native-kappa"
"""The native backend with the default uncertainty margins (track modes only)."""


def time_scp(ctrl: Controller, problem: Problem, models: DynamicsModels, horizon: int,
             kappa: float | None = None) -> tuple[Plan, float, float]:
    """One `Controller.plan` call on the problem (with `kappa` instead of the captured one): the
    plan, wall seconds and CPU seconds."""
    config, kwargs = problem.plan_args(horizon)
    if kappa is not None:
        config = dataclasses.replace(config, kappa=kappa)
    c0, t0 = time.process_time(), time.perf_counter()
    plan = ctrl.plan(problem.state, models, config, **kwargs)
    return plan, time.perf_counter() - t0, time.process_time() - c0


# ============================================================================ IPOPT (CasADi)


def casadi_available() -> bool:
    try:
        import casadi  # noqa: F401
    except ImportError:
        return False
    return True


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


class IpoptPeer:
    """The controller's nonconvex problem for one (mode, H, N, rows) shape, solved by IPOPT.

    Decision variables: the H inputs and one slack per penalised row. Objective: J (tracking and
    rhalc) minus gamma times the three exact entropies log det(Sigma_g(X_h) + sn2 I) (rhalc, oed),
    plus tau * sum(slacks); the rows g(U) - s <= 0 are the controller's speed bounds, track
    half-planes or OED box. Single shooting: the GP-mean rollout is written out as in
    `Controller._evaluate`. All data (GP training inputs, alpha, L^-1, hyperparameters, state,
    reference, rows) are parameters, so one build serves every problem of that shape.
    """

    def __init__(self, mode: str, H: int, N: int, n_pen: int, options: dict | None = None) -> None:
        import casadi as ca

        t0 = time.perf_counter()
        self.mode, self.H, self.N, self.n_pen = mode, H, N, n_pen
        self.info = mode in ("rhalc", "oed")
        self.cost = mode in ("rhalc", "tracking")
        syms: list = []

        def par(name, rows=1, cols=1, sparsity=None):
            if sparsity is None:
                s = ca.MX.sym(name, rows, cols)
                syms.append((name, (rows, cols), s))
                return s
            nz = ca.MX.sym(name, sparsity.nnz())  # the parameter holds the nonzeros only
            syms.append((name, "nonzeros", nz))
            return ca.MX(sparsity, nz)

        gps = {}
        for g, d in (("x", 4), ("y", 4), ("th", 2)):
            gps[g] = dict(
                Z=par(f"Z_{g}", N, d),  # training inputs / length scales
                c=par(f"c_{g}", 1, N),  # log sf2 - |z_n|^2 / 2
                inv_l=par(f"il_{g}", 1, d),
                alpha=par(f"alpha_{g}", N),
                # (L^-1)^T is upper triangular: a sparse parameter halves the N^2 H work per pass
                LinvT=par(f"LinvT_{g}", sparsity=ca.Sparsity.upper(N)) if self.info else None,
                sf2=par(f"sf2_{g}"),
                sn2=par(f"sn2_{g}"),
            )
        x0 = par("x0", 4)
        ref = par("ref", H, 2)
        qw = par("q", 1, 2)
        rw = par("r", 1, 2)
        Mv = par("Mv", n_pen, H)
        Mp = par("Mp", n_pen, 2 * H)
        e = par("e", n_pen)
        gamma = par("gamma")
        dt = par("dt")
        mid = par("mid")  # 1 for the mid-speed GP inputs, 0 for the paper's (`feature_speed`)
        tau = par("tau")
        self._order = [(name, shape) for name, shape, _ in syms]

        w = ca.MX.sym("w", 2 * H + n_pen)
        U = ca.reshape(w[: 2 * H], 2, H).T  # rows (a_k, alpha_k)
        s = w[2 * H :]
        a, al = U[:, 0], U[:, 1]
        strict = ca.DM(np.tril(np.ones((H, H)), -1))
        incl = ca.DM(np.tril(np.ones((H, H))))
        v_in = x0[3] + dt * ca.mtimes(strict, a)  # v_0 .. v_{H-1}
        v_next = x0[3] + dt * ca.mtimes(incl, a)  # v_1 .. v_H
        logdet = _logdet_function(H) if self.info else None

        def kernel_terms(gp, Xq):
            Zq = Xq * ca.repmat(gp["inv_l"], H, 1)
            sq = ca.sum2(Zq * Zq)
            Ksx = ca.exp(ca.mtimes(Zq, gp["Z"].T) - 0.5 * ca.repmat(sq, 1, N) + ca.repmat(gp["c"], H, 1))
            mean = ca.mtimes(Ksx, gp["alpha"])
            ent = 0
            if self.info:
                Kss = gp["sf2"] * ca.exp(ca.mtimes(Zq, Zq.T) - 0.5 * ca.repmat(sq, 1, H) - 0.5 * ca.repmat(sq.T, H, 1))
                Vt = ca.mtimes(Ksx, gp["LinvT"])
                A = Kss - ca.mtimes(Vt, Vt.T)
                A = 0.5 * (A + A.T) + gp["sn2"] * ca.DM.eye(H)
                ent = logdet(A)
            return mean, ent

        v_gp = v_in + mid * 0.5 * dt * a
        dth, ent_th = kernel_terms(gps["th"], ca.horzcat(v_gp, al))
        theta_in = x0[2] + ca.mtimes(strict, dth)
        xp = ca.horzcat(ca.cos(theta_in), ca.sin(theta_in), v_gp, al)
        dx, ent_x = kernel_terms(gps["x"], xp)
        dy, ent_y = kernel_terms(gps["y"], xp)
        px = x0[0] + ca.mtimes(incl, dx)
        py = x0[1] + ca.mtimes(incl, dy)
        f = 0
        if self.cost:
            f += ca.sum1(rw[0] * a**2 + rw[1] * al**2)
            f += ca.sum1(qw[0] * (px - ref[:, 0]) ** 2 + qw[1] * (py - ref[:, 1]) ** 2)
        if self.info:
            f -= gamma * (ent_x + ent_y + ent_th)
        f += tau * ca.sum1(s)
        pos_vec = ca.reshape(ca.horzcat(px, py).T, 2 * H, 1)  # x1, y1, x2, y2, ...
        g = ca.mtimes(Mv, v_next) + ca.mtimes(Mp, pos_vec) - e - s
        p = ca.vertcat(*[ca.vec(sym) for _, _, sym in syms])
        opts = dict(IPOPT_OPTIONS)
        opts.update(options or {})
        self.solver = ca.nlpsol(f"ipopt_{mode}_{H}_{N}", "ipopt", {"x": w, "p": p, "f": f, "g": g}, opts)
        self._gp_cache: dict[int, tuple] = {}
        self.build_seconds = time.perf_counter() - t0

    def _gp_values(self, models: DynamicsModels) -> dict:
        key = id(models)
        hit = self._gp_cache.get(key)
        if hit is not None and hit[0] is models:
            return hit[1]
        vals = {}
        for g, gp in zip(("x", "y", "th"), models):
            p = gp.params
            inv_l = 1.0 / p.length_scales
            Z = gp.X * inv_l
            alpha = getattr(gp, "_alpha", None)
            Linv = getattr(gp, "_Linv", None)
            if alpha is None or Linv is None:  # no stored factor: refactorise like the GP does
                K = p.signal_var * np.exp(-0.5 * np.sum((Z[:, None] - Z[None]) ** 2, axis=-1))
                K[np.diag_indices_from(K)] += p.noise_var + gp.jitter
                Linv = np.linalg.inv(np.linalg.cholesky(K))
                alpha = Linv.T @ (Linv @ gp.y)
            vals.update({
                f"Z_{g}": Z,
                f"c_{g}": np.log(p.signal_var) - 0.5 * np.sum(Z * Z, axis=1),
                f"il_{g}": inv_l,
                f"alpha_{g}": alpha,
                # nonzeros of the upper triangle of L^-T in column-major order = tril(L^-1) row by row
                f"LinvT_{g}": np.asarray(Linv)[np.tril_indices(Linv.shape[0])],
                f"sf2_{g}": p.signal_var,
                f"sn2_{g}": p.noise_var,
            })
        self._gp_cache[key] = (models, vals)
        return vals

    def solve(self, state, models: DynamicsModels, config: ControllerConfig, reference, constraints, start,
              car) -> dict:
        """IPOPT from the controller's prepared start (its inputs and violations); returns the
        inputs, IPOPT's objective, iterations and status."""
        H, n_pen = self.H, self.n_pen
        vals = dict(self._gp_values(models))
        vals.update(
            x0=np.asarray(state, float),
            ref=np.zeros((H, 2)) if reference is None else np.asarray(reference, float),
            q=np.asarray(config.q_weight, float),
            r=np.asarray(config.r_weight, float),
            Mv=constraints.Mv,
            Mp=constraints.Mp,
            e=constraints.e,
            gamma=config.info_weight,
            dt=config.dt,
            mid=float(models.input_set == "mid-speed"),
            tau=config.scp.penalty,
        )
        p = np.concatenate([
            vals[name] if shape == "nonzeros"
            else np.reshape(np.asarray(vals[name], float), shape, order="C").ravel(order="F")
            for name, shape in self._order
        ])
        U0 = np.clip(np.asarray(start.U, float), car.u_min, car.u_max)
        # slacks start at the violations (the exact penalty of the start), a hair inside s >= 0
        x0 = np.concatenate([U0.ravel(), np.maximum(start.violation, 0.0) + 1e-6])
        lbx = np.concatenate([np.tile(car.u_min, H), np.zeros(n_pen)])
        ubx = np.concatenate([np.tile(car.u_max, H), np.full(n_pen, np.inf)])
        sol = self.solver(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=-np.inf, ubg=0.0)
        stats = self.solver.stats()
        x = np.asarray(sol["x"]).ravel()
        U = np.clip(x[: 2 * H].reshape(H, 2), car.u_min, car.u_max)
        return dict(
            inputs=U,
            objective=float(sol["f"]),
            iterations=int(stats.get("iter_count", -1)),
            status=str(stats.get("return_status", "")),
            success=bool(stats.get("success", False)),
        )


def time_ipopt(peer_for, car, problem: Problem, models: DynamicsModels, horizon: int):
    """IPOPT on the problem the SCP solves: from each start the controller would run its SCP
    from, with that start's rows, keeping the lowest merit (as `Controller.plan` does). The timed
    part is what `plan` does too: choosing the starts, reference and rows, then the solves.
    Returns the best result (its merit through `Controller._evaluate`), wall and CPU seconds."""
    c0, t0 = time.process_time(), time.perf_counter()
    config, starts = prepared_starts(car, problem, models, horizon)
    best, iterations, success = None, 0, True
    for ev0, reference, constraints in starts:
        peer = peer_for(config.mode, horizon, models.n_data, constraints.e.size)
        out = peer.solve(problem.state, models, config, reference, constraints, ev0, car)
        out["merit"] = merit_at(Controller("native", car), out["inputs"], problem, models, config, reference,
                                constraints)
        out.update(config=config, reference=reference, constraints=constraints, start=ev0)
        iterations += out["iterations"]
        success &= out["success"]
        if best is None or out["merit"] < best["merit"]:
            best = out
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    best.update(iterations=iterations, success=success, starts=len(starts))
    return best, seconds, cpu


# ============================================================================ the benchmark


@dataclasses.dataclass(frozen=True)
class BenchSettings:
    """How much to run; `bench(quick=True)` uses `BenchSettings.quick()`."""

    seeds: tuple[int, ...] = (0, 1)
    """Seeds of the capture runs (one online-al and one oed run per seed)."""
    per_seed: int = 12
    """Problems sampled per mode from each seed's runs (problems per row = seeds x per_seed)."""
    configs: tuple[tuple[int, int], ...] = tuple((H_CAPTURE, n) for n in N_SIZES) + tuple(
        (h, N_FOR_H) for h in H_SIZES if h != H_CAPTURE)
    """(H, N) combinations timed for every mode and SCP backend: H = 5 at every N, every H at N = 75."""
    ipopt_configs: tuple[tuple[int, int], ...] = tuple((H_CAPTURE, n) for n in N_SIZES) + tuple(
        (h, N_FOR_H) for h in H_SIZES if h != H_CAPTURE)
    """(H, N) combinations that also get IPOPT rows."""
    max_problems: dict = dataclasses.field(default_factory=lambda: {20: 8})
    """Cap on the problems of a row by H (an SCP step at H = 20 takes seconds)."""
    ipopt_max_problems: dict = dataclasses.field(default_factory=lambda: {20: 4})
    """Cap on IPOPT problems by H (through CasADi's MX virtual machine an exact-Hessian IPOPT
    solve at H = 20 with the entropy terms takes ~10 s)."""
    racing_steps: int = RACING_STEPS
    quick: bool = False

    @classmethod
    def quick_settings(cls) -> "BenchSettings":
        return cls(seeds=(0,), per_seed=5, ipopt_configs=((5, 25), (5, 75), (5, 150), (10, 75)),
                   max_problems={20: 2}, ipopt_max_problems={10: 3}, racing_steps=30, quick=True)

    @property
    def problems_per_row(self) -> int:
        return len(self.seeds) * self.per_seed


def _num(v) -> float | None:
    """A float for JSON, None for a missing or non-finite value."""
    return float(v) if v is not None and np.isfinite(v) else None


def _median(x) -> float | None:
    x = [v for v in x if v is not None and np.isfinite(v)]
    return float(np.median(x)) if x else None


def _p90(x) -> float | None:
    x = [v for v in x if v is not None and np.isfinite(v)]
    return float(np.percentile(x, 90)) if x else None


def run_config(mode: str, H: int, N: int, problems: list[Problem], models_for, ctrls: dict, peer_for=None,
               ipopt_problems: int | None = None, progress=None) -> dict[str, list[dict]]:
    """Solve every problem with each backend (and IPOPT when `peer_for` is given), interleaved,
    and return per-backend lists of per-problem records."""
    solvers = list(ctrls) + ([KAPPA_SOLVER] if mode != "oed" and DEFAULT_KAPPA > 0 else []) + (
        ["ipopt"] if peer_for is not None else [])
    records: dict[str, list[dict]] = {s: [] for s in solvers}
    with_ipopt = set(_spread(len(problems), ipopt_problems))
    gc.collect()
    for i, problem in enumerate(problems):
        models = models_for(problem, N)
        order = solvers[i % len(solvers):] + solvers[: i % len(solvers)]
        for name in order:
            if name == "ipopt":
                if i not in with_ipopt:
                    continue
                try:
                    out, seconds, cpu = time_ipopt(peer_for, ctrls["native"].car, problem, models, H)
                except Exception as exc:  # an IPOPT failure is a result, not a crash of the bench
                    out, seconds, cpu = None, math.nan, math.nan
                    status = f"error: {type(exc).__name__}: {exc}"
                records[name].append(dict(
                    ms=seconds * 1e3, cpu_ms=cpu * 1e3, problem=i, where=f"{problem.source}/step{problem.step}",
                    iterations=None if out is None else out["iterations"],
                    status=status if out is None else out["status"],
                    success=out is not None and out["success"],
                    phi=math.nan if out is None else out["merit"]))
            else:
                kappa = DEFAULT_KAPPA if name == KAPPA_SOLVER else None
                plan, seconds, cpu = time_scp(ctrls["native" if kappa else name], problem, models, H, kappa)
                records[name].append(dict(
                    ms=seconds * 1e3, cpu_ms=cpu * 1e3, problem=i, where=f"{problem.source}/step{problem.step}",
                    iterations=plan.iterations, status=plan.status, qp_ms=plan.time_qp * 1e3,
                    gp_ms=plan.time_gp * 1e3, phi=plan.merit))  # phi with the rows of the plan's start
            if progress is not None:
                progress()
    return records


def _rows(mode: str, H: int, N: int, records: dict[str, list[dict]], build_s: float | None) -> list[dict]:
    rows = []
    native_phi = {r["problem"]: r["phi"] for r in records.get("native", [])}
    native_ms = _median([r["ms"] for r in records.get("native", [])])
    native_cpu = _median([r["cpu_ms"] for r in records.get("native", [])])
    for name, recs in records.items():
        if not recs:
            continue
        row = dict(
            mode=mode, backend=name, H=H, N=N, problems=len(recs),
            step_ms_median=_median([r["ms"] for r in recs]),
            step_ms_p90=_p90([r["ms"] for r in recs]),
            step_cpu_ms_median=_median([r["cpu_ms"] for r in recs]),
            iterations_median=_median([r["iterations"] for r in recs]),
            qp_ms_median=_median([r.get("qp_ms") for r in recs]) if name != "ipopt" else None,
            gp_ms_median=_median([r.get("gp_ms") for r in recs]) if name != "ipopt" else None,
            objective_gap_median=None,
            merit_median=_median([r["phi"] for r in recs]),
            statuses={s: sum(r["status"] == s for r in recs) for s in sorted({r["status"] for r in recs})},
        )
        row["per_problem"] = [
            dict(problem=r.get("where"), ms=_num(r["ms"]), cpu_ms=_num(r["cpu_ms"]), iterations=r["iterations"],
                 status=r["status"], merit=_num(r.get("phi")))
            for r in recs
        ]
        if name != "native":
            row["time_ratio_vs_native"] = row["step_ms_median"] / native_ms if row["step_ms_median"] and native_ms else None
            row["cpu_ratio_vs_native"] = (row["step_cpu_ms_median"] / native_cpu
                                          if row["step_cpu_ms_median"] and native_cpu else None)
        if name == KAPPA_SOLVER:
            row["kappa"] = DEFAULT_KAPPA
        if name == "cvxpy":
            diffs = [abs(r["phi"] - native_phi[r["problem"]]) / max(1.0, abs(native_phi[r["problem"]]))
                     for r in recs if np.isfinite(r["phi"]) and np.isfinite(native_phi.get(r["problem"], math.nan))]
            row["merit_vs_native_max"] = float(max(diffs)) if diffs else None
        if name == "ipopt":
            gaps = [(native_phi[r["problem"]] - r["phi"]) / max(1.0, abs(r["phi"]))
                    for r in recs if np.isfinite(r["phi"]) and np.isfinite(native_phi.get(r["problem"], math.nan))]
            row.update(
                objective_gap_median=_median(gaps),
                objective_gap_min=float(min(gaps)) if gaps else None,
                objective_gap_max=float(max(gaps)) if gaps else None,
                ipopt_better=int(sum(g > 1e-4 for g in gaps)),
                scp_better=int(sum(g < -1e-4 for g in gaps)),
                compared=len(gaps),
                failures=int(sum(not r["success"] for r in recs)),
                build_s=build_s,
            )
        rows.append(row)
    return rows


def _jobs(problems, settings: BenchSettings, with_casadi: bool):
    """(mode, H, N, problems, with_ipopt, IPOPT cap) for every row group."""
    for mode in MODES:
        if not problems.get(mode):
            continue
        for H, N in settings.configs:
            allp = problems[mode]
            probs = [allp[i] for i in _spread(len(allp), settings.max_problems.get(H))]
            with_ipopt = with_casadi and (H, N) in settings.ipopt_configs
            yield mode, H, N, probs, with_ipopt, settings.ipopt_max_problems.get(H) if with_ipopt else None


def _spread(n: int, cap: int | None) -> list[int]:
    """Indices of `cap` of n items spread evenly (all when cap is None or >= n), so that a capped
    row still draws on every seed."""
    if cap is None or cap >= n:
        return list(range(n))
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, cap)})


def count_solves(problems, settings: BenchSettings, with_casadi: bool) -> int:
    n = 0
    for mode, H, N, probs, with_ipopt, cap in _jobs(problems, settings, with_casadi):
        k = len(probs)
        n += k * (len(SCP_BACKENDS) + (mode != "oed" and DEFAULT_KAPPA > 0))
        n += (k if cap is None else min(cap, k)) if with_ipopt else 0
    return n


def bench_rows(problems: dict[str, list[Problem]], settings: BenchSettings, with_casadi: bool,
               progress=None) -> tuple[list[dict], dict]:
    """Rows for every (mode, H, N) of `settings` over the captured `problems` (see `_rows` for
    the keys); `progress` is a tqdm bar or None."""
    cache = ModelCache()
    ctrls = {b: Controller(b) for b in SCP_BACKENDS}
    peers: dict[tuple, IpoptPeer] = {}

    def peer_for(mode, H, N, n_pen):
        key = (mode, H, N, n_pen)
        if key not in peers:
            peers[key] = IpoptPeer(mode, H, N, n_pen)
        return peers[key]

    rows: list[dict] = []
    warm: set = set()
    for mode, H, N, probs, with_ipopt, cap in _jobs(problems, settings, with_casadi):
        if progress is not None:
            progress.set_postfix_str(f"{mode} H={H} N={N}")
        # untimed warm-up: the models, the QP set-up once per shape (cvxpy canonicalises the
        # problem on its first solve) and the IPOPT build
        for p in probs:
            cache.get(p, N)
        first = probs[0]
        models = cache.get(first, N)
        if (mode, H) not in warm:
            warm.add((mode, H))
            for ctrl in ctrls.values():
                time_scp(ctrl, first, models, H)
        build_s = None
        if with_ipopt:
            config, starts = prepared_starts(ctrls["native"].car, first, models, H)
            peer = peer_for(mode, H, N, starts[0][2].e.size)
            build_s = peer.build_seconds  # built here, outside the timed solves (a first solve is no slower)
        records = run_config(mode, H, N, probs, cache.get, ctrls, peer_for if with_ipopt else None,
                             ipopt_problems=cap, progress=None if progress is None else progress.update)
        rows += _rows(mode, H, N, records, build_s)
    return rows, {"model_build_s": cache.seconds,
                  "ipopt_build_s": {"/".join(map(str, k)): v.build_seconds for k, v in peers.items()}}


def blas_note() -> tuple[str, dict]:
    """What BLAS threading is in force, and whether it came from rhalc_viz/__init__.py."""
    value = os.environ.get("OPENBLAS_NUM_THREADS")
    info = {"OPENBLAS_NUM_THREADS": value}
    try:
        from threadpoolctl import threadpool_info

        pools = [dict(api=p.get("internal_api"), threads=p.get("num_threads")) for p in threadpool_info()]
        info["threadpools"] = pools
    except Exception:
        pools = None
    if value == "1":
        note = "OPENBLAS_NUM_THREADS=1 in force (set by rhalc_viz/__init__.py before numpy is imported, unless the environment set it)"
    else:
        note = f"OPENBLAS_NUM_THREADS={value} (set by the environment; rhalc_viz only sets 1 when it is unset)"
    if pools:
        note += "; BLAS pools: " + ", ".join(f"{p['api']} {p['threads']} thread(s)" for p in pools)
    return note, info


def _fmt(v, spec: str) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return format(v, spec)


def format_table(rows: list[dict]) -> str:
    head = ("mode", "backend", "H", "N", "probs", "ms med", "ms p90", "cpu ms", "iters", "qp ms", "gp ms", "gap med",
            "notes")
    lines = []
    for r in rows:
        if r["backend"] == "ipopt":
            notes = (f"IPOPT better {r['ipopt_better']}/{r['compared']}, SCP better {r['scp_better']}/{r['compared']}, "
                     f"gap [{_fmt(r['objective_gap_min'], '+.1e')}, {_fmt(r['objective_gap_max'], '+.1e')}], "
                     f"time {_fmt(r['time_ratio_vs_native'], '.1f')}x native (cpu {_fmt(r['cpu_ratio_vs_native'], '.1f')}x), "
                     f"build {_fmt(r['build_s'], '.2f')} s"
                     + (f", {r['failures']} not Solve_Succeeded" if r["failures"] else ""))
        else:
            st = r["statuses"]
            notes = ", ".join(f"{k} {v}" for k, v in st.items())
            if r["backend"] == KAPPA_SOLVER:
                notes += (f"; kappa {r['kappa']:g}: time {_fmt(r['time_ratio_vs_native'], '.2f')}x native at kappa 0 "
                          f"(cpu {_fmt(r['cpu_ratio_vs_native'], '.2f')}x)")
            if r.get("merit_vs_native_max") is not None:
                notes += f"; |merit - native| <= {r['merit_vs_native_max']:.0e}"
        lines.append((r["mode"], r["backend"], str(r["H"]), str(r["N"]), str(r["problems"]),
                      _fmt(r["step_ms_median"], ".1f"), _fmt(r["step_ms_p90"], ".1f"),
                      _fmt(r["step_cpu_ms_median"], ".1f"), _fmt(r["iterations_median"], ".0f"), _fmt(r["qp_ms_median"], ".1f"),
                      _fmt(r["gp_ms_median"], ".1f"), _fmt(r["objective_gap_median"], "+.2%"), notes))
    widths = [max(len(head[i]), *(len(l[i]) for l in lines)) if lines else len(head[i]) for i in range(len(head))]
    right = set(range(2, len(head) - 1))

    def fmt_line(cells):
        return "  ".join(c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths))).rstrip()

    return "\n".join([fmt_line(head), fmt_line(["-" * w for w in widths])] + [fmt_line(l) for l in lines])


def summarize(rows: list[dict]) -> list[str]:
    """Lines on the targets: native <= 10 ms and cvxpy <= 40 ms (median, H = 5, N <= 150, every
    mode); SCP objective within 1 % of IPOPT's or better at >= 5x less time."""
    out = []
    for backend, target in (("native", 10.0), ("cvxpy", 40.0)):
        parts, ok = [], True
        for mode in MODES:
            sel = [r for r in rows if r["mode"] == mode and r["backend"] == backend and r["H"] == 5
                   and r["N"] <= 150 and r["step_ms_median"] is not None]
            if not sel:
                continue
            worst = max(sel, key=lambda r: r["step_ms_median"])
            ok &= worst["step_ms_median"] <= target
            parts.append(f"{mode} {worst['step_ms_median']:.1f} (N={worst['N']}, cpu {_fmt(worst['step_cpu_ms_median'], '.1f')})")
        out.append(f"target {backend} median <= {target:g} ms/step at H=5, N<=150, worst N per mode: "
                   + ", ".join(parts) + (" -> MET" if ok else " -> NOT MET"))
    sel = [r for r in rows if r["backend"] == KAPPA_SOLVER and r["time_ratio_vs_native"] is not None]
    if sel:
        worst = max(r["time_ratio_vs_native"] for r in sel)
        out.append(f"target uncertainty margins (kappa {DEFAULT_KAPPA:g}) under 1.2x the time per step at kappa 0, same "
                   "problems: " + ", ".join(f"{r['mode']} H{r['H']} N{r['N']} {r['time_ratio_vs_native']:.2f}x" for r in sel)
                   + (" -> MET" if worst < 1.2 else " -> NOT MET"))
    parts, ok = [], True
    for r in rows:
        if r["backend"] != "ipopt" or r["objective_gap_median"] is None:
            continue
        good = r["objective_gap_median"] <= 0.01 and (r["time_ratio_vs_native"] or 0) >= 5
        ok &= good
        parts.append(f"{r['mode']:8s} H{r['H']:<2d} N{r['N']:<3d}: gap {r['objective_gap_median']:+.2%}, "
                     f"IPOPT/native time {_fmt(r['time_ratio_vs_native'], '.1f')}x "
                     f"(cpu {_fmt(r['cpu_ratio_vs_native'], '.1f')}x)" + ("" if good else "  <- not met"))
    if parts:
        out.append("target SCP merit within 1 % of IPOPT's (or better) at >= 5x less time: "
                   + ("MET" if ok else "NOT MET") + "\n  " + "\n  ".join(parts))
    return out


def bench(out: Path, quick: bool = False, settings: BenchSettings | None = None) -> dict:
    """Run the benchmark, print the table and the targets, write `out/bench.json`; returns the result."""
    from tqdm import tqdm

    from ..files import write_json

    t_start = time.perf_counter()
    out = Path(out)
    settings = settings or (BenchSettings.quick_settings() if quick else BenchSettings())
    note, blas_info = blas_note()
    print(f"bench: {note}")
    have_casadi = casadi_available()
    if not have_casadi:
        print("bench: casadi is not installed (optional extra `bench`: pip install 'rhalc_viz[bench]'); "
              "skipping the IPOPT rows")
    load_start = os.getloadavg() if hasattr(os, "getloadavg") else None
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(f"bench: {cores} cores available, load average {load_start[0]:.1f} at the start" if load_start else
          f"bench: {cores} cores available")
    print(f"bench: {settings.problems_per_row} problems per row from seeds {list(settings.seeds)}; times are "
          "wall (perf_counter) and CPU (process_time) per step; solvers interleaved per problem")

    # --- capture
    t0 = time.perf_counter()
    steps_per_seed = (50 + 100 + settings.racing_steps) + (25 + OED_STEPS)
    with tqdm(total=steps_per_seed * len(settings.seeds), desc="capture runs", unit="step", file=sys.stderr,
              leave=False) as bar:
        problems = capture_problems(settings.seeds, settings.per_seed, progress=bar.update,
                                    racing_steps=settings.racing_steps)
    capture_s = time.perf_counter() - t0

    n_solves = count_solves(problems, settings, have_casadi)
    with tqdm(total=n_solves, desc="bench solves", unit="solve", file=sys.stderr) as bar:
        rows, extra = bench_rows(problems, settings, have_casadi, progress=bar)
    total_s = time.perf_counter() - t_start

    print()
    print(format_table(rows))
    print()
    for line in summarize(rows):
        print(line)
    if hasattr(os, "getloadavg"):
        print(f"bench: load average {os.getloadavg()[0]:.1f} at the end on {cores} cores "
              "(other jobs inflate wall times; compare rows of one run, or the CPU column)")
    meta = dict(
        blas=blas_info,
        blas_note=note,
        machine=dict(
            cpu_count=os.cpu_count(),
            cpus_available=len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            platform=platform.platform(),
            python=platform.python_version(),
            load_average_start=list(load_start) if load_start else None,
            load_average_end=list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        ),
        versions=_versions(),
        quick=bool(settings.quick),
        seeds=list(settings.seeds),
        problems_per_row=settings.problems_per_row,
        max_problems_by_H={str(k): v for k, v in settings.max_problems.items()},
        ipopt_max_problems={str(k): v for k, v in settings.ipopt_max_problems.items()},
        configs=[list(c) for c in settings.configs],
        ipopt_configs=[list(c) for c in settings.ipopt_configs] if have_casadi else [],
        casadi=have_casadi,
        ipopt_options=IPOPT_OPTIONS if have_casadi else None,
        sources={
            "rhalc": "online-al on upenn, learning phase (gamma 10), H = 5, native backend",
            "tracking": f"online-al on upenn, first {settings.racing_steps} racing steps after learning (gamma 0)",
            "oed": f"oed, {OED_STEPS} learning steps in the 8 m x 8 m free area (gamma 10)",
        },
        problem_steps={m: [[p.source, p.step, p.n_data] for p in ps] for m, ps in problems.items()},
        data_sizes="the run's models at the captured step (its hyperparameters) conditioned on N rows of the "
                   "run's data: the N most recent before the step, or all so far plus the next ones if fewer",
        warm_start="the captured previous plan shifted by one step (truncated / padded with its last input for "
                   "H != 5); the controller's own start when the run had none; IPOPT runs from the same starts "
                   "as the SCP (read off Controller.plan with a probe SCP loop), with the same penalised rows",
        objective_gap="(SCP native merit - IPOPT merit) / max(1, |IPOPT merit|), both the controller's merit phi "
                      "(Controller._evaluate) with the rows of the start each came from; negative = the SCP "
                      "found the better point",
        timing="wall time per Controller.plan call (perf_counter); IPOPT: choosing the start, reference and rows "
               "with the controller's helpers + the solve; solvers interleaved per problem, order rotating",
        capture_s=capture_s,
        model_build_s=extra["model_build_s"],
        ipopt_build_s=extra["ipopt_build_s"],
        total_s=time.perf_counter() - t_start,
    )
    result = {"rows": rows, "meta": meta}
    write_json(out / "bench.json", result)
    print(f"\nbench: {len(rows)} rows in {total_s:.0f} s ({'quick' if settings.quick else 'full'}, "
          f"{settings.problems_per_row} problems per row), written to {out / 'bench.json'}")
    return result


def _versions() -> dict:
    out = {}
    for name in ("numpy", "scipy", "cvxpy", "clarabel", "casadi"):
        try:
            mod = __import__(name)
            out[name] = getattr(mod, "__version__", "?")
        except ImportError:
            out[name] = None
    return out
