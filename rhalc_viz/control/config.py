"""What the controller optimises (`ControllerConfig`, `SCPParams`), what it returns (`Plan`), and the
measured defaults of the uncertainty-aware margins."""

from __future__ import annotations

import dataclasses
from typing import Literal, get_args

import numpy as np

from ..car import DT
from ..models.calibration import step_factors
from ..track import HalfPlanes
from .curvature import Curvature
from .engine import Engine

Mode = Literal["rhalc", "tracking", "oed"]
Objective = Literal["logdet", "marginal", "variance", "none"]
Backend = Literal["dense", "native", "cvxpy"]
"""The SCP subproblem's solver: dense, DAQP where no row must be violated, else native (`dense_qp`);
native, Clarabel through its own API; cvxpy, Clarabel through cvxpy (`qp`)."""
SecondStart = Literal["auto", "best", "both", "never"]

DEFAULT_KAPPA = 1.5
"""Default track-margin factor kappa (see `ControllerConfig.kappa`), chosen from measurements with
the horizon's covariances recalibrated (`SimConfig.recalibrate_horizon`; docs/modelling.md, "Safety
while learning"): online-al learning on upenn and on ucb, seeds 0-29, left the track in 0/30 runs
each at kappa 1 to 4 and in 1-9/30 on upenn at 0.25-0.75; kappa 1 then left the hairpin track of
tests/data/tracks in 3 of 60 runs, 1.5 in none, and 1.5 kept 0 crashes on seeds 30-59 and on the
other validation tracks."""
DEFAULT_ALLOWANCE_SPEED = 0.5
"""Default `ControllerConfig.allowance_speed`, chosen from measurements (seeds 0-29, kappa 4, with the
mid-speed inputs and the variance scale): AL left upenn while learning in 1/30 runs at 1.0, 0/30 at
0.5 (ucb 0/30), with lower RMSE on every GP (docs/modelling.md, "Safety while learning")."""
MAX_TIGHTENING = 0.8
"""The uncertainty margin takes at most this fraction of each horizon row's half corridor, so the
tightened borders never cross (the car keeps a corridor to drive in however uncertain the models);
uncertainty beyond it is penalised by rows of its own (`margins.PenalisedRows`)."""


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
    iterations shrinking rho after the merit has settled (docs/modelling.md, "The controller"). 0 = the paper's rule."""
    penalty: float = 1e6
    """Exact-penalty weight tau for the speed, track and area constraints."""
    second_order: bool = False
    """Not in the paper: when a rejected step violates a penalised row by more than the subproblem
    predicted (the row is curved in the inputs), solve the subproblem once more with the rows
    shifted by their linearisation error at that step and take that step if it passes the same test
    (a second-order correction, part of the same iteration)."""
    curvature: Curvature = "hessian"
    """Not in the paper: the subproblem's curvature model of the information term (`curvature`):
    hessian, its Hessian in the GP inputs through the rollout's Jacobian, projected onto the PSD
    cone; none, the paper's linear model."""

    def __post_init__(self) -> None:
        if not 0 < self.r0 < self.r1 < self.r2 < 1:
            raise ValueError(f"SCPParams: need 0 < r0 < r1 < r2 < 1 (--r0, --r1, --r2), got {self.r0}, {self.r1}, {self.r2}")
        if not (0 < self.beta_fail < 1 < self.beta_succ):
            raise ValueError("SCPParams: need 0 < beta_fail < 1 < beta_succ")
        if self.curvature not in get_args(Curvature):
            raise ValueError(f"SCPParams: curvature (--curvature) must be one of {', '.join(get_args(Curvature))}, "
                             f"got {self.curvature!r}")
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
    (`margins.PenalisedRows`). 0 = the paper's formulation."""
    allowance_speed: float = DEFAULT_ALLOWANCE_SPEED
    """With kappa > 0, the uncertainty that plain tracking meets anyway is not penalised: that of a
    pure-pursuit rollout at this fraction of v_ref (1 = the pursuit start itself). Below 1 the car
    is asked to slow down where the models do not know."""
    area: tuple[float, float, float, float] = (-4.0, 4.0, -4.0, 4.0)
    """OED free area (x_min, x_max, y_min, y_max) in m."""
    scp: SCPParams = SCPParams()
    """Algorithm 1's parameters."""
    max_iterations: int | None = None
    """Real-time mode (not in the paper): at most this many SCP iterations per step, from one start
    (the shifted previous plan, or the pure-pursuit guess where that has the lower merit); None =
    iterate until converged (at most `SCPParams.j_max`), from the starts `second_start` picks."""
    horizon_scale: tuple[float, ...] = ()
    """Not in the paper: the factor s_k on the first-order position covariance of horizon step k
    (a prequential calibration, `models.calibration.HorizonScale`); steps it does not reach keep 1.
    The margins move the borders by kappa sqrt(s_k) sigma_k and the plan's `position_cov` is scaled."""
    second_start: SecondStart = "auto"
    """On a track, a pure-pursuit guess is a second start besides the shifted previous plan (in OED
    the speed loop towards v_ref, straight ahead): both = run the SCP from both and keep the lower
    final merit (twice the time; removes stalls, docs/modelling.md, "The controller"); best = only
    from the start of lower initial merit; auto = both while the car is slower than half of v_ref
    (where the SCP can stall), else best (in OED: the second start only when the SCP from the first
    accepted no step); never = only the previous plan (or the second start when there is none)."""

    engine: Engine = "compiled"
    """Who runs the SCP iteration: compiled, numba's machine code of each iteration's rollout,
    information term, margins and QP data (`engine`); numpy, the reference those kernels are tested
    against (the same iterates to rounding, several times slower)."""

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.gamma < 0:
            raise ValueError(f"gamma must be >= 0, got {self.gamma}")
        if not self.v_ref > 0:
            raise ValueError(f"v_ref must be > 0, got {self.v_ref}")
        if self.dt <= 0:
            raise ValueError(f"dt must be positive, got {self.dt}")
        if not (np.isfinite(self.kappa) and self.kappa >= 0):
            raise ValueError(f"kappa must be a finite number >= 0, got {self.kappa}")
        if not all(np.isfinite(s) and s > 0 for s in self.horizon_scale):
            raise ValueError(f"horizon_scale must hold finite numbers > 0, got {self.horizon_scale}")
        if not 0 < self.allowance_speed <= 1:
            raise ValueError(f"allowance_speed must be in (0, 1], got {self.allowance_speed}")
        if self.max_iterations is not None and self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1 (or None: until converged), got {self.max_iterations}")
        if self.second_start not in get_args(SecondStart):
            raise ValueError(f"second_start must be auto, best, both or never, got {self.second_start!r}")
        for name, names in (("mode", Mode), ("objective", Objective), ("engine", Engine)):
            if getattr(self, name) not in get_args(names):
                raise ValueError(f"{name} must be one of {', '.join(get_args(names))}, got {getattr(self, name)!r}")
        x0, x1, y0, y1 = self.area
        if not (x0 < x1 and y0 < y1):
            raise ValueError(f"area must be (x_min, x_max, y_min, y_max) with min < max, got {self.area}")

    def covariance_scale(self) -> np.ndarray:
        """(H,) the factor on each horizon step's position covariance (`horizon_scale`, 1 beyond it)."""
        return step_factors(self.horizon_scale, self.horizon)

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
    half_planes: HalfPlanes | None = None
    """The track half-planes used for this step (track modes), tightened when kappa > 0."""
    position_cov: np.ndarray | None = None
    """(H, 2, 2) first-order covariance of the predicted positions p_1..p_H (`position_covariance`)
    at the planned inputs, times `ControllerConfig.horizon_scale` (track modes)."""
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


