import functools

import numpy as np
import pytest

from rhalc_viz.car import (
    THETA,
    CarParams,
    V,
    X,
    Y,
    derivative,
    features_a,
    features_p,
    slip_angle,
    step,
    true_increments,
)

P = CarParams()


def test_straight_line_at_zero_steer():
    s0 = np.array([1.0, -2.0, 0.3, 0.5])
    a, dt = 0.7, 0.2
    s1 = step(s0, [a, 0.0], dt, P)
    dist = s0[V] * dt + 0.5 * a * dt**2
    np.testing.assert_allclose(s1[[X, Y]], s0[[X, Y]] + dist * np.array([np.cos(0.3), np.sin(0.3)]), rtol=1e-12)
    assert s1[THETA] == pytest.approx(0.3, abs=1e-15)
    assert s1[V] == pytest.approx(s0[V] + a * dt, rel=1e-12)


@pytest.mark.parametrize("alpha", [0.1, -0.35, 0.7])
def test_constant_steer_turns_on_analytic_radius(alpha):
    # With a = 0 the centre of mass moves on a circle of radius l_r / sin(beta).
    beta = slip_angle(alpha, P)
    radius = P.l_r / abs(np.sin(beta))
    s = np.array([0.0, 0.0, 0.0, 1.0])
    points = []
    for _ in range(40):
        s = step(s, [0.0, alpha], 0.2, P, substeps=8)
        points.append(s[[X, Y]])
    points = np.array(points)
    # Centre of the circle: at radius along the left normal of the initial velocity direction.
    heading = beta
    centre = np.sign(alpha) * radius * np.array([-np.sin(heading), np.cos(heading)])
    np.testing.assert_allclose(np.linalg.norm(points - centre, axis=1), radius, rtol=1e-6)


def test_rk4_error_falls_at_fourth_order():
    s0 = np.array([0.0, 0.0, 0.4, 1.5])
    u = np.array([-1.0, 0.5])
    exact = step(s0, u, 1.0, P, substeps=512)
    errors = [np.linalg.norm(step(s0, u, 1.0, P, substeps=n) - exact) for n in (2, 4, 8, 16)]
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(orders > 3.7), orders
    assert np.all(orders < 4.5), orders


def test_features_and_true_increments_agree_with_step(rng):
    theta = rng.uniform(-np.pi, np.pi, 20)
    v = rng.uniform(0, 2, 20)
    alpha = rng.uniform(-0.7, 0.7, 20)
    xp = features_p(theta, v, alpha)
    np.testing.assert_allclose(xp[:, 0] ** 2 + xp[:, 1] ** 2, 1.0)
    np.testing.assert_array_equal(features_a(v, alpha), xp[:, 2:])
    dx, dy, dth = true_increments(xp, 0.2, P)
    for i in range(20):
        s1 = step([3.0, 4.0, theta[i], v[i]], [0.0, alpha[i]], 0.2, P)
        np.testing.assert_allclose([s1[X] - 3.0, s1[Y] - 4.0, s1[THETA] - theta[i]], [dx[i], dy[i], dth[i]], atol=1e-12)


def test_bad_params_rejected():
    with pytest.raises(ValueError, match="v_min"):
        CarParams(v_min=3.0)


def test_the_pilots_float_rk4_step_is_the_cars_step(rng):
    from rhalc_viz.control.pilot import _rk4_step

    for _ in range(200):
        s = np.array([*rng.normal(size=2), rng.uniform(-3, 3), rng.uniform(0, 2)])
        u = np.array([rng.uniform(-2, 2), rng.uniform(-0.78, 0.78)])
        np.testing.assert_allclose(_rk4_step(s, u, 0.2, CarParams()), step(s, u, 0.2, CarParams(), substeps=1),
                                   rtol=0, atol=1e-12)


def test_step_is_rk4_on_the_derivative(rng):
    """`step` works per component for speed; it must be the classic RK4 on `derivative`, for one state
    and for a batch. Here it gives the same bits, but not on every release: numpy 1.24's array sin and
    cos differ from `math`'s in the last bit. So to 1e-14, where any other integrator of DT = 0.2 s is
    off by more than 1e-6."""
    same = functools.partial(np.testing.assert_allclose, rtol=1e-14, atol=1e-14)

    def rk4(state, u, dt, substeps):
        s, h = np.array(state, dtype=float), dt / substeps
        for _ in range(substeps):
            k1 = derivative(s, u, P)
            k2 = derivative(s + 0.5 * h * k1, u, P)
            k3 = derivative(s + 0.5 * h * k2, u, P)
            k4 = derivative(s + h * k3, u, P)
            s = s + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return s

    states = np.column_stack([rng.normal(size=(200, 3)) * [5, 5, 3], rng.uniform(0, 2, 200)])
    inputs = rng.uniform(P.u_min, P.u_max, size=(200, 2))
    for substeps in (1, 4):
        for s, u in zip(states, inputs):
            same(step(s, u, 0.2, P, substeps), rk4(s, u, 0.2, substeps))
        same(step(states, inputs, 0.2, P, substeps), rk4(states, inputs, 0.2, substeps))
