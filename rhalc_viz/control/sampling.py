"""Monte Carlo rollouts of sampled GP functions: the horizon's positions under joint draws of the three
GPs' posterior functions, every GP error fed through the later inputs (the exact predictive
distribution of the GP-mean rollout's dynamics). The reference that the first-order propagation
(`margins.position_covariance`) is checked against (tests/control/test_safety.py) and that
scripts/horizon_propagation.py grades the plans with."""

from __future__ import annotations

import numpy as np

from ..car import THETA, V, X, Y, feature_speed, features_p
from ..models.gp import se_kernel


def sample_along(gp, inputs_at, samples: int, steps: int, rng: np.random.Generator) -> np.ndarray:
    """(samples, steps) joint draws of the GP's latent posterior f at z_0^s .. z_{steps-1}^s, where
    z_k^s = inputs_at(k, f^s_<k) may depend on the draw's own earlier values: each f(z_k^s) is drawn
    from its posterior conditioned on the data and on the draw's values so far."""
    post, sf2 = gp.posterior, gp.params.signal_var
    f = np.zeros((samples, steps))
    means, Vs, Zs = [], [], []
    for k in range(steps):
        Xk = inputs_at(k, f[:, :k])
        Kst = gp.cross_kernel(Xk)
        means.append(Kst @ post.alpha)
        Vs.append(Kst @ post.Linv.T)  # rows (L^-1 k(X, z_k^s))^T
        Zs.append(Xk * post.inv_l)
        C = np.empty((samples, k + 1, k + 1))  # the posterior covariance of f at z_0^s .. z_k^s, per draw
        for i in range(k + 1):
            for j in range(i + 1):
                prior = se_kernel(np.sum((Zs[i] - Zs[j]) ** 2, axis=1), sf2)
                C[:, i, j] = C[:, j, i] = prior - np.einsum("sn,sn->s", Vs[i], Vs[j])
        mean, var = means[k], C[:, k, k]
        if k:
            w = np.linalg.solve(C[:, :k, :k] + 1e-10 * sf2 * np.eye(k), C[:, :k, k][..., None])[..., 0]
            mean = mean + np.einsum("sk,sk->s", w, f[:, :k] - np.stack(means[:k], axis=1))
            var = var - np.einsum("sk,sk->s", w, C[:, :k, k])
        f[:, k] = mean + np.sqrt(np.maximum(var, 0.0)) * rng.standard_normal(samples)
    return f


def sample_positions(models, state: np.ndarray, U: np.ndarray, dt: float, samples: int,
                     rng: np.random.Generator) -> np.ndarray:
    """(samples, H, 2) positions p_1..p_H of the rollout of inputs U (H, 2) from `state`, each under
    one joint draw of gp_x, gp_y and gp_theta (the equations of `Controller.rollout`)."""
    H = len(U)
    a, alpha = U[:, 0], U[:, 1]
    v_in = state[V] + dt * np.concatenate([[0.0], np.cumsum(a)[:-1]])
    v_gp = feature_speed(v_in, a, dt, models.input_set)
    gp_x, gp_y, gp_theta = models
    xa = np.stack([v_gp, alpha], axis=1)
    dth = sample_along(gp_theta, lambda k, _: np.repeat(xa[k][None], samples, axis=0), samples, H, rng)
    theta = state[THETA] + np.concatenate([np.zeros((samples, 1)), np.cumsum(dth, axis=1)[:, :-1]], axis=1)

    def xp_at(k, _):
        return features_p(theta[:, k], np.full(samples, v_gp[k]), np.full(samples, alpha[k]))

    px = state[X] + np.cumsum(sample_along(gp_x, xp_at, samples, H, rng), axis=1)
    py = state[Y] + np.cumsum(sample_along(gp_y, xp_at, samples, H, rng), axis=1)
    return np.stack([px, py], axis=2)
