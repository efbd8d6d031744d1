"""RHALC by sequential convex programming (paper eq. 4, convexified as eqs. 6-8, Algorithm 1).

At every control step the controller minimises

    J - gamma * (H_x + H_y + H_theta),   J = sum_k ||u_k||_R^2 + ||p_{k+1} - r_{k+1}||_Q^2

over the inputs u_k of the horizon, with the GP-mean dynamics
x_{k+1} = x_k + mu_x(x_p,k), y_{k+1} = y_k + mu_y(x_p,k), theta_{k+1} = theta_k + mu_theta(x_a,k),
v_{k+1} = v_k + dt a_k, the input bounds as hard constraints and the speed bounds and the track
half-planes (or, in OED, the area box) as exact penalties. Each SCP iteration linearises the GP
means and the information terms around the nominal rollout and solves one QP (see `_qp`).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Literal

import numpy as np

from ..car import ACCEL, DT, STEER, CarParams, feature_speed
from ..models.dynamics import DynamicsModels
from .pilot import pursuit_inputs
from .qp import BACKENDS, QPData, model_objective

Mode = Literal["rhalc", "tracking", "oed"]
Objective = Literal["logdet", "marginal", "variance", "none"]
Backend = Literal["native", "cvxpy"]

DEFAULT_KAPPA = 4.0
"""Default track-margin factor kappa (see `ControllerConfig.kappa`), chosen from measurements:
online-al (gamma 10) learning on upenn, seeds 10-29, left the track while learning in 6/20 runs at
kappa 3, 1/20 at kappa 4 and 2/20 at kappa 5 (ucb: 0/20 at kappa 4 and 5); `reproduce`'s kappa
ablation (seeds 0-9) has the rest (README, "Safe active learning")."""
DEFAULT_ALLOWANCE_SPEED = 0.5
"""Default `ControllerConfig.allowance_speed`, chosen from measurements (seeds 0-29, kappa 4, with the
mid-speed inputs and the variance scale): AL left upenn while learning in 1/30 runs at 1.0, 0/30 at
0.5 (ucb 0/30), with lower RMSE on every GP (docs/modelling.md, "Safety while learning")."""
MAX_TIGHTENING = 0.8
"""The uncertainty margin takes at most this fraction of each horizon row's half corridor, so the
tightened borders never cross (the car keeps a corridor to drive in however uncertain the models);
uncertainty beyond it is penalised by rows of its own (`_Constraints`)."""


@dataclasses.dataclass(frozen=True)
class SCPParams:
    """Algorithm 1's parameters; defaults are the paper's (Sec. IV-A)."""

    rho0: float = 0.1
    """Initial trust radius rho^(0)."""
    beta_fail: float = 0.5
    """Trust-radius shrink factor."""
    beta_succ: float = 2.0
    """Trust-radius growth factor."""
    r0: float = 0.01
    """Reject a step when actual / predicted decrease is below r0."""
    r1: float = 0.1
    """Shrink the radius (but accept) below r1."""
    r2: float = 0.3
    """Grow the radius above r2."""
    j_max: int = 100
    """Iteration cap."""
    eps: float = 1e-4
    """Stop when the predicted decrease |delta~| <= eps."""
    eps_rel: float = 1e-2
    """Not in the paper: also stop when |delta~| <= eps_rel * min(phi^(0) - phi^(j), |phi^(j)|),
    i.e. when the predicted decrease is a small fraction of the decrease this step has already
    achieved and of the merit, once the trust radius is back at or below rho0. The linear model of
    the log det makes steps ride the trust region, so the paper's absolute rule alone spends most
    iterations shrinking rho after the merit has settled (DESIGN §7). 0 = the paper's rule."""
    penalty: float = 1e6
    """Exact-penalty weight tau for the speed, track and area constraints."""

    def __post_init__(self) -> None:
        if not 0 < self.r0 < self.r1 < self.r2 < 1:
            raise ValueError(f"SCPParams: need 0 < r0 < r1 < r2 < 1, got {self.r0}, {self.r1}, {self.r2}")
        if not (0 < self.beta_fail < 1 < self.beta_succ):
            raise ValueError("SCPParams: need 0 < beta_fail < 1 < beta_succ")
        if self.rho0 <= 0 or self.j_max < 1 or self.eps <= 0 or self.eps_rel < 0 or self.penalty <= 0:
            raise ValueError("SCPParams: rho0, eps, penalty must be positive, j_max >= 1, eps_rel >= 0")


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """What the controller optimises at each step."""

    mode: Mode = "rhalc"
    """rhalc: J - gamma * info; tracking: J only; oed: -gamma * info inside the area box."""
    gamma: float = 10.0
    """Weight of the information term (paper: 10)."""
    objective: Objective = "logdet"
    """Information term: the exact joint entropy (logdet), the sum of per-step marginal entropies,
    the sum of predictive variances, or none."""
    horizon: int = 5
    """Control horizon H."""
    dt: float = DT
    """Sampling time (s)."""
    q_weight: tuple[float, float] = (100.0, 100.0)
    """Diagonal of Q (position tracking)."""
    r_weight: tuple[float, float] = (0.1, 0.1)
    """Diagonal of R (input effort)."""
    v_ref: float = 1.0
    """Reference speed along the centre line (m/s)."""
    margin: float = 0.1
    """Distance kept from the track borders (m): the car's half width."""
    kappa: float = DEFAULT_KAPPA
    """Uncertainty-aware track margins (not in the paper): horizon row k's borders move inwards by
    kappa times the std of the predicted position along the track normal, propagated to first order
    from the GPs' joint posterior (`position_covariance`), at most MAX_TIGHTENING of the half
    corridor; uncertainty beyond that is penalised unless plain pure pursuit would meet it too
    (`_Constraints`). 0 = the paper's formulation."""
    allowance_speed: float = DEFAULT_ALLOWANCE_SPEED
    """With kappa > 0, the uncertainty that plain tracking meets anyway is not penalised: that of a
    pure-pursuit rollout at this fraction of v_ref (1 = the pursuit start itself). Below 1 the car
    is asked to slow down where the models do not know."""
    area: tuple[float, float, float, float] = (-4.0, 4.0, -4.0, 4.0)
    """OED free area (x_min, x_max, y_min, y_max) in m."""
    scp: SCPParams = SCPParams()
    """Algorithm 1's parameters."""
    second_start: Literal["auto", "best", "both", "never"] = "auto"
    """On a track, a pure-pursuit guess is a second start besides the shifted previous plan:
    both = run the SCP from both and keep the lower final merit (twice the time; removes stalls,
    DESIGN §10); best = only from the start of lower initial merit; auto = both while the car is
    slower than half of v_ref (where the SCP can stall), else best; never = only the previous plan."""

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.gamma < 0:
            raise ValueError(f"gamma must be >= 0, got {self.gamma}")
        if self.dt <= 0:
            raise ValueError(f"dt must be positive, got {self.dt}")
        if not (np.isfinite(self.kappa) and self.kappa >= 0):
            raise ValueError(f"kappa must be a finite number >= 0, got {self.kappa}")
        if not 0 < self.allowance_speed <= 1:
            raise ValueError(f"allowance_speed must be in (0, 1], got {self.allowance_speed}")
        if self.second_start not in ("auto", "best", "both", "never"):
            raise ValueError(f"second_start must be auto, best, both or never, got {self.second_start!r}")
        if self.mode not in ("rhalc", "tracking", "oed"):
            raise ValueError(f"mode must be rhalc, tracking or oed, got {self.mode!r}")
        if self.objective not in ("logdet", "marginal", "variance", "none"):
            raise ValueError(f"objective must be logdet, marginal, variance or none, got {self.objective!r}")
        x0, x1, y0, y1 = self.area
        if not (x0 < x1 and y0 < y1):
            raise ValueError(f"area must be (x_min, x_max, y_min, y_max) with min < max, got {self.area}")

    @property
    def info_weight(self) -> float:
        """gamma, or 0 when tracking or when there is no information term."""
        return 0.0 if self.mode == "tracking" or self.objective == "none" else self.gamma


@dataclasses.dataclass(frozen=True)
class Plan:
    """Everything one controller call decided and predicted."""

    inputs: np.ndarray
    """(H, 2) planned inputs (a, alpha); the first row is applied."""
    states: np.ndarray
    """(H+1, 4) GP-mean predicted states (x, y, theta, v), row 0 the current state."""
    gp_mean: np.ndarray
    """(H, 3) predicted increments (dx, dy, dtheta) along the horizon."""
    gp_std: np.ndarray
    """(H, 3) latent predictive std of each increment."""
    entropy: np.ndarray
    """(3,) exact entropy terms log det(Sigma + sigma_n^2 I) of GP_x, GP_y, GP_theta."""
    info: float
    """Information term the objective used (sum over the three GPs)."""
    merit: float
    """Penalised nonconvex objective phi at the returned inputs."""
    iterations: int
    accepted: int
    rejected: int
    trust_radius: float
    time_gp: float
    """Seconds in GP evaluations."""
    time_qp: float
    """Seconds in QP solves."""
    time_other: float
    status: Literal["converged", "max-iterations", "fallback"]
    reason: str = ""
    merit_trace: tuple[float, ...] = ()
    """Merit after the start and after every accepted SCP iteration."""
    reference: np.ndarray | None = None
    """(H, 2) reference points r_{k+1} (track modes)."""
    half_planes: object | None = None
    """The track half-planes used for this step (track modes), tightened when kappa > 0."""
    position_cov: np.ndarray | None = None
    """(H, 2, 2) first-order covariance of the predicted positions p_1..p_H (`position_covariance`)
    at the planned inputs (track modes)."""
    tightening: np.ndarray | None = None
    """(H,) how far each row's borders were moved inwards (m); zeros when kappa = 0."""

    @property
    def time_total(self) -> float:
        return self.time_gp + self.time_qp + self.time_other

    @property
    def control(self) -> np.ndarray:
        return self.inputs[0]

    def shifted(self) -> np.ndarray:
        """Warm start for the next step: drop the first input, repeat the last."""
        return np.vstack([self.inputs[1:], self.inputs[-1:]])


@dataclasses.dataclass
class _Eval:
    """The GP-mean rollout of one input sequence and everything derived from it."""

    U: np.ndarray
    v: np.ndarray  # (H+1,)
    theta: np.ndarray  # (H+1,)
    pos: np.ndarray  # (H+1, 2)
    lins: tuple  # Linearization of gp_x, gp_y, gp_theta
    info: float
    info_grads: tuple  # (H,4), (H,4), (H,2)
    cost: float  # J
    violation: np.ndarray  # penalised rows g(U)
    merit: float
    inputs: tuple  # the GP inputs (x_p, x_a) along the horizon
    tightening: np.ndarray | None = None  # (H,) uncertainty margin of each horizon row
    error_weights: tuple | None = None  # see _Constraints.tighten
    normal_std: np.ndarray | None = None  # (H,) std of n_k . p_{k+1}

    def set_constraints(self, constraints: "_Constraints", config: "ControllerConfig") -> None:
        self.violation = constraints.value(self)
        penalty = config.scp.penalty * float(np.maximum(self.violation, 0.0).sum())
        self.merit = self.cost - config.info_weight * self.info + penalty


class _Constraints:
    """The penalised rows g(U) = Mv v_{1..H} + Mp vec(p_{1..H}) + t(U) - e <= 0, fixed for one
    control step. With kappa > 0 both border rows of horizon step k carry the uncertainty margin
    t_k(U) = min(kappa * sigma_k(U), cap_k), sigma_k the std of n_k . p_{k+1} (`position_covariance`),
    and H more rows kappa * sigma_k(U) - allowed_k <= 0 penalise uncertainty beyond what the cap
    absorbs, allowed_k = max(cap_k, kappa * sigma_k of the pure-pursuit start): the margin never makes
    the borders cross, more uncertainty than the cap always costs, except as much as plain tracking
    would meet anyway (a turn into headings or steering the data do not cover yet). The excess
    rows have zero Mv and Mp; their e is allowed_k."""

    def __init__(self, Mv, Mp, e, normal=None, kappa: float = 0.0, cap=None):
        self.Mv, self.Mp, self.e = Mv, Mp, e
        self.normal, self.kappa, self.cap = normal, kappa, cap
        if self.tightens:  # ... the lower and the upper border rows, then the excess rows, last
            H = len(cap)
            self.lower_rows, self.upper_rows, self.excess_rows = slice(-3 * H, -2 * H), slice(-2 * H, -H), slice(-H, None)

    @property
    def tightens(self) -> bool:
        return self.kappa > 0

    def tighten(self, ev: _Eval) -> np.ndarray:
        """t(U) at the rollout `ev` (stored on it with the error weights and sigma)."""
        ev.error_weights, ev.normal_std = normal_std(ev, self.normal)
        ev.tightening = np.minimum(self.kappa * ev.normal_std, self.cap)
        return ev.tightening

    def value(self, ev: _Eval) -> np.ndarray:
        g = self.Mv @ ev.v[1:] + self.Mp @ ev.pos[1:].ravel() - self.e
        if self.tightens:
            t = self.tighten(ev)
            g[self.lower_rows] += t
            g[self.upper_rows] += t
            g[self.excess_rows] += self.kappa * ev.normal_std
        return g

    def add_jacobian(self, G: np.ndarray, ev: _Eval, models, Dxp, Dxa, timer) -> None:
        """G += d g / d du of the margin terms."""
        d = self.sigma_jacobian(ev, models, Dxp, Dxa, timer) * self.kappa
        G[self.excess_rows] += d
        d[self.kappa * ev.normal_std >= self.cap] = 0.0  # a capped margin does not move
        G[self.lower_rows] += d
        G[self.upper_rows] += d

    def sigma_jacobian(self, ev: _Eval, models, Dxp, Dxa, timer) -> np.ndarray:
        """d sigma / d du, (H, 2H). Through the GP covariances at the horizon inputs; the lever of the
        heading error (d mu / d theta) is held at its nominal value (it needs the mean's Hessian)."""
        t0 = time.perf_counter()
        w_x, w_y, w_th = ev.error_weights
        xp, xa = ev.inputs
        lin_x, lin_y, lin_th = ev.lins
        g_x = models.gp_x.quadratic_form_grad(xp, w_x, lin_x)
        g_y = models.gp_y.quadratic_form_grad(xp, w_y, lin_y)
        g_th = models.gp_theta.quadratic_form_grad(xa, w_th, lin_th)
        timer["gp"] += time.perf_counter() - t0
        dvar = np.einsum("kmc,mcn->kn", g_x + g_y, Dxp) + np.einsum("kmc,mcn->kn", g_th, Dxa)
        return dvar / (2.0 * np.maximum(ev.normal_std, 1e-12))[:, None]


class Controller:
    """RHALC / tracking / OED controller; keeps only the compiled QPs between calls."""

    def __init__(self, backend: Backend = "native", car: CarParams = CarParams()) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {sorted(BACKENDS)}, got {backend!r}")
        self.backend = backend
        self.car = car
        self._qps: dict[tuple, object] = {}

    # ------------------------------------------------------------------ public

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
        """Solve one receding-horizon problem from `state`; never raises for numerical faults."""
        t_start = time.perf_counter()
        timer = {"gp": 0.0, "qp": 0.0}
        state = np.asarray(state, dtype=float)
        try:
            if not np.all(np.isfinite(state)):
                raise FloatingPointError("the state is not finite")
            if config.mode != "oed" and track is None:
                raise ValueError(f"mode {config.mode!r} needs a track")
            starts, pursuit = self._starts(state, config, track, s_hint, previous, guess)
            reference = None
            if config.mode != "oed":
                s_t = track.project(state[:2], s_hint).s
                reference = track.reference(s_t, config.v_ref, config.dt, config.horizon)
            rollouts = [self._evaluate(U0, state, models, config, reference, None, timer) for U0 in starts]
            baseline = None if pursuit is None else rollouts[pursuit]
            if baseline is not None and config.kappa > 0 and config.allowance_speed < 1:
                slow = pursuit_inputs(state, track, s_hint, config.allowance_speed * config.v_ref, config.dt,
                                      config.horizon, self.car)
                baseline = self._evaluate(slow, state, models, config, reference, None, timer)
            prepared = [self._prepare(ev, config, track, s_hint, baseline) for ev in rollouts]
            policy = config.second_start
            if policy == "auto":
                policy = "both" if state[3] < 0.5 * config.v_ref else "best"
            if policy == "best":
                prepared = [min(prepared, key=lambda p: p[0].merit)]
            best = None
            for ev0, constraints, planes in prepared:
                result = self._scp(ev0, state, models, config, reference, constraints, timer)
                if best is None or result[0].merit < best[0].merit:
                    best = result + (planes,)
            ev, iterations, accepted, rejected, rho, status, trace, planes = best
            plan = self._make_plan(ev, iterations, accepted, rejected, rho, status, reference, planes, timer, t_start)
            return dataclasses.replace(plan, merit_trace=trace)
        except Exception as exc:  # a fault never escapes into the loop
            return self.fallback(state, config, previous, f"{type(exc).__name__}: {exc}", timer, t_start)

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

    def _starts(self, state, config, track, s_hint, previous, guess):
        H = config.horizon
        starts = []
        if guess is not None:
            starts.append(np.array(guess, dtype=float).reshape(H, 2))
        elif previous is not None and previous.inputs.shape == (H, 2) and np.all(np.isfinite(previous.inputs)):
            starts.append(previous.shifted())
        pursuit = None
        if track is not None and config.mode != "oed" and (config.second_start != "never" or not starts):
            pursuit = len(starts)
            starts.append(pursuit_inputs(state, track, s_hint, config.v_ref, config.dt, H, self.car))
        if not starts:  # OED with no warm start: cruise straight at the current speed
            starts.append(np.zeros((H, 2)))
        return [np.clip(U, self.car.u_min, self.car.u_max) for U in starts], pursuit

    def _constraints(self, config, planes, baseline: _Eval | None = None) -> _Constraints:
        """Speed bounds and the track half-planes `planes` (tightened by kappa times the position std,
        at most MAX_TIGHTENING of each row's half corridor, more uncertainty than the pure-pursuit
        start `baseline` has penalised), or (OED) the area box."""
        H = config.horizon
        car = self.car
        eye = np.eye(H)
        Mv = np.vstack([-eye, eye])
        ev = np.concatenate([np.full(H, -car.v_min), np.full(H, car.v_max)])
        Mp_v = np.zeros((2 * H, 2 * H))
        if config.mode == "oed":
            x0, x1, y0, y1 = config.area
            sel_x = np.kron(eye, [1.0, 0.0])
            sel_y = np.kron(eye, [0.0, 1.0])
            Mp_g = np.vstack([-sel_x, sel_x, -sel_y, sel_y])
            eg = np.concatenate([np.full(H, -x0), np.full(H, x1), np.full(H, -y0), np.full(H, y1)])
        else:
            N = np.zeros((H, 2 * H))
            for k in range(H):
                N[k, 2 * k : 2 * k + 2] = planes.normal[k]
            Mp_g = np.vstack([-N, N])
            eg = np.concatenate([-planes.lower, planes.upper])
        n_g = Mp_g.shape[0]
        Mv_all = np.vstack([Mv, np.zeros((n_g, H))])
        Mp_all = np.vstack([Mp_v, Mp_g])
        if planes is None or config.kappa == 0:
            return _Constraints(Mv_all, Mp_all, np.concatenate([ev, eg]))
        cap = MAX_TIGHTENING * 0.5 * (planes.upper - planes.lower)
        allowed = cap if baseline is None else np.maximum(cap, config.kappa * normal_std(baseline, planes.normal)[1])
        Mv_all = np.vstack([Mv_all, np.zeros((H, H))])
        Mp_all = np.vstack([Mp_all, np.zeros((H, 2 * H))])
        return _Constraints(Mv_all, Mp_all, np.concatenate([ev, eg, allowed]), planes.normal,
                            config.kappa, cap)

    def _evaluate(self, U, state, models, config, reference, constraints, timer) -> _Eval:
        """GP-mean rollout (paper eq. 10-11), information term, cost and merit phi (when the
        penalised rows are known)."""
        dt = config.dt
        a, alpha = U[:, ACCEL], U[:, STEER]
        v = state[3] + dt * np.concatenate([[0.0], np.cumsum(a)])
        t0 = time.perf_counter()
        xa = np.column_stack([feature_speed(v[:-1], a, dt, models.input_set), alpha])
        lin_th = models.gp_theta.linearize(xa)
        theta = state[2] + np.concatenate([[0.0], np.cumsum(lin_th.mean)])
        xp = np.column_stack([np.cos(theta[:-1]), np.sin(theta[:-1]), xa])
        lin_x = models.gp_x.linearize(xp)
        lin_y = models.gp_y.linearize(xp)
        timer["gp"] += time.perf_counter() - t0
        steps = np.column_stack([lin_x.mean, lin_y.mean])
        pos = state[:2] + np.vstack([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
        lins = (lin_x, lin_y, lin_th)
        info, grads = 0.0, []
        for gp, lin in zip(models, lins):
            value, grad = _information(config.objective, gp, lin)
            info += value
            grads.append(grad)
        if config.mode == "oed":
            cost = 0.0
        else:
            q = np.asarray(config.q_weight)
            r = np.asarray(config.r_weight)
            cost = float(np.sum(U**2 * r) + np.sum((pos[1:] - reference) ** 2 * q))
        ev = _Eval(U, v, theta, pos, lins, info, tuple(grads), cost, np.zeros(0), float("nan"), (xp, xa))
        if constraints is not None:
            ev.set_constraints(constraints, config)
        return ev

    def _linear_model(self, ev: _Eval, config, reference, constraints, models, timer):
        """Sensitivities of the rollout to du (paper eq. 6) and the QP data that do not depend on rho."""
        H, dt = config.horizon, config.dt
        nd = 2 * H
        lin_x, lin_y, lin_th = ev.lins
        Dv = np.zeros((H + 1, nd))
        for k in range(1, H + 1):
            Dv[k, 0 : 2 * k : 2] = dt
        Dal = np.zeros((H, nd))
        Dal[np.arange(H), 2 * np.arange(H) + 1] = 1.0
        # the GPs' speed input: v_k, or v_mid = (v_k + v_{k+1}) / 2 (`feature_speed`)
        Dvf = Dv[:-1] if models.input_set == "paper" else 0.5 * (Dv[:-1] + Dv[1:])
        inc_th = lin_th.mean_grad[:, :1] * Dvf + lin_th.mean_grad[:, 1:] * Dal
        Dth = np.vstack([np.zeros((1, nd)), np.cumsum(inc_th, axis=0)])
        c, s = np.cos(ev.theta[:-1])[:, None], np.sin(ev.theta[:-1])[:, None]
        Dxp = np.stack([-s * Dth[:-1], c * Dth[:-1], Dvf, Dal], axis=1)  # (H, 4, nd)
        Dxa = Dxp[:, 2:]
        inc_x = np.einsum("kc,kcn->kn", lin_x.mean_grad, Dxp)
        inc_y = np.einsum("kc,kcn->kn", lin_y.mean_grad, Dxp)
        Dp = np.stack([np.cumsum(inc_x, axis=0), np.cumsum(inc_y, axis=0)], axis=1)  # (H, 2, nd)
        Dp_flat = Dp.reshape(2 * H, nd)
        g_x, g_y, g_th = ev.info_grads
        c_info = (
            np.einsum("kc,kcn->n", g_x, Dxp) + np.einsum("kc,kcn->n", g_y, Dxp) + np.einsum("kc,kcn->n", g_th, Dxa)
        )
        if config.mode == "oed":
            W = np.zeros((4 * H, nd))
            w0 = np.zeros(4 * H)
        else:
            sq = np.sqrt(np.tile(config.q_weight, H))
            sr = np.sqrt(np.tile(config.r_weight, H))
            W = np.vstack([sq[:, None] * Dp_flat, np.diag(sr)])
            w0 = np.concatenate([sq * (ev.pos[1:] - reference).ravel(), sr * ev.U.ravel()])
        T = Dxp[:, :3].reshape(3 * H, nd)
        G = constraints.Mv @ Dv[1:] + constraints.Mp @ Dp_flat
        if constraints.tightens:
            constraints.add_jacobian(G, ev, models, Dxp, Dxa, timer)
        h = -ev.violation
        return dict(W=W, w0=w0, c=-config.info_weight * c_info, T=T, G=G, h=h), (Dv, Dth, Dp)

    def _qp(self, shape):
        if shape not in self._qps:
            self._qps[shape] = BACKENDS[self.backend](*shape)
        return self._qps[shape]

    def _prepare(self, ev, config, track, s_hint, baseline=None):
        """Fix the penalised rows for the step at the nominal positions of the start rollout `ev`;
        `baseline` (the pure-pursuit start's rollout) sets how much uncertainty the track itself asks for."""
        planes = None if config.mode == "oed" else track.half_planes(ev.pos[1:], config.margin, s_hint)
        constraints = self._constraints(config, planes, baseline)
        ev.set_constraints(constraints, config)
        if not np.isfinite(ev.merit):
            raise FloatingPointError("the merit of the initial guess is not finite")
        return ev, constraints, planes

    def _scp(self, ev, state, models, config, reference, constraints, timer):
        """Algorithm 1 from the prepared start `ev`."""
        p = config.scp
        car = self.car
        H = config.horizon
        rho = p.rho0
        accepted = rejected = 0
        trace = [ev.merit]
        status = "max-iterations"
        base, _ = self._linear_model(ev, config, reference, constraints, models, timer)
        u_star = ev.U.ravel()
        u_min, u_max = np.tile(car.u_min, H), np.tile(car.u_max, H)
        qp = None
        j = 0
        for j in range(1, p.j_max + 1):
            data = QPData(
                lb=np.maximum(-rho, u_min - u_star), ub=np.minimum(rho, u_max - u_star), rho=rho, tau=p.penalty, **base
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
            # The relative test only once the trust region is no larger than at the start (while
            # steps keep succeeding the linear model is good and progress goes on), and relative to
            # the smaller of the progress so far and |phi| (a start deep in the penalties makes the
            # progress huge while the merit left is small).
            rel_tol = p.eps_rel * min(trace[0] - ev.merit, abs(ev.merit)) if rho <= p.rho0 else 0.0
            if abs(pred) <= max(p.eps, rel_tol):
                status = "converged"
                break
            U_new = (u_star + sol.du).reshape(H, 2)
            cand = self._evaluate(U_new, state, models, config, reference, constraints, timer)
            actual = ev.merit - cand.merit
            ratio = actual / pred if np.isfinite(cand.merit) else -np.inf
            if ratio < p.r0:
                rejected += 1
                rho *= p.beta_fail
                continue
            accepted += 1
            ev = cand
            trace.append(ev.merit)
            u_star = ev.U.ravel()
            base, _ = self._linear_model(ev, config, reference, constraints, models, timer)
            rho = trust_update(rho, ratio, p)
        return ev, j, accepted, rejected, rho, status, tuple(trace)

    def _make_plan(self, ev, iterations, accepted, rejected, rho, status, reference, planes, timer, t_start):
        position_cov = tightening = None
        if planes is not None:
            position_cov = position_covariance(ev.lins, ev.theta)
            tightening = np.zeros(len(ev.U)) if ev.tightening is None else ev.tightening
            planes = planes.tightened(tightening)
        lin_x, lin_y, lin_th = ev.lins
        states = np.column_stack([ev.pos, ev.theta, ev.v])
        gp_mean = np.column_stack([lin_x.mean, lin_y.mean, lin_th.mean])
        gp_std = np.sqrt(np.maximum(np.column_stack([lin_x.var, lin_y.var, lin_th.var]), 0.0))
        entropy = np.array([lin_x.entropy, lin_y.entropy, lin_th.entropy])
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
            iterations=iterations,
            accepted=accepted,
            rejected=rejected,
            trust_radius=float(rho),
            time_gp=timer["gp"],
            time_qp=timer["qp"],
            time_other=max(0.0, elapsed - timer["gp"] - timer["qp"]),
            status=status,
            reference=reference,
            half_planes=planes,
            position_cov=position_cov,
            tightening=tightening,
        )


def trust_update(rho: float, ratio: float, p: SCPParams) -> float:
    """Algorithm 1, lines 13-24: the trust radius after a step with actual/predicted ratio r."""
    if ratio < p.r0 or ratio < p.r1:
        return p.beta_fail * rho
    if ratio < p.r2:
        return rho
    return p.beta_succ * rho


def normal_std(ev: _Eval, normal: np.ndarray) -> tuple[tuple, np.ndarray]:
    """(error weights, std of n_k . p_{k+1}) of a rollout for the normals `normal`."""
    w = normal_error_weights(theta_lever(ev.lins, ev.theta), normal)
    var = sum(((wg @ lin.cov) * wg).sum(axis=1) for wg, lin in zip(w, ev.lins))
    return w, np.sqrt(np.maximum(var, 0.0))


def theta_lever(lins, theta: np.ndarray) -> np.ndarray:
    """Q_i = sum_{m<=i} c_m, c_m = (d mu_x / d theta, d mu_y / d theta) at horizon step m, shape (H, 2):
    a heading error made before step j moves p_{k+1} by (Q_k - Q_j) per radian."""
    lin_x, lin_y, _ = lins
    th = np.asarray(theta)[:-1]
    c, s = np.cos(th), np.sin(th)
    return np.cumsum(np.column_stack([-s * lin_x.mean_grad[:, 0] + c * lin_x.mean_grad[:, 1],
                                      -s * lin_y.mean_grad[:, 0] + c * lin_y.mean_grad[:, 1]]), axis=0)


def normal_error_weights(Q: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(w_x, w_y, w_theta), each (H, H): n_k . d p_{k+1} = sum_j w_x[k, j] w_x,j + w_y[k, j] w_y,j
    + w_theta[k, j] w_theta,j in the GP errors w (see `position_covariance`), so that its variance is
    sum over the GPs of w[k] Sigma w[k]."""
    upto, before = _triangles(len(normal))
    nq = normal @ Q.T  # [k, j] = n_k . Q_j
    return normal[:, :1] * upto, normal[:, 1:] * upto, (np.diag(nq)[:, None] - nq) * before


@functools.lru_cache(maxsize=32)
def _triangles(H: int) -> tuple[np.ndarray, np.ndarray]:
    """Lower-triangular masks (j <= k, j < k) of an H x H matrix."""
    upto = np.tril(np.ones((H, H)))
    before = np.tril(upto, -1)
    upto.setflags(write=False)
    before.setflags(write=False)
    return upto, before


def position_covariance(lins, theta: np.ndarray) -> np.ndarray:
    """(H, 2, 2) covariance of the predicted positions p_1..p_H of a GP-mean rollout, to first order.

    The GP errors w_j = f(z_j) - mu(z_j) at the rollout's inputs z_0..z_{H-1} are jointly Gaussian
    with each GP's latent posterior covariance (independent across the three GPs; the true
    increments carry no process noise). Linearising the rollout around the mean (the error in theta
    enters the next position increments through d mu_{x,y} / d theta = -sin(theta) d mu / d cos
    + cos(theta) d mu / d sin; the inputs' own uncertainty is not fed back into the variances):

        d theta_k = sum_{j<k} w_theta,j
        d p_{k+1} = sum_{j<=k} w_p,j + sum_{j<k} (Q_k - Q_j) w_theta,j,   Q_i = sum_{m<=i} c_m,

    with c_m = (d mu_x / d theta, d mu_y / d theta) at step m. Correlated errors at nearby inputs add
    up, as a systematic model error does."""
    lin_x, lin_y, lin_th = lins
    Q = theta_lever(lins, theta)
    sum_x = np.cumsum(np.cumsum(lin_x.cov, axis=0), axis=1).diagonal()  # 1^T S[:k+1, :k+1] 1
    sum_y = np.cumsum(np.cumsum(lin_y.cov, axis=0), axis=1).diagonal()
    H = len(Q)
    out = np.zeros((H, 2, 2))
    out[:, 0, 0], out[:, 1, 1] = sum_x, sum_y
    for k in range(1, H):
        C = Q[k] - Q[:k]  # (k, 2): coefficients of w_theta,0..k-1
        out[k] += C.T @ lin_th.cov[:k, :k] @ C
    return out


def _information(objective: Objective, gp, lin) -> tuple[float, np.ndarray]:
    """Value and input gradient of one GP's information term at the horizon inputs."""
    if objective == "logdet":
        return float(lin.entropy), lin.entropy_grad
    noise = gp.params.noise_var
    if objective == "marginal":  # sum_k log(var_k + sn2): Hadamard's upper bound of the log det
        denom = lin.var + noise
        return float(np.sum(np.log(denom))), lin.var_grad / denom[:, None]
    if objective == "variance":
        return float(np.sum(lin.var)), lin.var_grad
    return 0.0, np.zeros_like(lin.mean_grad)
