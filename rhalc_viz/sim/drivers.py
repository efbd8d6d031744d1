"""The drivers besides the controller (the pilot and random inputs), and what the true car accepts."""

from __future__ import annotations

import math

import numpy as np

from ..car import DT, V, CarParams
from ..control.pilot import lookahead_distance, pure_pursuit_steer, speed_loop
from ..track import Track


def admissible(state: np.ndarray, u: np.ndarray, car: CarParams) -> np.ndarray:
    """u within the input bounds; the true car brakes to a stop and does not reverse (nor exceed its
    top speed): v + a dt in [v_min, v_max]."""
    u = np.clip(u, car.u_min, car.u_max)
    u[0] = np.clip(u[0], (car.v_min - state[V]) / DT, (car.v_max - state[V]) / DT)
    return u


def pilot_input(state: np.ndarray, s: float, track: Track | None, rng: np.random.Generator,
                car: CarParams) -> np.ndarray:
    """Weakly exciting initial-data driver (docs/modelling.md, "Scenarios"): a speed loop to 1 m/s, steering uniform in
    +-0.1 rad, plus pure pursuit on a track."""
    a = speed_loop(state[V], 1.0, car)
    alpha = rng.uniform(-0.1, 0.1)
    if track is not None:
        target = track.point(s + lookahead_distance(state[V]))
        alpha += pure_pursuit_steer(state, target, car)
    return np.array([a, alpha])


def random_input(state: np.ndarray, rng: np.random.Generator, car: CarParams) -> np.ndarray:
    """Uniform random admissible inputs, a clipped so that v stays within its bounds."""
    v = state[V]
    a = rng.uniform(car.a_min, car.a_max)
    a = np.clip(a, (car.v_min - v) / DT, (car.v_max - v) / DT)
    return np.array([a, rng.uniform(car.steer_min, car.steer_max)])


def pose_on_centre(track: Track, s: float, v: float = 0.0) -> np.ndarray:
    """The state (x, y, theta, v) on the centre line at arc length s, heading along the track."""
    f = track.frame(s)
    return np.array([f.point[0], f.point[1], math.atan2(f.tangent[1], f.tangent[0]), v])
