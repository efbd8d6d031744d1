"""Model quality as in the paper's Table I: GP means against the true increments on a grid."""

from __future__ import annotations

import functools

import numpy as np

from ..car import DT, CarParams, features_p, true_increments

GRID_POINTS = 20
"""Points per input (paper: 20 linearly spaced points in the region of interest)."""


@functools.lru_cache(maxsize=4)
def quality_grid(params: CarParams, dt: float = DT, n: int = GRID_POINTS):
    """The grid's axes (cos and sin of theta (n, 2), v (n,), alpha (n,)) and the true increments on
    it, with a = 0 (docs/modelling.md, "Scenarios"): dx and dy over (theta, v, alpha), (n, n, n), and
    dtheta over (v, alpha), (n, n)."""
    theta = np.linspace(-np.pi, np.pi, n)
    v = np.linspace(0.0, params.v_max, n)
    alpha = np.linspace(params.steer_min, params.steer_max, n)
    T, Vg, A = np.meshgrid(theta, v, alpha, indexing="ij")
    dx, dy, _ = true_increments(features_p(T.ravel(), Vg.ravel(), A.ravel()), dt, params)
    Vv, Aa = np.meshgrid(v, alpha, indexing="ij")
    _, _, dth = true_increments(features_p(np.zeros(Vv.size), Vv.ravel(), Aa.ravel()), dt, params)
    return features_p(theta, v, alpha)[:, :2], v, alpha, dx.reshape(T.shape), dy.reshape(T.shape), dth.reshape(Vv.shape)


def model_quality(models, params: CarParams = CarParams(), dt: float = DT) -> dict[str, dict[str, float]]:
    """{gp_x | gp_y | gp_theta: {rmse, mae}}; mae is the maximum absolute error, as in the paper."""
    heading, v, alpha, dx, dy, dth = quality_grid(params, dt)
    out = {}
    for name, mean, truth in (
        ("gp_x", models.gp_x.grid_mean(heading, v, alpha), dx),
        ("gp_y", models.gp_y.grid_mean(heading, v, alpha), dy),
        ("gp_theta", models.gp_theta.grid_mean(v, alpha), dth),
    ):
        err = mean - truth
        out[name] = {"rmse": float(np.sqrt(np.mean(err**2))), "mae": float(np.max(np.abs(err)))}
    return out


def fresh_fit_quality(data, restarts: int, seed: int = 0, params: CarParams = CarParams(), dt: float = DT) -> dict:
    """`model_quality` of the three GPs fitted to `data` from scratch: the default start and
    `restarts` fresh ones (`DynamicsModels.fit` without a warm start), the highest likelihood kept."""
    from .dynamics import DynamicsModels

    return model_quality(DynamicsModels.fit(data, restarts=restarts, seed=seed, car=params), params, dt)
