import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from rhalc_viz.models.gp import (
    GP,
    GPBounds,
    GPNumericalError,
    GPParams,
    Linearization,
    log_marginal_likelihood,
)


def _problem(rng, d, n, m=5, noise_var=1e-3):
    """Random data, hyperparameters and query points on a box ~2 length scales wide."""
    params = GPParams(rng.uniform(0.6, 1.8, d), float(rng.uniform(0.5, 2.0)), noise_var)
    X = rng.uniform(-2.0, 2.0, (n, d))
    y = np.sin(X @ rng.normal(size=d)) + 0.1 * rng.normal(size=n)
    Xs = rng.uniform(-2.0, 2.0, (m, d))
    return GP(X, y, params), Xs


def _central_fd(f, x, h):
    """Central finite differences of scalar f at every entry of array x."""
    g = np.zeros(x.shape)
    for idx in np.ndindex(x.shape):
        e = np.zeros(x.shape)
        e[idx] = h
        g[idx] = (f(x + e) - f(x - e)) / (2 * h)
    return g


def _per_point_fd(f, Xs, h=1e-5):
    """d f(x_i)_i / d x_i for a function returning one value per query point."""
    g = np.zeros(Xs.shape)
    for c in range(Xs.shape[1]):
        e = np.zeros(Xs.shape)
        e[:, c] = h
        g[:, c] = (f(Xs + e) - f(Xs - e)) / (2 * h)
    return g


SIZES = pytest.mark.parametrize("d, n", [(2, 5), (2, 50), (4, 5), (4, 50)])


# ----------------------------------------------------------------------------- gradients


@SIZES
def test_lml_gradient_matches_finite_differences(rng, d, n):
    gp, _ = _problem(rng, d, n)
    theta = gp.params.to_log()
    value, grad = log_marginal_likelihood(theta, gp.X, gp.y)
    assert value == pytest.approx(gp.log_marginal_likelihood(), rel=1e-12)
    fd = _central_fd(lambda t: log_marginal_likelihood(t, gp.X, gp.y)[0], theta, 1e-5)
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-7)


@SIZES
def test_mean_gradient_matches_finite_differences(rng, d, n):
    gp, Xs = _problem(rng, d, n)
    np.testing.assert_allclose(gp.mean_grad(Xs), _per_point_fd(gp.mean, Xs), rtol=1e-5, atol=1e-8)


@SIZES
def test_var_gradient_matches_finite_differences(rng, d, n):
    gp, Xs = _problem(rng, d, n)
    np.testing.assert_allclose(gp.linearize(Xs).var_grad, _per_point_fd(gp.var, Xs), rtol=1e-5, atol=1e-8)


@SIZES
def test_entropy_gradient_matches_finite_differences(rng, d, n):
    gp, Xs = _problem(rng, d, n, m=6)
    Xs[5] = Xs[4] + 0.05  # two nearly coincident horizon inputs: strong coupling through Sigma
    fd = _central_fd(gp.entropy, Xs, 1e-5)
    np.testing.assert_allclose(gp.linearize(Xs).entropy_grad, fd, rtol=1e-5, atol=1e-7)


def test_linearize_agrees_with_the_single_queries(rng):
    gp, Xs = _problem(rng, 4, 50, m=7)
    lin = gp.linearize(Xs)
    assert isinstance(lin, Linearization)
    np.testing.assert_allclose(lin.mean, gp.mean(Xs), rtol=1e-12)
    np.testing.assert_allclose(lin.mean_grad, gp.mean_grad(Xs), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(lin.var, gp.var(Xs), rtol=1e-10)
    np.testing.assert_allclose(lin.var, np.diag(gp.cov(Xs)), rtol=1e-10)
    assert lin.entropy == pytest.approx(gp.entropy(Xs), rel=1e-12)


@pytest.mark.parametrize("widths", [(4,), (2, 1, 1), (1, 3), (1, 1, 1, 1)])
def test_grid_mean_is_the_mean_on_the_whole_grid(rng, widths):
    """The mean on a Cartesian product of blocks of inputs, from one kernel matrix per block, equals
    `mean` on every point of the product grid, in C order."""
    gp, _ = _problem(rng, 4, 40, noise_var=1e-2)
    blocks = [rng.uniform(-2.0, 2.0, (int(rng.integers(2, 6)), w)) for w in widths]
    grid = np.stack(np.meshgrid(*[np.arange(len(b)) for b in blocks], indexing="ij"), -1).reshape(-1, len(blocks))
    points = np.hstack([b[grid[:, i]] for i, b in enumerate(blocks)])
    got = gp.grid_mean(*blocks)
    assert got.shape == tuple(len(b) for b in blocks)
    np.testing.assert_allclose(got.ravel(), gp.mean(points), rtol=1e-10, atol=1e-12 * np.abs(gp.y).max())


def test_grid_mean_says_which_inputs_are_wrong(rng):
    gp, _ = _problem(rng, 4, 10)
    with pytest.raises(ValueError, match="cover 3 of the GP's 4 inputs"):
        gp.grid_mean(np.zeros((3, 2)), np.zeros(3))
    with pytest.raises(ValueError, match="inputs 2..4 of 4"):
        gp.grid_mean(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="finite"):
        gp.grid_mean(np.full((3, 4), np.nan))


def test_single_point_gives_m_equals_one(rng):
    gp, Xs = _problem(rng, 4, 20)
    lin = gp.linearize(Xs[0])
    assert lin.mean.shape == lin.var.shape == (1,)
    assert lin.mean_grad.shape == lin.var_grad.shape == lin.entropy_grad.shape == (1, 4)
    assert gp.cov(Xs[0]).shape == (1, 1)
    assert lin.entropy == pytest.approx(np.log(lin.var[0] + gp.params.noise_var), rel=1e-12)


# ----------------------------------------------------------------------------- against sklearn


@pytest.mark.parametrize("d, n", [(2, 30), (4, 80)])
def test_matches_sklearn_with_the_same_hyperparameters(rng, d, n):
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    gp, Xs = _problem(rng, d, n, m=12, noise_var=1e-2)
    p = gp.params
    # Free (not "fixed") bounds so sklearn can also return the LML gradient; optimizer=None keeps them.
    kernel = ConstantKernel(p.signal_var, (1e-9, 1e9)) * RBF(p.length_scales, (1e-9, 1e9)) + WhiteKernel(
        p.noise_var, (1e-12, 1e9)
    )
    sk = GaussianProcessRegressor(kernel, alpha=0.0, optimizer=None, normalize_y=False).fit(gp.X, gp.y)
    mean, cov = sk.predict(Xs, return_cov=True)
    cov -= p.noise_var * np.eye(len(Xs))  # sklearn's predictive cov includes WhiteKernel noise
    # atol 1e-12: off-diagonal covariances pass through 0, and sf2 - |v|^2 cancels ~1e-16 * cond(K).
    np.testing.assert_allclose(gp.mean(Xs), mean, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(gp.cov(Xs), cov, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(gp.var(Xs), np.diag(cov), rtol=1e-8, atol=1e-12)
    assert gp.log_marginal_likelihood() == pytest.approx(sk.log_marginal_likelihood_value_, rel=1e-8)
    # sklearn's theta order is [log sf2, log l_1..l_d, log sn2]; ours is [log l, log sf2, log sn2].
    sk_value, sk_grad = sk.log_marginal_likelihood(sk.kernel_.theta, eval_gradient=True)
    value, grad = log_marginal_likelihood(p.to_log(), gp.X, gp.y)
    assert value == pytest.approx(sk_value, rel=1e-8)
    np.testing.assert_allclose(grad, np.r_[sk_grad[1 : d + 1], sk_grad[0], sk_grad[-1]], rtol=1e-7, atol=1e-9)


# ----------------------------------------------------------------------------- covariance and entropy


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(0, 40),
    m=st.integers(1, 15),
    log10_noise=st.floats(-4, -1),
)
def test_posterior_covariance_is_symmetric_psd(seed, n, m, log10_noise):
    r = np.random.default_rng(seed)
    params = GPParams(r.uniform(0.3, 2.0, 3), 1.0, 10.0**log10_noise)
    X = r.uniform(-2, 2, (n, 3))
    Xs = r.uniform(-2, 2, (m, 3))
    Xs[r.integers(m, size=m // 3)] = Xs[0]  # some repeated query points, where Sigma is singular
    Xs[m // 2 :: 4] += 1e-7
    cov = GP(X, r.normal(size=n), params).cov(Xs)
    np.testing.assert_array_equal(cov, cov.T)
    assert np.linalg.eigvalsh(cov).min() >= -1e-12


@pytest.mark.parametrize("n", [0, 10])
def test_entropy_of_two_identical_points_far_from_data(rng, n):
    sf2, sn2 = 0.7, 1e-3
    gp = GP(rng.uniform(-1, 1, (n, 2)), rng.normal(size=n), GPParams(np.ones(2), sf2, sn2))
    Xs = np.full((2, 2), 50.0)  # 50 length scales away: Sigma = sf2 * ones((2, 2)) exactly
    lin = gp.linearize(Xs)
    assert lin.entropy == pytest.approx(np.log((sf2 + sn2) ** 2 - sf2**2), rel=1e-12)
    assert np.all(np.isfinite(lin.entropy_grad))


def test_entropy_of_repeated_point_near_data_is_analytic(rng):
    gp, Xs = _problem(rng, 4, 50, noise_var=1e-6)
    sn2, v = gp.params.noise_var, gp.var(Xs[0])[0]
    lin = gp.linearize(np.repeat(Xs[:1], 3, axis=0))
    # det(v 1 1^T + sn2 I_3) = sn2^2 (3 v + sn2)
    assert lin.entropy == pytest.approx(np.log(sn2**2 * (3 * v + sn2)), abs=1e-5)
    assert np.all(np.isfinite(lin.entropy_grad))


def test_entropy_stays_finite_when_noise_is_negligible():
    # sn2 = 1e-300 leaves Sigma + sn2 I singular in floating point: the eigenvalue-clipping guard
    # must still return finite values rather than -inf / NaN.
    gp = GP(np.zeros((0, 2)), np.zeros(0), GPParams(np.ones(2), 1.0, 1e-300))
    Xs = np.full((3, 2), 5.0)
    lin = gp.linearize(Xs)
    assert np.isfinite(lin.entropy) and np.isfinite(gp.entropy(Xs))
    assert np.all(np.isfinite(lin.entropy_grad))


# ----------------------------------------------------------------------------- conditioning


@pytest.mark.parametrize("m", [1, 7])
def test_condition_on_equals_full_conditioning(rng, m):
    gp, Xs = _problem(rng, 4, 40)
    X_new = rng.uniform(-2, 2, (m, 4))
    y_new = rng.normal(size=m)
    updated = gp.condition_on(X_new, y_new)
    full = GP(np.vstack([gp.X, X_new]), np.r_[gp.y, y_new], gp.params)
    assert updated.n == 40 + m and gp.n == 40
    np.testing.assert_allclose(updated.linearize(Xs).mean, full.mean(Xs), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(updated.cov(Xs), full.cov(Xs), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(
        updated.linearize(Xs).entropy_grad, full.linearize(Xs).entropy_grad, rtol=1e-9, atol=1e-10
    )
    assert updated.log_marginal_likelihood() == pytest.approx(full.log_marginal_likelihood(), rel=1e-10)


def test_condition_on_empty_gp_and_chained_updates(rng):
    gp, Xs = _problem(rng, 2, 30)
    empty = GP(np.zeros((0, 2)), np.zeros(0), gp.params)
    chained = empty.condition_on(gp.X[:10], gp.y[:10]).condition_on(gp.X[10:], gp.y[10:])
    np.testing.assert_allclose(chained.mean(Xs), gp.mean(Xs), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(chained.cov(Xs), gp.cov(Xs), rtol=1e-10, atol=1e-12)


def test_mean_interpolates_training_data_when_noise_is_tiny(rng):
    X = rng.uniform(-2, 2, (25, 2))
    y = np.cos(X).sum(axis=1)
    gp = GP(X, y, GPParams(np.ones(2), 1.0, 1e-10))
    np.testing.assert_allclose(gp.mean(X), y, atol=1e-6)
    assert np.all(gp.var(X) < 1e-8)


def test_with_params_refactorises(rng):
    gp, Xs = _problem(rng, 2, 20)
    other = GPParams(np.array([0.4, 3.0]), 2.0, 1e-2)
    np.testing.assert_allclose(gp.with_params(other).cov(Xs), GP(gp.X, gp.y, other).cov(Xs), rtol=1e-12)


# ----------------------------------------------------------------------------- fitting


def test_fit_recovers_known_length_scales(rng):
    true = GPParams(np.array([0.5, 2.0]), 1.0, 1e-4)
    X = rng.uniform(-3.0, 3.0, (150, 2))  # box 12 and 3 length scales wide
    Z = X / true.length_scales
    K = true.signal_var * np.exp(-0.5 * ((Z[:, None, :] - Z[None, :, :]) ** 2).sum(-1))
    y = np.linalg.cholesky(K + true.noise_var * np.eye(150)) @ rng.normal(size=150)
    fitted = GP.fit(X, y, restarts=2, seed=0)
    # 20 %: the ML estimate from one sample path scatters; over 10 seeds of this design the worst
    # error was 9 %. A wrong gradient or a stuck optimiser lands far off or at a bound instead.
    np.testing.assert_allclose(fitted.params.length_scales, true.length_scales, rtol=0.20)
    assert fitted.log_marginal_likelihood() >= GP(X, y, true).log_marginal_likelihood()


def test_fit_is_deterministic_and_respects_bounds(rng):
    X = rng.uniform(-1, 1, (30, 2))
    y = np.sin(3 * X[:, 0]) + 0.01 * rng.normal(size=30)
    bounds = GPBounds(length_scale=(0.5, 5.0), signal_var=(0.01, 10.0), noise_var=(1e-3, 1e-1))
    a = GP.fit(X, y, bounds=bounds, restarts=1, seed=3)
    b = GP.fit(X, y, bounds=bounds, restarts=1, seed=3)
    np.testing.assert_array_equal(a.params.to_log(), b.params.to_log())
    box = bounds.log_box(2)
    assert np.all(a.params.to_log() >= box[:, 0] - 1e-12) and np.all(a.params.to_log() <= box[:, 1] + 1e-12)
    assert a.params.noise_var == pytest.approx(1e-3, rel=1e-6)  # near-noiseless data: at the floor


def _failing_cholesky(monkeypatch, failures: int | None = None) -> list:
    """Make LAPACK's Cholesky (dpotrf) report "not positive definite" on its first `failures` calls
    (None: on every call); returns the list of the diagonals it was called with."""
    original, calls = scipy.linalg.lapack.dpotrf, []

    def dpotrf(a, lower=0, clean=1):
        calls.append(np.diagonal(a).copy())
        if failures is None or len(calls) <= failures:
            return a, 1  # the leading minor of order 1 is not positive
        return original(a, lower=lower, clean=clean)

    monkeypatch.setattr(scipy.linalg.lapack, "dpotrf", dpotrf)
    return calls


def test_fit_raises_when_every_start_fails(rng, monkeypatch):
    _failing_cholesky(monkeypatch)
    with pytest.raises(GPNumericalError, match="noise_var lower bound"):
        GP.fit(rng.normal(size=(10, 2)), rng.normal(size=10), restarts=1)


# ----------------------------------------------------------------------------- numerical failures


def test_cholesky_failure_says_what_to_change(rng, monkeypatch):
    _failing_cholesky(monkeypatch)
    with pytest.raises(GPNumericalError) as info:
        GP(rng.normal(size=(5, 2)), rng.normal(size=5), GPParams.default(2))
    message = str(info.value)
    for hint in ("noise_var lower bound", "duplicate inputs", "rescale"):
        assert hint in message


def test_jitter_retry_recovers_from_one_failure(rng, monkeypatch):
    X, y = rng.normal(size=(8, 2)), rng.normal(size=8)
    params = GPParams.default(2)
    calls = _failing_cholesky(monkeypatch, failures=1)
    gp = GP(X, y, params)
    monkeypatch.undo()
    assert gp.jitter == pytest.approx(1e-10 * params.signal_var)
    np.testing.assert_allclose(calls[1] - calls[0], gp.jitter, rtol=1e-3)
    assert GP(X, y, params).jitter == 0.0


def test_duplicate_inputs_with_tiny_noise_need_jitter_but_work():
    X = np.zeros((20, 2))
    gp = GP(X, np.ones(20), GPParams(np.ones(2), 1.0, 1e-300))
    assert gp.jitter > 0
    assert np.isfinite(gp.mean(np.ones(2))).all()


# ----------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "X, y, match",
    [
        (np.zeros(5), np.zeros(5), r"X must have shape \(N, 2\)"),
        (np.zeros((5, 3)), np.zeros(5), r"X must have shape \(N, 2\)"),
        (np.zeros((5, 2)), np.zeros((5, 2)), r"y must have shape \(N,\)"),
        (np.zeros((5, 2)), np.zeros(4), "mismatched lengths"),
        (np.zeros((5, 2)), np.r_[0.0, np.nan, 0, 0, 0], "y contains NaN"),
        (np.r_[[[np.inf, 0.0]], np.zeros((4, 2))], np.zeros(5), "X contains NaN or inf"),
    ],
)
def test_bad_training_data_is_named(X, y, match):
    with pytest.raises(ValueError, match=match):
        GP(X, y, GPParams.default(2))


def test_bad_query_inputs_and_params_are_named(rng):
    gp, _ = _problem(rng, 2, 10)
    with pytest.raises(ValueError, match=r"shape \(M, 2\)"):
        gp.linearize(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="NaN"):
        gp.mean([np.nan, 0.0])
    with pytest.raises(ValueError, match="mismatched lengths"):
        gp.condition_on(np.zeros((2, 2)), np.zeros(3))
    with pytest.raises(ValueError, match="length_scales"):
        GPParams(np.array([1.0, -1.0]), 1.0, 1e-3)
    with pytest.raises(ValueError, match="noise_var"):
        GPParams(np.ones(2), 1.0, 0.0)
    with pytest.raises(ValueError, match="noise_var"):
        GPBounds(noise_var=(1e-1, 1e-3))


@given(st.lists(st.floats(-5, 5), min_size=3, max_size=8))
def test_params_log_round_trip(theta):
    theta = np.array(theta)
    p = GPParams.from_log(theta)
    np.testing.assert_allclose(p.to_log(), theta, rtol=0, atol=1e-12)
    assert p.dim == theta.size - 2
    assert GPParams.default(3).to_log().shape == (5,)


def test_gp_is_immutable(rng):
    gp, _ = _problem(rng, 2, 10)
    with pytest.raises(ValueError):
        gp.X[0, 0] = 1.0
    with pytest.raises(AttributeError):
        gp.params.noise_var = 1.0


@pytest.mark.parametrize("dim,n", [(2, 5), (4, 50)])
def test_quadratic_form_gradient_matches_finite_differences(dim, n, rng):
    X = rng.normal(size=(n, dim))
    gp = GP(X, np.sin(X).sum(axis=1), GPParams(rng.uniform(0.5, 2.0, dim), 1.3, 1e-3))
    Xs = rng.normal(size=(4, dim))
    W = rng.normal(size=(3, 4))
    grad = gp.quadratic_form_grad(Xs, W)
    h = 1e-6
    for r in range(3):
        f = lambda Z: W[r] @ gp.cov(Z) @ W[r]  # noqa: E731
        for i in range(4):
            for c in range(dim):
                E = np.zeros_like(Xs)
                E[i, c] = h
                fd = (f(Xs + E) - f(Xs - E)) / (2 * h)
                assert grad[r, i, c] == pytest.approx(fd, rel=1e-5, abs=1e-8)
