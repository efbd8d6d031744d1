"""The compiled engine (`control._kernels`) against the numpy reference: each piece of one SCP
iteration at the same iterate, to 1e-10 relative to each array's own scale, for every mode,
objective, horizon and margin setting; and whole plans of both engines at the same optimum."""

import dataclasses
import itertools
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from helpers import dense_models, start_state

from rhalc_viz.car import CarParams, features_p, true_increments
from rhalc_viz.control import Controller, ControllerConfig
from rhalc_viz.control.engine import KernelLinearization, kernels
from rhalc_viz.models.dynamics import Dataset, DynamicsModels
from rhalc_viz.models.stack import PANELS_FROM, triangular_panels
from rhalc_viz.threads import usable_cores

pytestmark = pytest.mark.skipif(kernels() is None, reason="numba cannot be imported here")

TOL = 1e-10


def noisy_models(n: int, noise_std: float, seed: int = 0, input_set: str = "mid-speed") -> DynamicsModels:
    """GPs on n random samples of the true car, with observation noise of `noise_std`."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(0, 2, n)
    a = rng.uniform(-1, 1, n)
    xp = features_p(rng.uniform(-np.pi, np.pi, n), v + (0.1 * a if input_set == "mid-speed" else 0.0),
                    rng.uniform(-0.8, 0.8, n))
    dx, dy, dth = true_increments(xp, 0.2, CarParams())
    noise = noise_std * rng.normal(size=(3, n))
    return DynamicsModels.fit(Dataset(xp, dx + noise[0], dy + noise[1], dth + noise[2], np.zeros(n, bool), input_set))


@pytest.fixture(scope="module")
def models():
    """Noise of 5 cm on 60 rows: K + sn2 I is well conditioned, so the engines' different orders of
    summation (loops against BLAS kernels with FMA) give the same sums to 1e-10. With 1 cm on 150
    rows they differ by up to 4e-9 (the variances, where Kss - V^T V cancels), see the next test."""
    return noisy_models(60, 5e-2)


@pytest.fixture(scope="module")
def paper_models():
    """Models on the paper's speed input (v_k, not the step's mid speed)."""
    return noisy_models(60, 5e-2, seed=3, input_set="paper")


def close(a, b, what, tol=TOL):
    """a equals b to `tol` relative to b's largest entry (1 where b is all zeros)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert a.shape == b.shape, what
    scale = max(float(np.abs(b).max(initial=0.0)), 1e-300) if np.any(b) else 1.0
    err = float(np.abs(a - b).max(initial=0.0)) / scale
    assert err <= tol, f"{what}: relative error {err:.2e}"


def iterate(models, track, mode, objective, horizon, kappa, rng):
    """Both engines' rollout at the same random inputs, prepared on the same rows, and their QP data."""
    ctrl = Controller()
    base = ControllerConfig(mode=mode, objective=objective, horizon=horizon, kappa=kappa, gamma=10.0)
    state = start_state(track, 1.0, 0.7)
    U = np.column_stack([rng.uniform(-1, 1, horizon), rng.uniform(-0.4, 0.4, horizon)])
    s = track.project(state[:2]).s
    reference = ctrl.problem(state, models, dataclasses.replace(base, engine="numpy"), track, s)
    rows = ctrl.start_at(reference, ctrl.rollout(reference, U)).rows  # the penalised rows both engines use
    out = {}
    for engine in ("numpy", "compiled"):
        problem = ctrl.problem(state, models, dataclasses.replace(base, engine=engine), track, s)
        ev = ctrl.rollout(problem, U, rows)
        quad, curved = ctrl.quadratic_model(problem, ev, rows)
        out[engine] = ev, quad, curved
    assert isinstance(out["compiled"][0].lin, KernelLinearization)
    return out


CASES = [
    *itertools.product(["rhalc"], ["logdet", "marginal", "variance", "none"], [5], [0.0, 4.0]),
    ("rhalc", "logdet", 10, 4.0),
    ("rhalc", "logdet", 20, 4.0),
    ("rhalc", "marginal", 20, 0.0),
    ("tracking", "logdet", 5, 4.0),
    ("tracking", "logdet", 20, 0.0),
    ("oed", "logdet", 5, 0.0),
    ("oed", "variance", 10, 0.0),
    ("oed", "logdet", 20, 0.0),
]


def check_pieces(models, track, rng, mode, objective, horizon, kappa):
    """Each piece of one iteration of the compiled engine against the numpy reference's, to TOL."""
    out = iterate(models, track, mode, objective, horizon, kappa, rng)
    (ref, qref, curved_ref), (got, qgot, curved) = out["numpy"], out["compiled"]
    # The rollout and its GP quantities.
    for name in ("v", "theta", "pos", "violation"):
        close(getattr(got, name), getattr(ref, name), name)
    for name in ("mean", "var", "cov", "entropy", "mean_grad"):
        close(getattr(got.lin, name), getattr(ref.lin, name), f"lin.{name}")
    for name in ("info", "cost", "merit"):
        close(getattr(got, name), getattr(ref, name), name)
    if kappa > 0:
        for name in ("std", "tightening", "weights"):
            close(getattr(got.margins, name), getattr(ref.margins, name), f"margins.{name}")
    # The QP data. The curvature rows are a factor L of the PSD part of the Hessian, unique up to an
    # orthogonal transformation (the eigenvectors' signs): compare W^T W and W^T w0.
    assert curved == curved_ref == (mode != "tracking" and objective != "none")
    for name in ("c", "T", "G", "h"):
        close(qgot[name], qref[name], name)
    close(qgot["W"].T @ qgot["W"], qref["W"].T @ qref["W"], "W^T W")
    close(qgot["W"].T @ qgot["w0"], qref["W"].T @ qref["w0"], "W^T w0")
    close(qgot["w0"] @ qgot["w0"], qref["w0"] @ qref["w0"], "|w0|^2")


@pytest.mark.parametrize("mode, objective, horizon, kappa", CASES)
def test_each_piece_of_an_iteration_agrees_with_the_numpy_reference(models, ucb, rng, mode, objective, horizon,
                                                                    kappa):
    check_pieces(models, ucb, rng, mode, objective, horizon, kappa)


@pytest.mark.parametrize("n", [1, 31, 33, 100, 200])
@pytest.mark.parametrize("width", [1, 7, 32])
def test_products_with_the_factors_panels_are_the_full_products(rng, n, width):
    """`triangular_panels` cut each L^-1 into blocks, and the kernels' products with them skip the
    zero blocks: the products with the square matrices, to rounding, for any width, including a last
    block narrower than the others (and one block of width n or more: the whole matrix)."""
    k = kernels()
    A = rng.normal(size=(n, n))
    Linv = np.linalg.inv(np.linalg.cholesky(A @ A.T + n * np.eye(n)))
    Q = rng.normal(size=(6, n))
    for w in (width, n):
        lower, upper = triangular_panels(np.stack([Linv, 2.0 * Linv]), w)
        for g, scale in enumerate((1.0, 2.0)):
            close(k._times_factor(Q, lower[g], w, True), scale * Q @ Linv, "Q L^-1", 1e-12)
            close(k._times_factor(Q, upper[g], w, False), scale * Q @ Linv.T, "Q L^-T", 1e-12)


@pytest.fixture(scope="module")
def large_models():
    """As `models`, on more rows than `PANELS_FROM`: the kernels take the factors in panels."""
    models = noisy_models(PANELS_FROM + 40, 5e-2)
    assert models.stack.kernel_arrays.panel_width < models.n_data
    return models


@pytest.mark.parametrize("mode, objective, horizon, kappa", [
    ("rhalc", "logdet", 5, 4.0), ("rhalc", "variance", 5, 0.0), ("rhalc", "marginal", 20, 0.0),
    ("oed", "logdet", 20, 0.0)])
def test_the_pieces_agree_with_the_factors_in_panels(large_models, ucb, rng, mode, objective, horizon, kappa):
    check_pieces(large_models, ucb, rng, mode, objective, horizon, kappa)


def test_ill_conditioned_models_agree_to_their_rounding(ucb, rng):
    """Models like the closed loop's: noise of 1 mm on 150 rows, noise variances of 1e-6 against
    signal variances of order one. K^-1 y then has entries of both signs up to ~3e3, and a GP mean is
    a sum of terms up to ~1e5 times its largest value, so the last bit of each kernel value moves it
    by ~1e-11 relative; the information gradient goes through (Sigma + sn2 I)^-1, of condition ~1e6.
    Measured: the rollout to 2e-9, the QP data to 8e-7 (c). A wrong formula moves them by O(1)."""
    out = iterate(dense_models(150), ucb, "rhalc", "logdet", 5, 4.0, rng)
    (ref, qref, _), (got, qgot, _) = out["numpy"], out["compiled"]
    for name in ("theta", "pos", "violation"):
        close(getattr(got, name), getattr(ref, name), name, 1e-7)
    for name in ("c", "G", "h"):
        close(qgot[name], qref[name], name, 1e-5)
    close(qgot["W"].T @ qgot["W"], qref["W"].T @ qref["W"], "W^T W", 1e-5)


def test_the_paper_speed_input_agrees_too(paper_models, ucb, rng):
    out = iterate(paper_models, ucb, "rhalc", "logdet", 5, 4.0, rng)
    (ref, qref, _), (got, qgot, _) = out["numpy"], out["compiled"]
    close(got.lin.mean, ref.lin.mean, "mean")
    close(qgot["G"], qref["G"], "G")
    close(qgot["c"], qref["c"], "c")


@pytest.mark.parametrize("mode, horizon", [("tracking", 5), ("tracking", 10), ("tracking", 20), ("rhalc", 5),
                                           ("rhalc", 10), ("rhalc", 20), ("oed", 5), ("oed", 10), ("oed", 20)])
def test_whole_plans_reach_the_same_optimum(models, ucb, mode, horizon):
    """A planted problem with one optimum: the car on the centre line at the reference speed, the
    information term weak (gamma 0.3) beside the tracking cost, or in OED strong and alone, from the
    same start; both engines converge to the same merit to 1e-6."""
    state = start_state(ucb, 1.0, 1.0)
    gamma = 10.0 if mode == "oed" else 0.3
    plans = {}
    for engine in ("numpy", "compiled"):
        cfg = ControllerConfig(mode=mode, horizon=horizon, gamma=gamma, kappa=0.0, second_start="never",
                               engine=engine)
        plans[engine] = Controller().plan(state, models, cfg, track=ucb, s_hint=1.0,
                                          guess=np.tile([0.0, 0.0], (horizon, 1)))
    ref, got = plans["numpy"], plans["compiled"]
    assert ref.status == got.status == "converged" and ref.iterations == got.iterations
    assert abs(got.merit - ref.merit) <= 1e-6 * max(1.0, abs(ref.merit))


def test_without_numba_the_numpy_engine_runs_with_a_warning(models, ucb, monkeypatch):
    """Where numba cannot be imported (a Python release it does not support yet), a compiled-engine
    config plans exactly as the numpy engine (whose dense QP then assembles and certifies in numpy
    too), after one warning."""
    import sys

    from rhalc_viz.control import engine

    state = start_state(ucb, 1.0, 0.7)
    monkeypatch.setitem(sys.modules, "numba", None)  # `import numba` raises ImportError
    monkeypatch.delitem(sys.modules, "rhalc_viz.control._kernels")
    engine.kernels.cache_clear()
    try:
        with pytest.warns(RuntimeWarning, match="numba cannot be imported"):
            assert engine.kernels() is None
        reference = Controller().plan(state, models, ControllerConfig(engine="numpy"), track=ucb, s_hint=1.0)
        plan = Controller().plan(state, models, ControllerConfig(engine="compiled"), track=ucb, s_hint=1.0)
    finally:
        engine.kernels.cache_clear()
    np.testing.assert_array_equal(plan.inputs, reference.inputs)
    assert plan.merit == reference.merit


@pytest.mark.parametrize("name", ["ucb", "upenn"])
def test_the_track_queries_agree_with_the_track(name, rng):
    """The compiled starts' track queries (`Track.kernel_arrays`) against `Track` and `pilot`, on
    the segment track and the spline one, from random states off the centre line with hints up to
    0.3 m off: the reference, the pure-pursuit inputs and the border rows agree to rounding."""
    from rhalc_viz.control.pilot import pursuit_inputs
    from rhalc_viz.track import HalfPlanes, Track

    track, k, car = Track.from_name(name), kernels(), CarParams()
    arrays = track.kernel_arrays
    for _ in range(200):
        s, lateral = rng.uniform(0, track.length), rng.uniform(-0.3, 0.3)
        p, hint = track.lift(s, lateral), s + rng.uniform(-0.3, 0.3)
        heading = np.arctan2(track.frame(s).tangent[1], track.frame(s).tangent[0]) + rng.uniform(-0.5, 0.5)
        state = np.array([p[0], p[1], heading, rng.uniform(0, 2)])
        close(k.track_reference(arrays, p[0], p[1], hint, 1.5, 0.2, 5),
              track.reference(track.project(p, hint).s, 1.5, 0.2, 5), "reference", 1e-12)
        close(k.pursuit_inputs(arrays, state, hint, 1.5, 0.2, 5, car.l_f, car.l_r, car.a_min, car.a_max,
                               car.steer_min, car.steer_max),
              pursuit_inputs(state, track, hint, 1.5, 0.2, 5, car), "pursuit inputs", 1e-12)
        positions = np.array([track.lift(s + 0.3 * j, lateral + 0.05 * j) for j in range(1, 6)])
        got, want = HalfPlanes.at(*k.half_planes(arrays, positions, hint), 0.1), track.half_planes(positions, 0.1, hint)
        for field in ("normal", "lower", "upper"):
            close(getattr(got, field), getattr(want, field), field, 1e-12)


def test_the_declared_signatures_are_the_plans_types(models, ucb):
    """`compile_kernels` compiles each kernel for its declared types; plans of every mode after it
    compile nothing more (a type that differed would add a second signature)."""
    from rhalc_viz.control import warm_up

    warm_up()
    state = start_state(ucb, 1.0, 0.7)
    for mode in ("rhalc", "tracking", "oed"):
        Controller().plan(state, models, ControllerConfig(mode=mode), track=None if mode == "oed" else ucb, s_hint=1.0)
    k = kernels()
    for name, signature in k.signatures().items():
        assert getattr(k, name).signatures == [signature], name


def test_with_numbas_jit_disabled_there_is_nothing_to_compile():
    """Under NUMBA_DISABLE_JIT (debugging the kernels as Python) the kernels are plain functions:
    `compile_kernels` leaves them be."""
    code = "from rhalc_viz.control.engine import compile_kernels; compile_kernels()"
    out = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, NUMBA_DISABLE_JIT="1"),
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr


@pytest.mark.slow
@pytest.mark.skipif(usable_cores() < 2, reason="the second process needs a second core")
def test_an_empty_cache_is_filled_by_two_processes(tmp_path):
    """With an empty cache, `warm_up` compiles half of the kernels in a second process: this one then
    loads them from the cache (a cache hit, which a compile here would not be) and compiles the rest."""
    child = """
import json
from rhalc_viz.control import warm_up
from rhalc_viz.control import _kernels as k
from rhalc_viz.control.engine import HELPER_KERNELS
warm_up()
hits = {name: sum(getattr(k, name).stats.cache_hits.values()) for name in k.signatures()}
assert all(len(getattr(k, name).signatures) == 1 for name in k.signatures())
print(json.dumps([sorted(name for name, n in hits.items() if n), sorted(HELPER_KERNELS)]))
"""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", child], env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    loaded, helper = json.loads(out.stdout)
    assert loaded == helper
