"""Uncertainty-aware track margins: the first-order position covariance of a GP-mean rollout and
the penalised rows whose borders it tightens (`ControllerConfig.kappa`)."""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import numpy as np

from .config import MAX_TIGHTENING


class PenalisedRows:
    """The penalised rows g(U) = Mv v_{1..H} + Mp vec(p_{1..H}) + t(U) - e <= 0, fixed for one
    control step. With kappa > 0 both border rows of horizon step k carry the uncertainty margin
    t_k(U) = min(kappa_k * sigma_k(U), cap_k), sigma_k the std of n_k . p_{k+1} (`position_covariance`)
    and kappa_k = kappa sqrt(s_k) (`ControllerConfig.horizon_scale`),
    and H more rows kappa_k * sigma_k(U) - allowed_k <= 0 penalise uncertainty beyond what the cap
    absorbs, allowed_k = max(cap_k, kappa_k * sigma_k of the pure-pursuit start): the margin never makes
    the borders cross, more uncertainty than the cap always costs, except as much as plain tracking
    would meet anyway (a turn into headings or steering the data do not cover yet). The excess
    rows have zero Mv and Mp; their e is allowed_k."""

    def __init__(self, Mv, Mp, e, normal=None, kappa=None, cap=None):
        self.Mv, self.Mp, self.e = Mv, Mp, e
        self.normal, self.cap = normal, cap
        self.kappa = np.zeros(0) if kappa is None else np.asarray(kappa, dtype=float)
        """(H,) each horizon step's margin factor kappa sqrt(s_k) (`ControllerConfig.horizon_scale`);
        empty without margins."""
        if self.tightens:  # ... the lower and the upper border rows, then the excess rows, last
            H = len(cap)
            self.lower_rows, self.upper_rows, self.excess_rows = slice(-3 * H, -2 * H), slice(-2 * H, -H), slice(-H, None)

    @property
    def tightens(self) -> bool:
        return self.kappa.size > 0

    def margins(self, rollout) -> "Margins":
        """The uncertainty margins t(U) at a rollout, with the std and error weights they come from."""
        weights, std = normal_std(rollout, self.normal)
        return Margins(weights, std, np.minimum(self.kappa * std, self.cap))

    def value(self, rollout, margins: "Margins | None" = None) -> np.ndarray:
        """g(U) at a rollout; with kappa > 0 its `margins` (computed here when not given)."""
        g = self.Mv @ rollout.v[1:] + self.Mp @ rollout.pos[1:].ravel() - self.e
        if self.tightens:
            t = margins.tightening
            g[self.lower_rows] += t
            g[self.upper_rows] += t
            g[self.excess_rows] += self.kappa * margins.std
        return g

    def add_jacobian(self, G: np.ndarray, rollout, models, Dxp, timer) -> None:
        """G += d g / d du of the margin terms (Dxp: the rollout's map of du to the GP inputs)."""
        d = self.sigma_jacobian(rollout, models, Dxp, timer) * self.kappa[:, None]
        G[self.excess_rows] += d
        d[self.kappa * rollout.margins.std >= self.cap] = 0.0  # a capped margin does not move
        G[self.lower_rows] += d
        G[self.upper_rows] += d

    def sigma_jacobian(self, rollout, models, Dxp, timer) -> np.ndarray:
        """d sigma / d du, (H, 2H). Through the GP covariances at the horizon inputs; the lever of the
        heading error (d mu / d theta) is held at its nominal value (it needs the mean's Hessian)."""
        t0 = time.perf_counter()
        grads = models.stack.quadratic_form_grad(rollout.lin, rollout.margins.weights)  # (3, H, H, 4)
        timer["gp"] += time.perf_counter() - t0
        dvar = np.einsum("gkmc,mcn->kn", grads, Dxp)
        return dvar / (2.0 * np.maximum(rollout.margins.std, 1e-12))[:, None]


class Margins(NamedTuple):
    """The uncertainty margins of a rollout's horizon rows (`PenalisedRows.margins`)."""

    weights: np.ndarray
    """(3, H, H) the GP errors' weights in n_k . d p_{k+1} (`normal_error_weights`)."""
    std: np.ndarray
    """(H,) std of n_k . p_{k+1}."""
    tightening: np.ndarray
    """(H,) how far each row's borders move inwards, min(kappa * std, cap)."""


def penalised_rows(config, car, planes, baseline=None) -> PenalisedRows:
    """Speed bounds and the track half-planes `planes` (tightened by kappa times the position std,
    at most MAX_TIGHTENING of each row's half corridor, more uncertainty than the pure-pursuit
    start `baseline` has penalised), or (OED) the area box."""
    H = config.horizon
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
        return PenalisedRows(Mv_all, Mp_all, np.concatenate([ev, eg]))
    cap = MAX_TIGHTENING * 0.5 * (planes.upper - planes.lower)
    kappa = config.kappa * np.sqrt(config.covariance_scale())
    allowed = cap if baseline is None else np.maximum(cap, kappa * normal_std(baseline, planes.normal)[1])
    Mv_all = np.vstack([Mv_all, np.zeros((H, H))])
    Mp_all = np.vstack([Mp_all, np.zeros((H, 2 * H))])
    return PenalisedRows(Mv_all, Mp_all, np.concatenate([ev, eg, allowed]), planes.normal, kappa, cap)


def normal_std(rollout, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(error weights, std of n_k . p_{k+1}) of a rollout for the normals `normal`."""
    w = normal_error_weights(theta_lever(rollout.lin, rollout.theta), normal)
    var = np.einsum("gkm,gmn,gkn->k", w, rollout.lin.cov, w)
    return w, np.sqrt(np.maximum(var, 0.0))


def theta_lever(lin, theta: np.ndarray) -> np.ndarray:
    """Q_i = sum_{m<=i} c_m, c_m = (d mu_x / d theta, d mu_y / d theta) at horizon step m, shape (H, 2),
    from the three GPs' `StackLinearization` `lin`: a heading error made before step j moves p_{k+1}
    by (Q_k - Q_j) per radian."""
    th = np.asarray(theta)[:-1]
    grad = lin.mean_grad[:2]  # d mu_{x,y} / d (cos theta, sin theta, ...)
    return np.cumsum((-np.sin(th) * grad[:, :, 0] + np.cos(th) * grad[:, :, 1]).T, axis=0)


def normal_error_weights(Q: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """(3, H, H), the weights of GP_x, GP_y and GP_theta: n_k . d p_{k+1} = sum_j w_x[k, j] w_x,j +
    w_y[k, j] w_y,j + w_theta[k, j] w_theta,j in the GP errors w (see `position_covariance`), so that
    its variance is sum over the GPs of w[k] Sigma w[k]."""
    upto, before = _triangles(len(normal))
    nq = normal @ Q.T  # [k, j] = n_k . Q_j
    return np.stack([normal[:, :1] * upto, normal[:, 1:] * upto, (np.diag(nq)[:, None] - nq) * before])


@functools.lru_cache(maxsize=32)
def _triangles(H: int) -> tuple[np.ndarray, np.ndarray]:
    """Lower-triangular masks (j <= k, j < k) of an H x H matrix."""
    upto = np.tril(np.ones((H, H)))
    before = np.tril(upto, -1)
    upto.setflags(write=False)
    before.setflags(write=False)
    return upto, before


def position_covariance(lin, theta: np.ndarray) -> np.ndarray:
    """(H, 2, 2) covariance of the predicted positions p_1..p_H of a GP-mean rollout, to first order,
    from the three GPs' `StackLinearization` `lin` at its inputs.

    The GP errors w_j = f(z_j) - mu(z_j) at the rollout's inputs z_0..z_{H-1} are jointly Gaussian
    with each GP's latent posterior covariance (independent across the three GPs; the true
    increments carry no process noise). Linearising the rollout around the mean (the error in theta
    enters the next position increments through d mu_{x,y} / d theta = -sin(theta) d mu / d cos
    + cos(theta) d mu / d sin; the inputs' own uncertainty is not fed back into the variances):

        d theta_k = sum_{j<k} w_theta,j
        d p_{k+1} = sum_{j<=k} w_p,j + sum_{j<k} (Q_k - Q_j) w_theta,j,   Q_i = sum_{m<=i} c_m,

    with c_m = (d mu_x / d theta, d mu_y / d theta) at step m. Correlated errors at nearby inputs add
    up, as a systematic model error does."""
    cov_x, cov_y, cov_th = lin.cov
    Q = theta_lever(lin, theta)
    sum_x = np.cumsum(np.cumsum(cov_x, axis=0), axis=1).diagonal()  # 1^T S[:k+1, :k+1] 1
    sum_y = np.cumsum(np.cumsum(cov_y, axis=0), axis=1).diagonal()
    H = len(Q)
    out = np.zeros((H, 2, 2))
    out[:, 0, 0], out[:, 1, 1] = sum_x, sum_y
    for k in range(1, H):
        C = Q[k] - Q[:k]  # (k, 2): coefficients of w_theta,0..k-1
        out[k] += C.T @ cov_th[:k, :k] @ C
    return out
