"""The three dynamics GPs queried together (models/stack.py) against each GP on its own and against
the posterior written out from its definition."""

import numpy as np
import pytest

from rhalc_viz.models.dynamics import DynamicsModels, random_dataset
from rhalc_viz.models.gp import GP, GPParams
from rhalc_viz.models.stack import GPStack


@pytest.fixture(scope="module")
def models():
    rng = np.random.default_rng(7)
    data = random_dataset(rng, 60, noise_std=1e-3)
    params = {
        "gp_x": GPParams(np.array([0.9, 1.3, 0.7, 0.5]), 0.02, 1e-5),
        "gp_y": GPParams(np.array([1.1, 0.8, 0.6, 0.4]), 0.03, 2e-5),
        "gp_theta": GPParams(np.array([0.5, 0.3]), 0.05, 1e-6),
    }
    return DynamicsModels.with_params(data, params)


def queries(models, rng, m=6):
    """Query inputs near the training rows (so that the posterior is informative)."""
    X = models.gp_x.X
    return X[rng.choice(len(X), m, replace=False)] + 0.05 * rng.standard_normal((m, 4))


def test_stack_values_equal_the_posterior_from_its_definition(models, rng):
    Xs = queries(models, rng)
    lin = models.stack.linearize(Xs)
    for g, (gp, cols) in enumerate(zip(models, ((0, 1, 2, 3), (0, 1, 2, 3), (2, 3)))):
        ell, sf2, sn2 = gp.params.length_scales, gp.params.signal_var, gp.params.noise_var

        def k(A, B):
            d = (A[:, None, :] - B[None, :, :]) / ell
            return sf2 * np.exp(-0.5 * (d**2).sum(-1))

        X, Z = gp.X, Xs[:, cols]
        K = k(X, X) + sn2 * np.eye(len(X))
        Ksx = k(Z, X)
        mean = Ksx @ np.linalg.solve(K, gp.y)
        cov = k(Z, Z) - Ksx @ np.linalg.solve(K, Ksx.T)
        np.testing.assert_allclose(lin.mean[g], mean, rtol=1e-7, atol=1e-10)
        np.testing.assert_allclose(lin.cov[g], cov, rtol=1e-6, atol=1e-9 * sf2)
        np.testing.assert_allclose(lin.var[g], np.diag(cov), rtol=1e-6, atol=1e-9 * sf2)
        sign, logdet = np.linalg.slogdet(cov + sn2 * np.eye(len(Z)))
        assert sign > 0 and lin.entropy[g] == pytest.approx(logdet, rel=1e-8, abs=1e-8)


def test_stack_equals_each_gp_on_its_own_and_is_flat_along_unseen_inputs(models, rng):
    stack = models.stack
    Xs = queries(models, rng)
    lin = stack.linearize(Xs)
    H_all = stack.entropy_hessian(lin)
    V_all = stack.var_hessian(lin)
    w = rng.standard_normal((3, 4, len(Xs)))
    Q_all = stack.quadratic_form_grad(lin, w)
    for g, (gp, cols) in enumerate(zip(models, lin.dims)):
        own = gp.linearize(Xs[:, cols])
        for name in ("mean", "var", "cov", "entropy"):
            np.testing.assert_allclose(getattr(lin, name)[g], getattr(own, name), rtol=1e-9, atol=1e-12)
        for name in ("mean_grad", "var_grad", "entropy_grad"):
            full = getattr(lin, name)[g]
            np.testing.assert_allclose(full[:, cols], getattr(own, name), rtol=1e-7, atol=1e-9 * np.abs(full).max())
            assert np.all(np.delete(full, cols, axis=1) == 0)
        ix = np.ix_(range(len(Xs)), cols, range(len(Xs)), cols)
        np.testing.assert_allclose(H_all[g][ix], gp.entropy_hessian(own), rtol=1e-7, atol=1e-9 * np.abs(H_all[g]).max())
        np.testing.assert_allclose(V_all[g][:, cols][:, :, cols], gp.var_hessian(own), rtol=1e-7,
                                   atol=1e-9 * np.abs(V_all[g]).max())
        np.testing.assert_allclose(Q_all[g][..., cols], gp.quadratic_form_grad(Xs[:, cols], w[g], own), rtol=1e-7,
                                   atol=1e-9 * np.abs(Q_all[g]).max())
        unseen = [c for c in range(4) if c not in cols]
        assert np.all(H_all[g][:, unseen] == 0) and np.all(V_all[g][:, unseen] == 0)


def test_stack_needs_gps_conditioned_on_the_same_rows(models):
    gp_x, gp_y, gp_theta = models
    other = GP(gp_theta.X[::-1], gp_theta.y[::-1], gp_theta.params)  # the same rows in another order
    with pytest.raises(ValueError, match="GP 2 of the stack is not conditioned on the stack's rows"):
        GPStack((gp_x, gp_y, other), gp_x.X, (range(4), range(4), range(2, 4)))


def test_stack_rejects_non_finite_queries(models):
    with pytest.raises(ValueError, match="NaN or inf"):
        models.stack.linearize(np.full((3, 4), np.nan))
