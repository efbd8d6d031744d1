"""Simple automatic drivers: a speed loop with pure-pursuit steering.

They drive the weakly exciting initial-data runs (docs/modelling.md, "Scenarios") and give the SCP a
second starting guess (`ControllerConfig.second_start`): pure pursuit on a track, the speed loop
alone in OED. They use only the car's geometry and the track, never a learned model.
"""

from __future__ import annotations

import math

import numpy as np

from ..car import CarParams, THETA, V, X, Y


def speed_loop(v: float, v_ref: float, params: CarParams, gain: float = 2.0) -> float:
    """a = clip(gain * (v_ref - v), a_min, a_max)."""
    return float(np.clip(gain * (v_ref - v), params.a_min, params.a_max))


def pure_pursuit_steer(state: np.ndarray, target: np.ndarray, params: CarParams) -> float:
    """Steering toward `target`: alpha = atan(2 L sin(eta) / l_d) (Coulter 1992), clipped."""
    dx, dy = target[0] - state[X], target[1] - state[Y]
    eta = np.arctan2(dy, dx) - state[THETA]
    l_d = max(np.hypot(dx, dy), 1e-6)
    wheelbase = params.l_f + params.l_r
    alpha = np.arctan(2.0 * wheelbase * np.sin(eta) / l_d)
    return float(np.clip(alpha, params.steer_min, params.steer_max))


def lookahead_distance(v: float) -> float:
    """Pure-pursuit look-ahead that grows with speed (m)."""
    return 0.4 + 0.4 * max(v, 0.0)


def pursuit_inputs(state, track, s_hint, v_ref, dt, horizon, params: CarParams) -> np.ndarray:
    """(horizon, 2) inputs of the pure-pursuit / speed-loop driver, rolled out on the nominal car."""
    s = np.array(state, dtype=float)
    hint = s_hint
    inputs = np.empty((horizon, 2))
    for k in range(horizon):
        hint = track.project(s[[X, Y]], hint).s
        target = track.point(hint + lookahead_distance(s[V]))
        inputs[k] = speed_loop(s[V], v_ref, params), pure_pursuit_steer(s, target, params)
        s = _rk4_step(s, inputs[k], dt, params)
    return inputs


def drive_off_inputs(state, v_ref, dt, horizon, params: CarParams) -> np.ndarray:
    """(horizon, 2) inputs of the speed loop towards v_ref, steering straight: OED's second start
    (`ControllerConfig.second_start`), which needs no track."""
    v = float(state[V])
    inputs = np.zeros((horizon, 2))
    for k in range(horizon):
        inputs[k, 0] = a = speed_loop(v, v_ref, params)
        v += dt * a
    return inputs


def _rk4_step(state: np.ndarray, u: np.ndarray, dt: float, params: CarParams) -> np.ndarray:
    """`car.step(state, u, dt, params, substeps=1)` in Python floats (a rollout of H steps is ~10x
    faster than through numpy's small-array calls; tests/test_car.py checks they agree)."""
    x, y, theta, v = (float(c) for c in state)
    a, alpha = float(u[0]), float(u[1])
    beta = math.atan(params.l_r / (params.l_f + params.l_r) * math.tan(alpha))
    turn = math.sin(beta) / params.l_r

    def f(theta_, v_):
        return v_ * math.cos(theta_ + beta), v_ * math.sin(theta_ + beta), v_ * turn

    h = dt
    k1 = f(theta, v)
    k2 = f(theta + 0.5 * h * k1[2], v + 0.5 * h * a)
    k3 = f(theta + 0.5 * h * k2[2], v + 0.5 * h * a)
    k4 = f(theta + h * k3[2], v + h * a)
    return np.array([
        x + h / 6.0 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]),
        y + h / 6.0 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1]),
        theta + h / 6.0 * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2]),
        v + h * a,
    ])
