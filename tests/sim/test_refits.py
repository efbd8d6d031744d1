"""Refits off the loop's thread (`SimConfig.refit_delay`): the refit's models take over at a fixed
row count, so a slow machine gives the same run, and a pending refit is dropped where it no longer
belongs to the run."""

import dataclasses
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from rhalc_viz.models.dynamics import DynamicsModels
from rhalc_viz.sim import learning as learning_module
from rhalc_viz.sim.config import SimConfig
from rhalc_viz.sim.simulation import Simulation
from rhalc_viz.viewer._views import status_table

CONFIG = SimConfig(scenario="online-al", track="ucb", steps=40, seed=2, refit_every=10, refit_delay=6)
UCB_FILE = Path(__file__).resolve().parents[2] / "tracks" / "ucb.toml"


def trajectory(sim: Simulation) -> np.ndarray:
    return np.array([(r.x, r.y, r.theta, r.v, r.a, r.alpha) for r in sim.records])


def until_pending(sim: Simulation, limit: int = 200) -> int:
    """Step until a refit is pending; its due row count."""
    for _ in range(limit):
        sim.step()
        if sim.snapshot().refit_due is not None:
            return sim.snapshot().refit_due
    raise AssertionError(f"no refit pending within {limit} steps")


def test_a_slow_refit_gives_the_same_run_and_takes_over_at_its_row(monkeypatch):
    """The same seed, once with every refit slowed by 0.3 s in its worker: the loop waits at the
    takeover row, and the trajectory is the same to the last bit. Each refit's models take over at
    exactly refit_delay rows after its start, or when the learning phase ends."""
    fast = Simulation(CONFIG)
    fast.run(max_steps=95)
    fit = DynamicsModels.fit
    started, taken = [], []

    def slow_fit(data, **kwargs):
        started.append(len(data))
        time.sleep(0.3)
        return fit(data, **kwargs)

    original_take_over = learning_module.Learner._take_over

    def take_over(self):
        taken.append((self._pending.rows, len(self.data)))
        original_take_over(self)

    monkeypatch.setattr(DynamicsModels, "fit", staticmethod(slow_fit))
    monkeypatch.setattr(learning_module.Learner, "_take_over", take_over)
    slow = Simulation(CONFIG)
    slow.run(max_steps=95)
    np.testing.assert_array_equal(trajectory(fast), trajectory(slow))
    learning_ends = len(slow.learner.data)  # 50 initial rows and 40 learning ones
    assert taken[:-1] == [(rows, rows + CONFIG.refit_delay) for rows in range(60, learning_ends, 10)]
    assert taken[-1] == (learning_ends, learning_ends)  # started on the last learning row: taken at once
    assert [rows for rows, _ in taken] == started[1:]  # started[0]: the first, direct fit


def test_the_taken_over_models_are_the_fit_at_the_start_conditioned_on_the_rows_since():
    """An independent recomputation of one takeover from the data: the fit of the rows up to the
    refit's start (warm-started from the models then), conditioned on the rows since (recalibration
    off, so the variance scales are one)."""
    sim = Simulation(dataclasses.replace(CONFIG, recalibrate=False))
    due = until_pending(sim)
    learner = sim.learner
    start_rows, init = learner._pending.rows, learner.models
    while len(sim.learner.data) < due:
        sim.step()
    data = learner.data
    head = data.subset(np.arange(start_rows))
    tail = data.subset(np.arange(start_rows, due))
    expected = DynamicsModels.fit(head, init=init, seed=CONFIG.seed * 7919 + start_rows, car=sim.car)
    expected = expected.condition_on(tail.xp, tail.dx, tail.dy, tail.dtheta)
    for gp, ref in zip(learner.models, expected):
        np.testing.assert_array_equal(gp.params.to_log(), ref.params.to_log())
        X = np.random.default_rng(0).normal(size=(7, gp.dim))
        np.testing.assert_allclose(gp.mean(X), ref.mean(X), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("change", ["reset", "upload", "track", "learning off"])
def test_a_pending_refit_is_dropped(change):
    """The worker is held busy, so the pending refit waits in its queue: dropping it cancels it."""
    sim = Simulation(CONFIG)
    busy = threading.Event()
    learning_module._refit_worker().submit(busy.wait, 60)
    try:
        until_pending(sim)
        pending = sim.learner._pending
        if change == "reset":
            sim.post("reset")
        elif change == "upload":  # the app resets with the uploaded file as the track
            sim.post("reset", dataclasses.replace(CONFIG, track=str(UCB_FILE)))
        elif change == "track":
            sim.post("reset", dataclasses.replace(CONFIG, track="upenn"))
        else:
            sim.post("learning", False)
        sim.step()
        assert pending.future.cancelled()
        assert sim.snapshot().refit_due is None
    finally:
        busy.set()
    if change == "learning off":
        rows = sim.learner.models.n_data
        for _ in range(CONFIG.refit_every + 2):  # nothing pending takes over later, nothing starts
            sim.step()
            assert sim.learner.models.n_data == rows and sim.snapshot().refit_due is None


def test_the_end_of_learning_takes_a_pending_refit_over():
    sim = Simulation(dataclasses.replace(CONFIG, steps=13))  # the learning phase ends with one pending
    while sim.snapshot().phase != "racing":
        sim.step()
    assert sim.snapshot().refit_due is None
    assert sim.learner.models.n_data == len(sim.learner.data)


def test_the_status_says_a_refit_is_pending():
    sim = Simulation(CONFIG)
    due = until_pending(sim)
    assert f"refit pending: its models at {due}" in status_table(sim.snapshot(), False, None)
    sim.post("learning", False)
    sim.step()
    assert "refit pending" not in status_table(sim.snapshot(), False, None)


def test_refit_delay_is_checked():
    with pytest.raises(ValueError, match=r"refit_delay \(--refit-delay\) must be in \[0, refit_every = 10\]"):
        SimConfig(refit_delay=11)
    with pytest.raises(ValueError, match="--refit-delay"):
        SimConfig(refit_delay=-1)


def test_pruning_with_a_pending_refit_keeps_the_models_on_the_data():
    """Past 110 % of max_data the rows are pruned: the models are conditioned on the rows kept at
    once, and a refit on them starts behind; at every step the models hold exactly the data."""
    sim = Simulation(dataclasses.replace(CONFIG, max_data=40))
    for _ in range(95):
        sim.step()
        if sim.learner.models is not None:
            assert sim.learner.models.n_data == len(sim.learner.data)
    assert sim.learner.pruned_rows > 0


def test_refits_come_at_a_growing_interval_and_try_fresh_starts_only_early(monkeypatch):
    """Refits every max(refit_every, refit_fraction * N) rows; fresh starts besides the warm one
    only while the data are below twice the first fit's rows (`learning.FRESH_UNTIL`), and at the
    end of learning."""
    fit, fits = DynamicsModels.fit, []

    def recording_fit(data, **kwargs):
        fits.append((len(data), kwargs.get("restarts"), kwargs.get("init") is not None))
        return fit(data, **kwargs)

    monkeypatch.setattr(DynamicsModels, "fit", staticmethod(recording_fit))
    config = dataclasses.replace(CONFIG, steps=110, refit_delay=0, refit_fraction=0.25)
    Simulation(config).run(max_steps=config.steps + 50)
    rows = [50]  # the first fit, on the random driver's rows
    while rows[-1] + max(10, -(-rows[-1] // 4)) <= 50 + config.steps:
        rows.append(rows[-1] + max(10, -(-rows[-1] // 4)))
    assert rows == [50, 63, 79, 99, 124, 155]
    end = 50 + config.steps  # the end of learning refits once more, with the fresh starts
    assert [n for n, _, _ in fits] == rows + [end]
    assert [restarts for _, restarts, _ in fits] == [3 if n < 100 else 0 for n in rows] + [3]
    assert [warm for _, _, warm in fits] == [False] + [True] * len(rows)


def test_at_the_data_cap_a_refit_and_a_pruning_do_not_both_refit(monkeypatch):
    """With refit_fraction 0.1 and max_data 100 a refit falls due at 110 rows, the row before the
    pruning (past 110): that pruning keeps the refit's hyperparameters on the rows kept, so refits
    stay refit_fraction * N apart, and at every step the models hold exactly the data."""
    fit, fits = DynamicsModels.fit, []

    def recording_fit(data, **kwargs):
        fits.append(len(data))
        return fit(data, **kwargs)

    monkeypatch.setattr(DynamicsModels, "fit", staticmethod(recording_fit))
    sim = Simulation(dataclasses.replace(CONFIG, steps=130, refit_delay=0, max_data=100))
    pruned_at = []
    for _ in range(50 + 130 - 1):  # to the last learning step (the end of learning refits once more)
        before = sim.learner.pruned_rows
        sim.step()
        if sim.learner.pruned_rows > before:
            pruned_at.append(sim.step_index)
        if sim.learner.models is not None:
            assert sim.learner.models.n_data == len(sim.learner.data)
    assert len(pruned_at) >= 2
    assert fits[:6] == [50, 60, 70, 80, 90, 100]
    assert fits[6:] == [110] * (len(fits) - 6)  # at the cap the data stay at 110 rows when refitted
    assert len(fits) - 6 == len(pruned_at)  # one refit per pruning, not two
