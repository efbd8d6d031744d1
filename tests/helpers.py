"""Models and states that tests of several folders share."""

import math

import numpy as np

from rhalc_viz.car import CarParams, features_p, true_increments
from rhalc_viz.models.dynamics import Dataset, DynamicsModels
from rhalc_viz.track import Track

CAR = CarParams()


def dense_models(n: int, seed: int = 0) -> DynamicsModels:
    """GPs trained on n random samples of the true car over the whole input box."""
    rng = np.random.default_rng(seed)
    xp = features_p(rng.uniform(-np.pi, np.pi, n), rng.uniform(0, 2, n), rng.uniform(-0.8, 0.8, n))
    dx, dy, dth = true_increments(xp, 0.2, CAR)
    noise = 1e-3 * rng.normal(size=(3, n))
    data = Dataset(xp, dx + noise[0], dy + noise[1], dth + noise[2], np.zeros(n, bool))
    return DynamicsModels.fit(data, seed=seed)


def start_state(track: Track, s: float = 0.0, v: float = 0.5) -> np.ndarray:
    f = track.frame(s)
    return np.array([f.point[0], f.point[1], math.atan2(f.tangent[1], f.tangent[0]), v])
