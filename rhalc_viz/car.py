"""The true car: a kinematic bicycle (BARC form), its RK4 integrator and the GP feature maps.

State s = (x, y, theta, v), input u = (a, alpha) held constant over one step of length dt:

    beta = atan(l_r / (l_f + l_r) * tan(alpha))
    x' = v cos(theta + beta),  y' = v sin(theta + beta),  theta' = v / l_r * sin(beta),  v' = a
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import numpy as np

DT = 0.2
"""Sampling time (s): the controller's step, over which the inputs are held."""

# Named indices into a state vector (x, y, theta, v) and an input vector (a, alpha).
X, Y, THETA, V = 0, 1, 2, 3
ACCEL, STEER = 0, 1


@dataclasses.dataclass(frozen=True)
class CarParams:
    """Geometry and limits of the car (BARC values; docs/modelling.md, "The plant")."""

    l_f: float = 0.125
    """Distance from the centre of mass to the front axle (m)."""
    l_r: float = 0.125
    """Distance from the centre of mass to the rear axle (m)."""
    length: float = 0.40
    """Footprint length for drawing (m)."""
    width: float = 0.20
    """Footprint width for drawing and track margins (m)."""
    v_min: float = 0.0
    """Lowest speed the controller may plan (m/s)."""
    v_max: float = 2.0
    """Highest speed the controller may plan (m/s)."""
    a_min: float = -2.0
    """Lowest acceleration (m/s^2)."""
    a_max: float = 2.0
    """Highest acceleration (m/s^2)."""
    steer_min: float = -np.pi / 4
    """Lowest steering angle (rad)."""
    steer_max: float = np.pi / 4
    """Highest steering angle (rad)."""

    def __post_init__(self) -> None:
        if self.l_f <= 0 or self.l_r <= 0:
            raise ValueError(f"CarParams: l_f and l_r must be positive, got {self.l_f}, {self.l_r}")
        for lo, hi, name in [
            (self.v_min, self.v_max, "v"),
            (self.a_min, self.a_max, "a"),
            (self.steer_min, self.steer_max, "steer"),
        ]:
            if not lo < hi:
                raise ValueError(f"CarParams: {name}_min ({lo}) must be below {name}_max ({hi})")

    @property
    def u_min(self) -> np.ndarray:
        return np.array([self.a_min, self.steer_min])

    @property
    def u_max(self) -> np.ndarray:
        return np.array([self.a_max, self.steer_max])


def slip_angle(alpha, params: CarParams):
    """beta = atan(l_r / (l_f + l_r) * tan(alpha))."""
    return np.arctan(params.l_r / (params.l_f + params.l_r) * np.tan(alpha))


def _rates(theta, v, beta, a, params: CarParams):
    """(x', y', theta', v') at heading theta, speed v, slip angle beta and acceleration a."""
    return v * np.cos(theta + beta), v * np.sin(theta + beta), v / params.l_r * np.sin(beta), a


def derivative(state: np.ndarray, u: np.ndarray, params: CarParams) -> np.ndarray:
    """Continuous-time kinematic bicycle; works on (4,) or batched (..., 4) states."""
    state = np.asarray(state, dtype=float)
    u = np.asarray(u, dtype=float)
    theta, v = state[..., THETA], state[..., V]
    dx, dy, dtheta, dv = _rates(theta, v, slip_angle(u[..., STEER], params), u[..., ACCEL], params)
    return np.stack([dx, dy, dtheta, np.broadcast_to(dv, np.shape(v)).astype(float)], axis=-1)


def step(state: np.ndarray, u: np.ndarray, dt: float, params: CarParams, substeps: int = 4) -> np.ndarray:
    """Advance the car by dt with u held constant: classical RK4 over `substeps` equal substeps.

    The same operations as RK4 on `derivative` (tests/test_car.py checks them), done per state
    component: one state is advanced in Python floats (`math`'s sin and cos, which give numpy's bits
    here but may differ in the last bit on other releases; the slip angle by numpy), ~10x faster
    than in numpy scalars; a batch of states (..., 4) in arrays."""
    if substeps < 1:
        raise ValueError(f"substeps must be >= 1, got {substeps}")
    state, u = np.asarray(state, dtype=float), np.asarray(u, dtype=float)
    if state.shape == (4,) and u.shape == (2,):
        return np.array(_step1(*state.tolist(), float(u[ACCEL]), float(slip_angle(u[STEER], params)), dt,
                               params.l_r, substeps))
    x, y, theta, v = np.moveaxis(state, -1, 0)
    a, alpha = np.moveaxis(u, -1, 0)
    beta = slip_angle(alpha, params)
    h = dt / substeps
    for _ in range(substeps):
        k1 = _rates(theta, v, beta, a, params)
        k2 = _rates(theta + 0.5 * h * k1[2], v + 0.5 * h * k1[3], beta, a, params)
        k3 = _rates(theta + 0.5 * h * k2[2], v + 0.5 * h * k2[3], beta, a, params)
        k4 = _rates(theta + h * k3[2], v + h * k3[3], beta, a, params)
        x, y, theta, v = (c + h / 6.0 * (r1 + 2.0 * r2 + 2.0 * r3 + r4)
                          for c, r1, r2, r3, r4 in zip((x, y, theta, v), k1, k2, k3, k4))
    return np.stack(np.broadcast_arrays(x, y, theta, v), axis=-1)


def _step1(x: float, y: float, theta: float, v: float, a: float, beta: float, dt: float, l_r: float,
           substeps: int) -> tuple[float, float, float, float]:
    """`step` of one state in floats, operation for operation as `_rates` and the RK4 stages there."""
    h = dt / substeps
    turn = math.sin(beta)

    def rates(theta_: float, v_: float) -> tuple[float, float, float]:
        return v_ * math.cos(theta_ + beta), v_ * math.sin(theta_ + beta), v_ / l_r * turn

    for _ in range(substeps):
        k1 = rates(theta, v)
        k2 = rates(theta + 0.5 * h * k1[2], v + 0.5 * h * a)
        k3 = rates(theta + 0.5 * h * k2[2], v + 0.5 * h * a)
        k4 = rates(theta + h * k3[2], v + h * a)
        x, y, theta, v = (c + h / 6.0 * (r1 + 2.0 * r2 + 2.0 * r3 + r4)
                          for c, r1, r2, r3, r4 in zip((x, y, theta, v), (*k1, a), (*k2, a), (*k3, a), (*k4, a)))
    return x, y, theta, v


GPInputs = Literal["mid-speed", "paper"]
"""Which speed the GPs see. paper: v_k (Sec. IV-A), which leaves out the acceleration held over the
step; mid-speed: v_mid = (v_k + v_{k+1}) / 2 = v_k + dt a_k / 2, known to the controller. For the
kinematic bicycle dtheta = v_mid dt sin(beta) / l_r exactly, and dx, dy to within ~2e-6 m at
dt = 0.2 s, so the increments are functions of the GP inputs again (docs/modelling.md)."""


def feature_speed(v, a, dt: float, inputs: GPInputs):
    """The speed input of the GPs for a step from speed v with acceleration a held over dt."""
    if inputs == "mid-speed":
        return np.asarray(v, dtype=float) + 0.5 * dt * np.asarray(a, dtype=float)
    if inputs == "paper":
        return np.asarray(v, dtype=float)
    raise ValueError(f"GP inputs must be 'mid-speed' or 'paper', got {inputs!r}")


def features_p(theta, v, alpha) -> np.ndarray:
    """GP_x / GP_y inputs x_p = [cos theta, sin theta, v, alpha] (paper Sec. IV-A); (..., 4)."""
    theta, v, alpha = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (theta, v, alpha)))
    return np.stack([np.cos(theta), np.sin(theta), v, alpha], axis=-1)


def features_a(v, alpha) -> np.ndarray:
    """GP_theta inputs x_a = [v, alpha]; (..., 2)."""
    v, alpha = np.broadcast_arrays(np.asarray(v, dtype=float), np.asarray(alpha, dtype=float))
    return np.stack([v, alpha], axis=-1)


def true_increments(
    xp: np.ndarray, dt: float, params: CarParams, accel=0.0, substeps: int = 4
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The plant's true (dx, dy, dtheta) over one step for feature rows xp = [cos th, sin th, v, alpha].

    The increments do not depend on the position, so the car is started at the origin with heading
    atan2(sin th, cos th); `accel` is the (unmodelled) acceleration held over the step.
    """
    xp = np.atleast_2d(np.asarray(xp, dtype=float))
    if xp.shape[-1] != 4:
        raise ValueError(f"true_increments expects feature rows [cos th, sin th, v, alpha], got shape {xp.shape}")
    theta = np.arctan2(xp[:, 1], xp[:, 0])
    state0 = np.stack([np.zeros_like(theta), np.zeros_like(theta), theta, xp[:, 2]], axis=-1)
    u = np.stack([np.broadcast_to(accel, theta.shape), xp[:, 3]], axis=-1)
    state1 = step(state0, u, dt, params, substeps)
    return state1[:, X], state1[:, Y], state1[:, THETA] - theta


def increments_from_states(states: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GP targets (dx, dy, dtheta) between consecutive rows of a (T+1, 4) state trajectory."""
    d = np.diff(np.asarray(states, dtype=float), axis=0)
    return d[:, X], d[:, Y], d[:, THETA]
