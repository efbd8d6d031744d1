"""RHALC by sequential convex programming (paper eq. 4, convexified as eqs. 6-8, Algorithm 1).

At every control step the controller minimises

    J - gamma * (H_x + H_y + H_theta),   J = sum_k ||u_k||_R^2 + ||p_{k+1} - r_{k+1}||_Q^2

over the inputs u_k of the horizon, with the GP-mean dynamics
x_{k+1} = x_k + mu_x(x_p,k), y_{k+1} = y_k + mu_y(x_p,k), theta_{k+1} = theta_k + mu_theta(x_a,k),
v_{k+1} = v_k + dt a_k, the input bounds as hard constraints and the speed bounds and the track
half-planes (or, in OED, the area box) as exact penalties. Each SCP iteration linearises the GP
means and the information terms around the nominal rollout, adds the information term's
PSD-projected Hessian (`curvature`), and solves one QP (see `qp`); optionally a rejected step gets a
second-order correction (`SCPParams.second_order`). `ControllerConfig.max_iterations` caps the
iterations per step (real-time mode).

A step is one `StepProblem`; `Controller.starts` gives the starts Algorithm 1 runs from and
`Controller.scp` runs it. `ControllerConfig.engine` picks who computes each iteration's rollout and QP
data: the compiled kernels (`_kernels`, the default) or the numpy code below, their reference; the
information terms are one class each (`information`), the QP solvers the backends (`qp`, `dense_qp`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import threading
import time
from typing import NamedTuple

import numpy as np

from ..car import ACCEL, STEER, THETA, V, X, Y, CarParams, feature_speed
from ..models.dynamics import DynamicsModels
from ..models.stack import StackLinearization
from ..threads import one_blas_thread
from ..track import HalfPlanes
from .config import Backend, ControllerConfig, Plan, SCPParams
from .curvature import psd_factor
from .dense_qp import DenseQP
from .engine import KernelLinearization, compile_kernels, kernels
from .information import INFORMATION_TERMS, InformationTerm
from .margins import Margins, PenalisedRows, penalised_rows, position_covariance
from .pilot import drive_off_inputs, pursuit_inputs
from .qp import CvxpyQP, NativeQP, QPData, model_objective

@dataclasses.dataclass(frozen=True, eq=False)
class StepProblem:
    """One control step's problem, fixed before the SCP runs (`Controller.problem`)."""

    state: np.ndarray
    """(x, y, theta, v)."""
    models: DynamicsModels
    config: ControllerConfig
    reference: np.ndarray | None
    """(H, 2) the tracking reference r_1..r_H (None in OED)."""
    track: object | None = None
    s_hint: float | None = None
    timer: dict = dataclasses.field(default_factory=lambda: {"gp": 0.0, "qp": 0.0})
    """Seconds spent so far in GP work and in QP solves."""

    @property
    def term(self) -> InformationTerm:
        return INFORMATION_TERMS[self.config.objective]

    @property
    def compiled(self):
        """The compiled kernels where the config asks for them and they run this term, else None."""
        if self.config.engine != "compiled" or self.term.kernel_code is None:
            return None
        return kernels()


@dataclasses.dataclass(eq=False)
class Rollout:
    """The GP-mean rollout of one input sequence and everything derived from it (`Controller.rollout`)."""

    U: np.ndarray
    v: np.ndarray  # (H+1,)
    theta: np.ndarray  # (H+1,)
    pos: np.ndarray  # (H+1, 2)
    lin: StackLinearization | KernelLinearization
    """The three GPs at the GP inputs x_p = lin.Xs (`DynamicsModels.stack`)."""
    info: float
    cost: float  # J
    violation: np.ndarray
    """The penalised rows g(U) (empty without rows)."""
    merit: float
    """phi = J - gamma info + tau sum max(g, 0) (NaN without rows)."""
    margins: Margins | None = None
    """The uncertainty margins of its horizon rows (kappa > 0 only)."""

    @property
    def tightening(self) -> np.ndarray | None:
        return None if self.margins is None else self.margins.tightening


@dataclasses.dataclass(frozen=True, eq=False)
class Start:
    """One start of Algorithm 1: its rollout with the penalised rows fixed for the step at its
    positions, and the track half-planes they came from (`Controller.starts`)."""

    rollout: Rollout
    rows: PenalisedRows
    planes: object | None
    """The track half-planes (None in OED)."""


class Sensitivities(NamedTuple):
    """Jacobians of the GP-mean rollout with respect to du (2H: a_0, alpha_0, a_1, ...)."""

    Dv: np.ndarray
    """(H+1, 2H) speeds."""
    Dth: np.ndarray
    """(H+1, 2H) headings."""
    Dxp: np.ndarray
    """(H, 4, 2H) the GP inputs (cos, sin, speed feature, steering) of GP_x and GP_y; its last
    two components are GP_theta's."""
    Dp: np.ndarray
    """(H, 2, 2H) positions p_1..p_H."""


class SCPResult(NamedTuple):
    """Where Algorithm 1 ended from one start."""

    rollout: Rollout
    """The accepted rollout."""
    iterations: int
    accepted: int
    rejected: int
    trust_radius: float
    status: str
    """converged or max-iterations."""
    merit_trace: tuple[float, ...]
    """The merit after the start and after every accepted iteration."""


class Controller:
    """RHALC / tracking / OED controller; keeps only the compiled QPs between calls.

    `plan` is the whole step: `problem`, then `starts`, then `scp` from each, the best kept. The parts
    are public for the benchmark and the tests: `rollout` gives the merit of any inputs, `start_at`
    a start at any rollout, `quadratic_model` an iteration's QP data."""

    def __init__(self, backend: Backend = "dense", car: CarParams = CarParams()) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {sorted(BACKENDS)}, got {backend!r}")
        self.backend = backend
        self.car = car
        self._qps: dict[tuple, object] = {}

    # ------------------------------------------------------------------ public

    @one_blas_thread
    def plan(
        self,
        state: np.ndarray,
        models: DynamicsModels,
        config: ControllerConfig,
        *,
        track=None,
        s_hint: float | None = None,
        previous: Plan | None = None,
        guess: np.ndarray | None = None,
    ) -> Plan:
        """Solve one receding-horizon problem from `state`. A configuration error (a track mode
        without a track, a `guess` of the wrong shape, a state that is not (x, y, theta, v)) raises
        ValueError; a numerical fault never raises but gives `fallback`'s plan."""
        state = np.asarray(state, dtype=float)
        _check_call(state, config, track, guess, s_hint)
        t_start = time.perf_counter()
        timer = {"gp": 0.0, "qp": 0.0}
        try:
            problem = self.problem(state, models, config, track, s_hint, timer)
            best = best_start = None
            starts = self.starts(problem, previous, guess)
            for start in starts:
                if self._start_policy(problem) == "stalled" and best is not None and best.accepted > 0:
                    break  # the next start only where the first could not take a single step
                result = self.scp(problem, start)
                if best is None or result.rollout.merit < best.rollout.merit:
                    best, best_start = result, start
            return self._make_plan(best, problem, best_start.planes, t_start)
        except Exception as exc:  # a fault never escapes into the loop
            return self.fallback(state, config, previous, f"{type(exc).__name__}: {exc}", timer, t_start)

    def problem(self, state, models: DynamicsModels, config: ControllerConfig, track=None,
                s_hint: float | None = None, timer: dict | None = None) -> StepProblem:
        """The step's problem: the state, the models, the config and (on a track) the reference."""
        state = np.asarray(state, dtype=float)
        _check_call(state, config, track, None, s_hint)
        if not np.all(np.isfinite(state)):
            raise FloatingPointError("the state is not finite")
        reference = None
        if config.mode != "oed":
            k = _track_kernels(config, s_hint)
            if k is None:
                reference = track.reference(track.project(state[[X, Y]], s_hint).s, config.v_ref, config.dt,
                                            config.horizon)
            else:
                reference = k.track_reference(track.kernel_arrays, state[X], state[Y], float(s_hint), config.v_ref,
                                              config.dt, config.horizon)
        return StepProblem(state, models, config, reference, track, s_hint,
                           {"gp": 0.0, "qp": 0.0} if timer is None else timer)

    def starts(self, problem: StepProblem, previous: Plan | None = None,
               guess: np.ndarray | None = None) -> tuple[Start, ...]:
        """The starts `plan` runs Algorithm 1 from, as `ControllerConfig.second_start` picks them,
        each with its penalised rows fixed at its positions."""
        config = problem.config
        inputs, pursuit = self._start_inputs(problem, previous, guess)
        rollouts = [self.rollout(problem, U0) for U0 in inputs]
        baseline = None if pursuit is None else rollouts[pursuit]
        if baseline is not None and config.kappa > 0 and config.allowance_speed < 1:
            baseline = self.rollout(problem, self._pursuit(problem, config.allowance_speed * config.v_ref))
        starts = [self.start_at(problem, r, baseline) for r in rollouts]
        if self._start_policy(problem) == "best":
            starts = [min(starts, key=lambda st: st.rollout.merit)]
        return tuple(starts)

    def rollout(self, problem: StepProblem, U, rows: PenalisedRows | None = None) -> Rollout:
        """The GP-mean rollout of the inputs U (H, 2) (paper eqs. 10-11), its information term, cost
        and, with the penalised `rows`, their values and the merit phi."""
        U = np.asarray(U, dtype=float)
        k = problem.compiled
        if k is not None:
            rollout = self._rollout_compiled(k, problem, U, rows)
            if rollout is not None:
                return rollout
        return self._rollout_numpy(problem, U, rows)

    def scp(self, problem: StepProblem, start: Start) -> SCPResult:
        """Algorithm 1 from `start`."""
        return self._scp(problem, start.rollout, start.rows)

    def fallback(self, state, config: ControllerConfig, previous: Plan | None, reason: str, timer=None, t_start=None) -> Plan:
        """The shifted previous plan, or full braking when there is none."""
        H = config.horizon
        if previous is not None and previous.inputs.shape == (H, 2) and np.all(np.isfinite(previous.inputs)):
            inputs = previous.shifted()
        else:
            inputs = np.tile([self.car.a_min, 0.0], (H, 1))
        timer = timer or {"gp": 0.0, "qp": 0.0}
        elapsed = time.perf_counter() - t_start if t_start else 0.0
        state = np.where(np.isfinite(state), state, 0.0)
        return Plan(
            inputs=inputs,
            states=np.tile(state, (H + 1, 1)),
            gp_mean=np.zeros((H, 3)),
            gp_std=np.full((H, 3), np.nan),
            entropy=np.full(3, np.nan),
            info=float("nan"),
            merit=float("nan"),
            iterations=0,
            accepted=0,
            rejected=0,
            trust_radius=float("nan"),
            time_gp=timer["gp"],
            time_qp=timer["qp"],
            time_other=max(0.0, elapsed - timer["gp"] - timer["qp"]),
            status="fallback",
            reason=reason,
        )

    # ------------------------------------------------------------------ SCP

    def _start_policy(self, problem: StepProblem) -> str:
        config = problem.config
        policy = "best" if config.max_iterations is not None else config.second_start
        if policy == "auto":
            policy = "both" if problem.state[V] < 0.5 * config.v_ref else "stalled" if config.mode == "oed" else "best"
        return policy

    def _start_inputs(self, problem: StepProblem, previous, guess):
        config, state, track = problem.config, problem.state, problem.track
        H = config.horizon
        starts = []
        if guess is not None:
            starts.append(np.array(guess, dtype=float).reshape(H, 2))
        elif previous is not None and previous.inputs.shape == (H, 2) and np.all(np.isfinite(previous.inputs)):
            starts.append(previous.shifted())
        pursuit = None
        if track is not None and config.mode != "oed" and (config.second_start != "never" or not starts):
            pursuit = len(starts)
            starts.append(self._pursuit(problem, config.v_ref))
        if config.mode == "oed" and (config.second_start != "never" or not starts):
            # Among its own data the information term can be stationary in the inputs (at rest, or
            # circling at full lock and top speed): no first-order step leaves, and the car would
            # stay there. The speed loop, straight ahead, starts somewhere else.
            starts.append(drive_off_inputs(state, config.v_ref, config.dt, H, self.car))
        return [np.clip(U, self.car.u_min, self.car.u_max) for U in starts], pursuit

    def _pursuit(self, problem: StepProblem, v_ref: float) -> np.ndarray:
        """The pure-pursuit driver's inputs at speed v_ref (`pilot.pursuit_inputs`)."""
        config, car = problem.config, self.car
        k = _track_kernels(config, problem.s_hint)
        if k is None:
            return pursuit_inputs(problem.state, problem.track, problem.s_hint, v_ref, config.dt, config.horizon, car)
        return k.pursuit_inputs(problem.track.kernel_arrays, problem.state, float(problem.s_hint), v_ref, config.dt,
                                config.horizon, car.l_f, car.l_r, car.a_min, car.a_max, car.steer_min, car.steer_max)

    def _half_planes(self, problem: StepProblem, positions: np.ndarray) -> HalfPlanes:
        """The track's border rows linearised at the nominal `positions` (`Track.half_planes`)."""
        config, track = problem.config, problem.track
        k = _track_kernels(config, problem.s_hint)
        if k is None:
            return track.half_planes(positions, config.margin, problem.s_hint)
        rows = k.half_planes(track.kernel_arrays, np.ascontiguousarray(positions), float(problem.s_hint))
        return HalfPlanes.at(*rows, config.margin)

    def _with_rows(self, problem: StepProblem, rollout: Rollout, rows: PenalisedRows) -> None:
        """Set the rollout's values of the penalised rows (and their margins) and its merit."""
        config = problem.config
        if rows.tightens:
            rollout.margins = rows.margins(rollout)
        rollout.violation = rows.value(rollout, rollout.margins)
        penalty = config.scp.penalty * float(np.maximum(rollout.violation, 0.0).sum())
        rollout.merit = rollout.cost - config.info_weight * rollout.info + penalty

    def _rollout_numpy(self, problem: StepProblem, U, rows) -> Rollout:
        config, state, models, timer = problem.config, problem.state, problem.models, problem.timer
        dt = config.dt
        a, alpha = U[:, ACCEL], U[:, STEER]
        v = state[V] + dt * np.concatenate([[0.0], np.cumsum(a)])
        t0 = time.perf_counter()
        xa = np.column_stack([feature_speed(v[:-1], a, dt, models.input_set), alpha])
        # GP_theta's means first: the headings they give are inputs of all three GPs.
        theta = state[THETA] + np.concatenate([[0.0], np.cumsum(models.gp_theta.mean(xa))])
        xp = np.column_stack([np.cos(theta[:-1]), np.sin(theta[:-1]), xa])
        lin = models.stack.linearize(xp)
        timer["gp"] += time.perf_counter() - t0
        pos = state[[X, Y]] + np.vstack([np.zeros((1, 2)), np.cumsum(lin.mean[:2].T, axis=0)])
        info = problem.term.value(models.stack, lin)
        if config.mode == "oed":
            cost = 0.0
        else:
            q = np.asarray(config.q_weight)
            r = np.asarray(config.r_weight)
            cost = float(np.sum(U**2 * r) + np.sum((pos[1:] - problem.reference) ** 2 * q))
        rollout = Rollout(U, v, theta, pos, lin, info, cost, np.zeros(0), float("nan"))
        if rows is not None:
            self._with_rows(problem, rollout, rows)
        return rollout

    def _rollout_compiled(self, k, problem: StepProblem, U, rows) -> Rollout | None:
        """`_rollout_numpy` by the compiled kernel, or None where the horizon covariance of a GP is
        not numerically positive definite (the numpy engine then guards the log det by eigenvalues)."""
        config, models = problem.config, problem.models
        H = config.horizon
        a = models.stack.kernel_arrays
        has_rows = rows is not None
        Mv, Mp, e = (rows.Mv, rows.Mp, rows.e) if has_rows else (_zeros(0, H), _zeros(0, 2 * H), _zeros(0))
        kappa, normal, cap = _margin_arrays(rows)
        reference = _zeros(H, 2) if problem.reference is None else problem.reference
        t0 = time.perf_counter()
        (v, theta, Xs, pos, Ksx, Vt, Kss, cov, LA, var, mean, logdet, ok, mean_grad, info, cost, violation,
         merit, weights, std, tightening) = k.evaluate(
            U, problem.state, config.dt, models.input_set == "mid-speed", a.X, a.inv_l, a.Zt, a.c, a.LinvT_panels,
            a.panel_width, a.alpha, a.sf2, a.noise_var, a.il2, problem.term.kernel_code, config.info_weight,
            config.mode != "oed", _weights(config.q_weight), _weights(config.r_weight),
            np.ascontiguousarray(reference, dtype=float), has_rows, Mv, Mp, e, normal, kappa, cap,
            config.scp.penalty)
        problem.timer["gp"] += time.perf_counter() - t0
        if not ok:
            return None
        lin = KernelLinearization(Xs, Ksx, Vt, Kss, cov, LA, var, mean, logdet, mean_grad)
        margins = Margins(weights, std, tightening) if kappa.size else None
        return Rollout(U, v, theta, pos, lin, info, cost, violation, merit, margins)

    def quadratic_model(self, problem: StepProblem, rollout: Rollout, rows: PenalisedRows) -> tuple[dict, bool]:
        """The QP data (`QPData`'s W, w0, c, T, G, h) at `rollout` that do not depend on rho, with the
        curvature rows appended to W, and whether they carry the information term's curvature."""
        if isinstance(rollout.lin, KernelLinearization):
            return self._quadratic_model_compiled(problem, rollout, rows)
        base, sens = self._linear_model(problem, rollout, rows)
        curvature = self._curvature_rows(problem, rollout, sens)
        return _with_rows(base, curvature), curvature is not None

    def _quadratic_model_compiled(self, problem: StepProblem, rollout: Rollout, rows) -> tuple[dict, bool]:
        config, models = problem.config, problem.models
        H = config.horizon
        a = models.stack.kernel_arrays
        lin = rollout.lin
        Dv, Dal, Dvf = _input_maps(H, config.dt, models.input_set)
        tracking = config.mode != "oed"
        sq, sr, _ = _tracking_weights(H, tuple(config.q_weight), tuple(config.r_weight))
        curved = config.scp.curvature != "none" and config.info_weight != 0
        kappa, _, cap = _margin_arrays(rows)
        weights, std = (rollout.margins.weights, rollout.margins.std) if kappa.size else (_zeros(3, H, H), _zeros(0))
        reference = problem.reference if tracking else _zeros(H, 2)
        t0 = time.perf_counter()
        W, w0, c, T, G, h = problem.compiled.linear_model(
            rollout.U, rollout.theta, rollout.pos, lin.Xs, lin.Ksx, lin.Vt, lin.Kss, lin.LA, lin.var,
            lin.mean_grad, weights, std, rollout.violation, a.X, a.Linv_panels, a.LinvT_panels, a.panel_width,
            a.il2, a.noise_var, Dv, Dal, Dvf, problem.term.kernel_code, config.info_weight, curved, tracking, sq, sr,
            np.ascontiguousarray(reference, dtype=float), rows.Mv, rows.Mp, kappa, cap)
        problem.timer["gp"] += time.perf_counter() - t0
        return dict(W=W, w0=w0, c=c, T=T, G=G, h=h), curved

    def sensitivities(self, problem: StepProblem, rollout: Rollout) -> Sensitivities:
        """Jacobians of the rollout with respect to du (paper eq. 6), by the numpy engine."""
        config = problem.config
        H = config.horizon
        nd = 2 * H
        grad = rollout.lin.mean_grad  # (3, H, 4); GP_theta's along its inputs x_a = x_p[2:]
        Dv, Dal, Dvf = _input_maps(H, config.dt, problem.models.input_set)
        inc_th = grad[2, :, 2:3] * Dvf + grad[2, :, 3:] * Dal
        Dth = np.vstack([np.zeros((1, nd)), np.cumsum(inc_th, axis=0)])
        c, s = np.cos(rollout.theta[:-1])[:, None], np.sin(rollout.theta[:-1])[:, None]
        Dxp = np.stack([-s * Dth[:-1], c * Dth[:-1], Dvf, Dal], axis=1)  # (H, 4, nd)
        inc = np.einsum("gkc,kcn->kgn", grad[:2], Dxp)  # position increments (x, y)
        Dp = np.cumsum(inc, axis=0)  # (H, 2, nd)
        return Sensitivities(Dv, Dth, Dxp, Dp)

    def _linear_model(self, problem: StepProblem, rollout: Rollout, rows: PenalisedRows):
        """The QP data at `rollout` that do not depend on rho, and the rollout's sensitivities."""
        config, models = problem.config, problem.models
        H = config.horizon
        nd = 2 * H
        sens = self.sensitivities(problem, rollout)
        Dp_flat = sens.Dp.reshape(2 * H, nd)
        if config.mode == "oed":
            W = np.zeros((4 * H, nd))
            w0 = np.zeros(4 * H)
        else:
            sq, sr, W = _tracking_weights(H, tuple(config.q_weight), tuple(config.r_weight))
            W = W.copy()
            W[: 2 * H] = sq[:, None] * Dp_flat
            w0 = np.concatenate([sq * (rollout.pos[1:] - problem.reference).ravel(), sr * rollout.U.ravel()])
        T = sens.Dxp[:, :3].reshape(3 * H, nd)
        G = rows.Mv @ sens.Dv[1:] + rows.Mp @ Dp_flat
        if rows.tightens:
            rows.add_jacobian(G, rollout, models, sens.Dxp, problem.timer)
        h = -rollout.violation
        if config.info_weight == 0:  # the gradient of -gamma * info in du
            c = np.zeros(nd)
        else:
            c = -config.info_weight * np.einsum("kc,kcn->n", problem.term.gradient(models.stack, rollout.lin), sens.Dxp)
        return dict(W=W, w0=w0, c=c, T=T, G=G, h=h), sens

    def _curvature_rows(self, problem: StepProblem, rollout: Rollout, sens: Sensitivities) -> np.ndarray | None:
        """The rows L (L^T L = B / 2) that add the curvature model B of -gamma * info to the QP
        (`curvature`), or None without one."""
        config = problem.config
        if config.scp.curvature == "none" or config.info_weight == 0:
            return None
        t0 = time.perf_counter()
        hessian = problem.term.hessian(problem.models.stack, rollout.lin, sens.Dxp)
        problem.timer["gp"] += time.perf_counter() - t0
        return psd_factor(-config.info_weight * hessian)

    def _qp(self, shape):
        if shape not in self._qps:
            self._qps[shape] = BACKENDS[self.backend](*shape)
        return self._qps[shape]

    def start_at(self, problem: StepProblem, rollout: Rollout, baseline: Rollout | None = None) -> Start:
        """The start at a rollout: the penalised rows fixed for the step at its nominal positions
        (`baseline`, the pure-pursuit start's rollout, sets how much uncertainty the track itself asks
        for), and its merit with them."""
        config = problem.config
        planes = None if config.mode == "oed" else self._half_planes(problem, rollout.pos[1:])
        rows = penalised_rows(config, self.car, planes, baseline)
        self._with_rows(problem, rollout, rows)
        if not np.isfinite(rollout.merit):
            raise FloatingPointError("the merit of the initial guess is not finite")
        return Start(rollout, rows, planes)

    def _scp(self, problem: StepProblem, ev: Rollout, rows: PenalisedRows) -> SCPResult:
        """Algorithm 1 from the prepared start `ev`."""
        config, timer = problem.config, problem.timer
        p = config.scp
        car = self.car
        H = config.horizon
        rho = p.rho0
        accepted = rejected = 0
        trace = [ev.merit]
        status = "max-iterations"
        quad, curved = self.quadratic_model(problem, ev, rows)  # rebuilt only when the linearisation point moves
        u_star = ev.U.ravel()
        u_min, u_max = np.tile(car.u_min, H), np.tile(car.u_max, H)
        qp = None
        j = 0
        for j in range(1, min(p.j_max, config.max_iterations or p.j_max) + 1):
            data = QPData(
                lb=np.maximum(-rho, u_min - u_star), ub=np.minimum(rho, u_max - u_star), rho=rho, tau=p.penalty,
                **quad,
            )
            if qp is None:
                qp = self._qp((2 * H, data.W.shape[0], data.T.shape[0], data.G.shape[0]))
            t0 = time.perf_counter()
            sol = qp.solve(data)
            timer["qp"] += time.perf_counter() - t0
            if not sol.ok or not np.all(np.isfinite(sol.du)):
                rejected += 1  # never use an unfinished solve: treat it as a failed step
                rho *= p.beta_fail
                continue
            phi_model = model_objective(data, sol.du, sol.s) - config.info_weight * ev.info
            pred = ev.merit - phi_model
            # The relative test, relative to the smaller of the progress so far and |phi| (a start
            # deep in the penalties makes the progress huge while the merit left is small). Without
            # curvature only once the trust region is no larger than at the start: while steps keep
            # succeeding the linear model's predicted decrease is just the radius times the slope.
            rel_tol = p.eps_rel * min(trace[0] - ev.merit, abs(ev.merit)) if curved or rho <= p.rho0 else 0.0
            if abs(pred) <= max(p.eps, rel_tol):
                status = "converged"
                break
            cand = self.rollout(problem, (u_star + sol.du).reshape(H, 2), rows)
            actual = ev.merit - cand.merit
            ratio = actual / pred if np.isfinite(cand.merit) else -np.inf
            if ratio < p.r0 and p.second_order:
                corrected = self._corrected_step(problem, rows, data, sol, ev, cand, qp)
                if corrected is not None:
                    cand, ratio = corrected
            if ratio < p.r0:
                rejected += 1
                rho = rejected_radius(rho, sol.du, data.T, p)
                continue
            accepted += 1
            ev = cand
            trace.append(ev.merit)
            u_star = ev.U.ravel()
            quad, curved = self.quadratic_model(problem, ev, rows)
            rho = trust_update(rho, ratio, p)
        return SCPResult(ev, j, accepted, rejected, rho, status, tuple(trace))

    def _corrected_step(self, problem: StepProblem, rows, data, sol, ev, cand, qp):
        """A second-order correction (Nocedal & Wright, Numerical Optimization, Sec. 18.3) of the step
        `sol` that `cand` rejected: where the rollout violates a penalised row by more than the
        subproblem predicted (the row is curved in the inputs), solve the subproblem once more with
        every row shifted by the error its linearisation made at that step, from the same point.
        Returns the corrected rollout and its actual / predicted ratio when it passes the acceptance
        test, else None."""
        if not np.isfinite(cand.merit) or not np.any(np.maximum(cand.violation, 0.0) > sol.s + _VIOLATION_TOL):
            return None
        shifted = dataclasses.replace(data, h=data.h - (cand.violation - ev.violation - data.G @ sol.du))
        t0 = time.perf_counter()
        fix = qp.solve(shifted)
        problem.timer["qp"] += time.perf_counter() - t0
        if not fix.ok or not np.all(np.isfinite(fix.du)):
            return None
        pred = ev.merit - (model_objective(shifted, fix.du, fix.s) - problem.config.info_weight * ev.info)
        if not pred > 0:
            return None
        corrected = self.rollout(problem, (ev.U.ravel() + fix.du).reshape(ev.U.shape), rows)
        ratio = (ev.merit - corrected.merit) / pred if np.isfinite(corrected.merit) else -np.inf
        return (corrected, ratio) if ratio >= problem.config.scp.r0 else None

    def _make_plan(self, result: SCPResult, problem: StepProblem, planes, t_start) -> Plan:
        ev, reference, timer = result.rollout, problem.reference, problem.timer
        position_cov = tightening = None
        if planes is not None:
            position_cov = position_covariance(ev.lin, ev.theta) * problem.config.covariance_scale()[:, None, None]
            tightening = np.zeros(len(ev.U)) if ev.tightening is None else ev.tightening
            planes = planes.tightened(tightening)
        states = np.column_stack([ev.pos, ev.theta, ev.v])
        gp_mean = ev.lin.mean.T.copy()
        gp_std = np.sqrt(np.maximum(ev.lin.var.T, 0.0))
        entropy = ev.lin.entropy.copy()
        elapsed = time.perf_counter() - t_start
        if not (np.all(np.isfinite(ev.U)) and np.all(np.isfinite(states))):
            raise FloatingPointError("the plan is not finite")
        return Plan(
            inputs=ev.U.copy(),
            states=states,
            gp_mean=gp_mean,
            gp_std=gp_std,
            entropy=entropy,
            info=float(ev.info),
            merit=float(ev.merit),
            iterations=result.iterations,
            accepted=result.accepted,
            rejected=result.rejected,
            trust_radius=float(result.trust_radius),
            time_gp=timer["gp"],
            time_qp=timer["qp"],
            time_other=max(0.0, elapsed - timer["gp"] - timer["qp"]),
            status=result.status,
            merit_trace=result.merit_trace,
            reference=reference,
            half_planes=planes,
            position_cov=position_cov,
            tightening=tightening,
        )


BACKENDS = {"dense": DenseQP, "native": NativeQP, "cvxpy": CvxpyQP}
"""The QP backends by `Backend` name."""


def _check_call(state: np.ndarray, config: ControllerConfig, track, guess, s_hint) -> None:
    """The configuration errors of a `plan` call, as ValueError."""
    if state.shape != (4,):
        raise ValueError(f"state must be (x, y, theta, v), shape (4,), got shape {state.shape}")
    if config.mode != "oed" and track is None:
        raise ValueError(f"mode {config.mode!r} needs a track: pass track=Track.from_name(...), or use mode 'oed'")
    if guess is not None and np.shape(guess) != (config.horizon, 2):
        raise ValueError(f"guess must have shape (horizon, 2) = ({config.horizon}, 2), got {np.shape(guess)}")
    if s_hint is not None and not math.isfinite(s_hint):
        raise ValueError(f"s_hint must be the car's arc length on the track (a finite number) or None, got {s_hint}")


def _track_kernels(config: ControllerConfig, s_hint: float | None):
    """The compiled kernels for the track's queries (projection, reference, border rows, pure
    pursuit), where the engine is compiled and the car's arc length is known; else None (then
    `Track` answers them, searching the whole lap without a hint)."""
    return kernels() if config.engine == "compiled" and s_hint is not None else None


@functools.lru_cache(maxsize=64)
def _zeros(*shape: int) -> np.ndarray:
    """A zero array the compiled kernels take where a part is absent (writable, like the arrays it
    stands for: numba compiles read-only arrays apart; the kernels never write to their inputs)."""
    return np.zeros(shape)


def _margin_arrays(rows: PenalisedRows | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(each step's kappa, normals, caps) of the penalised rows' margins, for the compiled kernels
    (empty without margins)."""
    if rows is None or not rows.tightens:
        return _zeros(0), _zeros(0, 2), _zeros(0)
    return rows.kappa, np.ascontiguousarray(rows.normal, dtype=float), rows.cap


@functools.lru_cache(maxsize=16)
def _weights_cached(w: tuple) -> np.ndarray:
    return np.array(w, dtype=float)


def _weights(w) -> np.ndarray:
    return _weights_cached(tuple(w))


_VIOLATION_TOL = 1e-9
"""A rollout violates a penalised row by more than its subproblem predicted when by more than this (m, m/s)."""


@functools.lru_cache(maxsize=64)
def _input_maps(H: int, dt: float, input_set: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The constant parts of the rollout's Jacobian (read-only): the speeds v_0..v_H (H+1, 2H), the
    steering inputs (H, 2H) and the GPs' speed input (H, 2H): v_k, or v_mid = (v_k + v_{k+1}) / 2
    (`feature_speed`)."""
    nd = 2 * H
    Dv = np.zeros((H + 1, nd))
    for k in range(1, H + 1):
        Dv[k, 0 : 2 * k : 2] = dt
    Dal = np.zeros((H, nd))
    Dal[np.arange(H), 2 * np.arange(H) + 1] = 1.0
    Dvf = Dv[:-1].copy() if input_set == "paper" else 0.5 * (Dv[:-1] + Dv[1:])
    for a in (Dv, Dal, Dvf):
        a.setflags(write=False)
    return Dv, Dal, Dvf


@functools.lru_cache(maxsize=64)
def _tracking_weights(H: int, q_weight: tuple, r_weight: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The square roots of Q and R over the horizon (2H each) and the least-squares rows W (4H, 2H)
    of the tracking cost with the position block left zero (read-only)."""
    sq = np.sqrt(np.tile(q_weight, H))
    sr = np.sqrt(np.tile(r_weight, H))
    W = np.vstack([np.zeros((2 * H, 2 * H)), np.diag(sr)])
    for a in (sq, sr, W):
        a.setflags(write=False)
    return sq, sr, W


def _with_rows(base: dict, rows: np.ndarray | None) -> dict:
    """The QP data `base` with `rows` appended to the least-squares part (W, w0)."""
    if rows is None:
        return base
    return dict(base, W=np.vstack([base["W"], rows]), w0=np.concatenate([base["w0"], np.zeros(len(rows))]))


def trust_update(rho: float, ratio: float, p: SCPParams) -> float:
    """Algorithm 1, lines 13-24: the trust radius after a step with actual/predicted ratio r."""
    if ratio < p.r0 or ratio < p.r1:
        return p.beta_fail * rho
    if ratio < p.r2:
        return rho
    return p.beta_succ * rho


def rejected_radius(rho: float, du: np.ndarray, T: np.ndarray, p: SCPParams) -> float:
    """The trust radius after rejecting the step du: beta_fail times the smaller of rho and the step's
    own length in the trust region's norm, max(|du|_inf, |T du|_inf). Algorithm 1 shrinks rho alone
    (line 15); a step that stopped inside the region (at an input bound, or at the subproblem's own
    minimum) would then come back unchanged for as many rejections as the region takes to reach it
    (Nocedal & Wright, Numerical Optimization, Alg. 4.1, shrink from the step's length)."""
    step = max(float(np.abs(du).max(initial=0.0)), float(np.abs(T @ du).max(initial=0.0)))
    return p.beta_fail * min(rho, step)


def warm_up(notify=None, after: float = 1.0) -> float:
    """Compile the kernels, or load them from numba's cache (`engine.compile_kernels`, on two cores
    where the cache is empty), for the types every mode, objective and track passes, so that nothing
    compiles later. `notify(message)` is called once if this takes longer than `after` seconds, which
    only a compile does (a cached load takes well under a second). Returns the seconds taken; 0 where
    numba cannot be imported."""
    if kernels() is None:
        return 0.0
    timer = threading.Timer(after, notify, ("compiling the controller, first run only (about 20 s)",)) if notify else None
    t0 = time.perf_counter()
    if timer is not None:
        timer.daemon = True
        timer.start()
    try:
        compile_kernels()
    finally:
        if timer is not None:
            timer.cancel()
    return time.perf_counter() - t0

