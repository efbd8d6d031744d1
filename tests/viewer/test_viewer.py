"""The web app without a browser: lifecycle, GUI -> simulation commands, and the drawing helpers."""

from __future__ import annotations

import dataclasses
import io
import json
import math
import re
import socket
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest
from waiting import wait_for

from rhalc_viz.sim.config import SimConfig
from rhalc_viz.sim.settings import SETTING
from rhalc_viz.viewer import ViewerApp
from rhalc_viz.viewer import _geometry as geo
from rhalc_viz.viewer._camera import followed_look_at
from rhalc_viz.viewer._gui import round_sig
from rhalc_viz.viewer._views import RateMeter, status_table

# The pilot drives the first 50 steps (each well under a millisecond), so tests that stay in the
# initial phase never wait for the controller.
CHEAP = SimConfig(scenario="online-al", track="ucb", steps=5, endless=True)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def step_once(app: ViewerApp) -> None:
    """Take exactly one step with the loop paused and wait for its snapshot."""
    assert app.loop.paused
    before = app.snapshot()
    app.loop.request_step()
    wait_for(lambda: app.snapshot() is not before, what="one step")  # a new snapshot per step


@pytest.fixture(scope="module")
def app():
    """One paused app for the GUI tests (each test steps it explicitly)."""
    a = ViewerApp(CHEAP, port=0, speed=0).start()
    a.loop.pause()
    time.sleep(0.1)  # let a step under way finish
    yield a
    a.stop()


def test_lifecycle_frees_the_port():
    port = free_port()
    app = ViewerApp(CHEAP, port=port, speed=0).start()
    try:
        assert app.url == f"http://127.0.0.1:{port}"
        wait_for(lambda: app.snapshot().step >= 20, what="20 steps")
        wait_for(lambda: app.frames >= 2, what="two rendered frames")
    finally:
        app.stop()
    assert not app.loop.alive
    assert not app._render_thread.is_alive()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))  # raises if the server still holds the port


def test_an_app_that_waits_for_a_browser_takes_no_step_before_one():
    """(tests/viewer/test_browser_start.py opens the page and sees the first step.)"""
    app = ViewerApp(CHEAP, port=0, speed=0, wait_for_browser=True).start()
    try:
        time.sleep(1.0)
        assert app.snapshot().step == 0 and not app.started.is_set() and not app.loop.alive
    finally:
        app.stop()


def test_the_page_is_up_while_the_controller_compiles(monkeypatch):
    """A first launch compiles the controller's kernels (about 20 s): the server and the scene are up
    at once, the status says so, and the run starts only when the compile is done."""
    import threading

    from rhalc_viz.viewer import _app

    release = threading.Event()
    def slow_compile(notify):
        notify("compiling the controller, first run only (about 20 s)")  # as warm_up does after 1 s
        release.wait(30)

    monkeypatch.setattr(_app, "warm_up", slow_compile)
    app = ViewerApp(CHEAP, port=0, speed=0).start()
    try:
        wait_for(lambda: "compiling the controller" in app.panel.status.content, timeout=10,
                 what="the status saying so")
        assert app.scene.node_names()
        assert app.snapshot().step == 0 and app.compiling and not app.started.is_set()
        release.set()
        wait_for(lambda: app.snapshot().step >= 5, timeout=30, what="5 steps after the compile")
        wait_for(lambda: "compiling" not in app.panel.status.content, timeout=10, what="the status")
    finally:
        release.set()
        app.stop()


def test_stopping_during_the_compile_waits_for_it(monkeypatch):
    """numba's compile cannot be interrupted, and an interpreter that exits in the middle of one hangs:
    `stop` waits for it, and no run starts after it."""
    from rhalc_viz.viewer import _app

    done = []
    monkeypatch.setattr(_app, "warm_up", lambda notify: (time.sleep(1.0), done.append(True)))
    app = ViewerApp(CHEAP, port=0, speed=0).start()
    app.stop()
    assert done == [True] and app.compiled.is_set()
    assert not app.started.is_set() and not app.loop.alive


@pytest.mark.parametrize("args, says", [((), "waiting for a browser"), (("--start-now",), "running")])
def test_the_command_says_whether_it_waits(args, says):
    root = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen([sys.executable, "app.py", "--port", "0", *args], cwd=root, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    try:
        line = proc.stdout.readline()
    finally:
        proc.terminate()
        proc.wait(30)
    assert line.startswith("RHALC viewer at http://127.0.0.1:") and f"({says}" in line, line


def test_real_time_pacing():
    """At speed 5 a step (0.2 s simulated) takes 0.04 s of wall time: ~25 steps in 1 s."""
    app = ViewerApp(CHEAP, port=0, speed=5.0).start()
    try:
        time.sleep(0.3)
        s0, t0 = app.snapshot().step, time.perf_counter()
        time.sleep(1.0)
        rate = (app.snapshot().step - s0) / (time.perf_counter() - t0)
    finally:
        app.stop()
    assert 15 <= rate <= 27, rate


def test_scene_holds_track_and_car(app):
    names = app.scene.node_names()
    for name in ("/track/left", "/track/right", "/track/centre", "/car/body", "/horizon/line",
                 "/uncertainty/ellipses", "/data/points", "/crashes/points", "/constraints/lines"):
        assert name in names
    left = app.scene.border_left.points
    track = app.snapshot().geometry
    assert app.snapshot().track == "ucb"
    assert np.allclose(left[0, 0, :2], track.borders(len(left))[0][0], atol=1e-5)


def test_gamma_from_gui_applies_at_next_step(app):
    before = app.snapshot().settings.gamma
    app.panel.inputs["gamma"].value = 2.5
    assert app.snapshot().settings.gamma == before  # nothing changes between steps
    step_once(app)
    assert app.snapshot().settings.gamma == 2.5
    assert app.sim.controller_config().gamma == 2.5


def test_kappa_from_gui_applies_at_next_step(app):
    app.panel.inputs["kappa"].value = 1.5
    step_once(app)
    assert app.snapshot().settings.kappa == 1.5
    assert app.sim.controller_config().kappa == 1.5
    app.panel.inputs["kappa"].value = 9.0  # beyond the slider: clamped
    step_once(app)
    top = SETTING["kappa"].range[1]
    assert app.snapshot().settings.kappa == top == app.panel.inputs["kappa"].value == 5.0


def test_no_control_shows_gamma_as_anything_but_gamma(app):
    """The panel's only number for gamma is gamma: its presets are gamma values, not slider positions."""
    spec = SETTING["gamma"]
    assert app.panel.presets["gamma"].options == tuple(f"{x:g}" for x in spec.presets)
    app.panel.inputs["gamma"].value = 0.05
    step_once(app)
    assert app.snapshot().settings.gamma == pytest.approx(0.05) == app.panel.inputs["gamma"].value


def test_a_clamped_value_says_that_it_was_clamped(app):
    app.panel.inputs["gamma"].value = -5.0
    assert app.panel.inputs["gamma"].value == 0.0
    assert app.panel.setting_note.content == "gamma: -5 is outside 0..100; set to 0."
    step_once(app)
    assert app.snapshot().settings.gamma == 0.0
    app.panel.inputs["gamma"].value = 3.0  # a value in range clears the note
    assert app.panel.setting_note.content == ""
    step_once(app)


def test_gui_values_are_clamped(app):
    app.panel.inputs["gamma"].value = -3.0
    app.panel.inputs["v_ref"].value = 7.0
    app.panel.inputs["horizon"].value = 99
    step_once(app)
    snap = app.snapshot()
    ends = (SETTING["gamma"].range[0], SETTING["v_ref"].range[1], SETTING["horizon"].range[1])
    assert (snap.settings.gamma, snap.settings.v_ref, snap.settings.horizon) == ends == (0.0, 2.0, 30)
    assert tuple(app.panel.inputs[name].value for name in ("gamma", "v_ref", "horizon")) == ends
    app.panel.inputs["v_ref"].value = 1.0
    app.panel.inputs["horizon"].value = 5
    step_once(app)


def test_learning_off_stops_the_data(app):
    assert app.snapshot().phase == "initial"
    step_once(app)
    grew = app.snapshot().n_data
    step_once(app)
    assert app.snapshot().n_data == grew + 1  # learning: one row per step
    app.panel.inputs["learning"].value = False
    step_once(app)
    n = app.snapshot().n_data
    for _ in range(5):
        step_once(app)
    assert app.snapshot().n_data == n
    assert not app.snapshot().settings.learning
    app.panel.inputs["learning"].value = True
    step_once(app)


def test_callback_error_is_counted_and_the_loop_goes_on(app):
    """race needs a model; choosing it with < 3 data rows fails in the callback, not in the loop.

    The callback counts the error with a `fault` command: the next step's snapshot shows it."""
    app.post("reset", CHEAP)
    step_once(app)
    errors = app.snapshot().faults["callback_errors"]
    app.panel.scenario.value = "race"
    assert app.panel.scenario.value == "online-al"  # reverted
    step_once(app)
    assert app.snapshot().faults["callback_errors"] == errors + 1
    assert app.snapshot().metrics().faults["callback_errors"] == errors + 1
    assert app.loop.alive


def test_track_change_rebuilds_the_track(app):
    app.panel.track.value = "upenn"
    step_once(app)
    assert app.snapshot().track == "upenn"
    wait_for(lambda: app.scene.track_key == "upenn", what="the upenn track drawn")
    left = app.scene.border_left.points
    assert np.allclose(left[0, 0, :2], app.snapshot().geometry.borders(len(left))[0][0], atol=1e-4)
    app.panel.track.value = "ucb"
    step_once(app)
    wait_for(lambda: app.scene.track_key == "ucb", what="the ucb track drawn")


def test_trail_restarts_after_a_reset(app):
    for _ in range(3):
        step_once(app)
    app.post("reset", CHEAP)
    for _ in range(6):
        step_once(app)
    records = app.snapshot().records
    assert len(records) == 6
    wait_for(lambda: app.scene._trail_seen == 6, what="the trail to catch up")
    trail = app.scene._trail
    assert len(trail) == 1 and trail[0].points.shape == (5, 2, 3)  # 6 positions, 5 segments
    assert np.allclose(trail[0].points[-1, 1, :2], [records[-1].x, records[-1].y], atol=1e-6)


def test_a_reset_clears_the_old_horizon(app):
    """A new run's first steps have no plan (the pilot drives): the old run's horizon is not left drawn."""
    dataset = Path(__file__).resolve().parents[2] / "examples" / "online-al-seed0" / "dataset.npz"
    app.post("reset", SimConfig(scenario="race", track="ucb", dataset=dataset))
    step_once(app)  # the reset
    step_once(app)  # the race's first step, planned
    assert app.snapshot().plan is not None
    wait_for(lambda: app.scene.horizon_line.visible and app.scene.sigma.visible, what="the race's horizon drawn")
    app.post("reset", CHEAP)
    step_once(app)
    step_once(app)
    assert app.snapshot().plan is None
    wait_for(lambda: not (app.scene.horizon_line.visible or app.scene.sigma.visible or app.scene.reference.visible),
             what="the old horizon to go")


def test_downloads(app):
    step_once(app)
    sent = {}
    client = types.SimpleNamespace(send_file_download=lambda name, content, **kw: sent.update({name: content}))
    event = types.SimpleNamespace(client=client, target=None)
    app.panel._on_download_data(event)
    app.panel._on_download_metrics(event)
    data = np.load(io.BytesIO(sent["dataset.npz"]))
    assert data["xp"].shape == (app.snapshot().n_data, 4)
    metrics = json.loads(sent["metrics.json"])
    assert metrics["scenario"] == "online-al"
    assert metrics["n_data"] == app.snapshot().n_data and set(metrics["model_quality"]) <= {"gp_x", "gp_y", "gp_theta"}


def test_a_change_waits_for_its_command_id(app):
    """The panel holds an input's value until the snapshot says its command was applied."""
    step_once(app)
    app.panel.inputs["kappa"].value = 2.0
    posted = app.panel._pending["kappa"]
    assert app.snapshot().applied < posted
    step_once(app)
    assert app.snapshot().applied >= posted and app.snapshot().settings.kappa == 2.0
    wait_for(lambda: "kappa" not in app.panel._pending, what="the panel to see the kappa applied")


def test_the_viewer_reaches_the_simulation_only_by_snapshot_and_post():
    """No viewer module reads or writes the simulation's attributes (SimLoop's controls are the loop's)."""
    viewer = Path(__file__).resolve().parents[2] / "rhalc_viz" / "viewer"
    used = set()
    for path in viewer.glob("*.py"):
        code = "\n".join(line for line in path.read_text().splitlines()
                         if not line.lstrip().startswith(("from ", "import ")))
        used |= set(re.findall(r"\bsim\.(\w+)", code))
    assert used <= {"snapshot", "post"}, used


# ---------------------------------------------------------------------------- drawing helpers


def test_round_sig():
    assert round_sig(0.012345) == 0.0123 and round_sig(0.0) == 0.0 and round_sig(123456, 2) == 120000


def test_the_speed_readout_is_the_rate_over_its_window():
    """Steps come in bursts (a refit holds the loop 1.5 s, then it catches up): the readout stays
    within 15 % of the 5 steps/s kept, where a 2 s window read 0 to 8."""
    meter, readings, steps = RateMeter(window=10.0), [], 0
    for tick in range(160):  # 40 s of readings every 0.25 s
        t = 0.25 * tick
        if t % 4.0 >= 1.5:  # 2.5 s of 8 steps/s after each 1.5 s hold: 5 steps/s on average
            steps += 2
        rate = meter.add(t, steps)
        if t >= 10.0:
            readings.append(rate)
    assert min(readings) >= 4.25 and max(readings) <= 5.75, (min(readings), max(readings))
    meter.restart()
    assert meter.add(50.0, steps) is None  # a fresh window says nothing until it spans 2 s


def test_the_status_names_a_track_file_by_its_name_and_counts_laps(app, tmp_path):
    snap = app.snapshot()
    upload = tmp_path / "upload-x1y2" / "oval.toml"
    text = status_table(dataclasses.replace(snap, track=str(upload), lap=5), False, None)
    assert "on oval.toml, 5 laps done" in text and str(tmp_path) not in text
    assert app.panel.track_shown(str(upload)) == "oval.toml"
    assert app.panel.track_shown(str(tmp_path / "other" / "oval.toml")) == "oval.toml (2)"
    assert app.panel.track_shown(str(upload)) == "oval.toml"
    assert {"oval.toml", "oval.toml (2)"} <= set(app.panel.track.options)


def test_the_track_box_follows_the_phase_track(app, monkeypatch):
    """During a test lap on upenn the Track box says upenn, though the run's --track is ucb."""
    snap = app.snapshot()
    assert snap.config.track == "ucb"
    test_lap = dataclasses.replace(snap, track="upenn")
    monkeypatch.setattr(app, "snapshot", lambda: test_lap)  # what the render thread syncs the panel to
    wait_for(lambda: app.panel.track.value == "upenn", what="the Track box to show the phase's track")
    monkeypatch.undo()
    wait_for(lambda: app.panel.track.value == "ucb", what="the Track box back on ucb")


def test_ellipses_have_the_semi_axes():
    seg = geo.ellipse_segments(np.array([[1.0, 2.0]]), np.array([[0.3, 0.1]]), z=0.5, n=64)
    p = seg[:, 0, :]
    assert np.allclose(((p[:, 0] - 1) / 0.3) ** 2 + ((p[:, 1] - 2) / 0.1) ** 2, 1.0)
    assert np.allclose(seg[:, :, 2], 0.5)
    assert np.allclose(seg[:-1, 1], seg[1:, 0])  # a closed chain


def test_half_plane_segments_lie_on_their_lines(rng):
    p = rng.normal(size=(4, 2))
    n = rng.normal(size=(4, 2))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    lower, upper = np.einsum("kc,kc->k", n, p) - 0.3, np.einsum("kc,kc->k", n, p) + 0.2
    seg = geo.half_plane_segments(p, n, lower, upper, half_length=0.25)
    bounds = np.concatenate([lower, upper])
    normals = np.concatenate([n, n])
    for end in (0, 1):
        assert np.allclose(np.einsum("kc,kc->k", normals, seg[:, end, :2]), bounds)
    assert np.allclose(np.linalg.norm(seg[:, 1, :2] - seg[:, 0, :2], axis=1), 0.5)


def test_position_std_adds_variances():
    sd = geo.position_std(np.array([[3.0, 1.0, 9.0], [4.0, 1.0, 9.0]]))
    assert np.allclose(sd, [[3.0, 1.0], [5.0, math.sqrt(2)]])


def test_yaw_quaternion_turns_x_onto_the_heading():
    w, x, y, z = geo.yaw_wxyz(0.7)
    # R e_x for a unit quaternion (w, 0, 0, z): (w^2 - z^2, 2 w z).
    assert np.allclose([w * w - z * z, 2 * w * z], [math.cos(0.7), math.sin(0.7)])
    assert x == y == 0


def test_camera_looks_down_at_the_track():
    pts = np.array([[-4.0, -1.0], [12.0, 9.0]])
    position, look_at = geo.bounds_camera(pts, panel_fraction=0.0)
    assert np.allclose(look_at, [4.0, 4.0, 0.0])
    assert position[2] > 0 and position[1] < look_at[1]


@pytest.mark.parametrize("aspect, panel", [(1.6, 0.3125), (1.0, 0.5), (2.2, 0.0)])
def test_a_followed_car_stays_where_the_first_aim_put_it(aspect, panel):
    """Following keeps the car where `bounds_camera` centres the box around it: the middle of the
    canvas left of the panel (two implementations of one placement)."""
    car = np.array([3.0, -2.0])
    fov = math.radians(75.0)
    position, look_at = geo.bounds_camera(car + np.array([[-2.0, -2.0], [2.0, 2.0]]), fov=fov, aspect=aspect,
                                          panel_fraction=panel)
    assert np.allclose(followed_look_at(car, position - look_at, fov, aspect, panel), look_at)
    moved = followed_look_at(car + [1.0, 0.5], position - look_at, fov, aspect, panel)
    assert np.allclose(moved - look_at, [1.0, 0.5, 0.0])


def test_a_non_loopback_host_warns(capsys):
    app = ViewerApp(SimConfig(scenario="online-noal", track="ucb"), host="0.0.0.0", port=0, speed=1.0)
    app.start()
    try:
        assert "warning: serving on 0.0.0.0" in capsys.readouterr().err
    finally:
        app.stop()
    quiet = ViewerApp(SimConfig(scenario="online-noal", track="ucb"), port=0).start()
    quiet.stop()
    assert "warning" not in capsys.readouterr().err


def test_max_iterations_from_gui_caps_the_scp(app):
    app.panel.inputs["max_iterations"].value = 2
    step_once(app)
    assert app.snapshot().settings.max_iterations == 2 == app.sim.controller_config().max_iterations
    app.panel.inputs["max_iterations"].value = 0  # until converged
    step_once(app)
    assert app.snapshot().settings.max_iterations is None and app.sim.controller_config().max_iterations is None


def test_an_uploaded_track_is_read_as_the_cli_reads_it(tmp_path, capsys):
    """The panel's error is the CLI's line for the same file, naming the file as uploaded."""
    from rhalc_viz.cli import main
    from rhalc_viz.track import TrackFileError
    from rhalc_viz.viewer._gui import save_uploaded_track

    bad = tmp_path / "bad.csv"
    bad.write_text("x_m,y_m\n1,2\n")
    with pytest.raises(SystemExit):
        main(["run", "--track", str(bad), "--out", str(tmp_path / "out")])
    cli = capsys.readouterr().err.strip().removeprefix("rhalc-viz: error: ")
    uploads = tmp_path / "uploads"
    uploads.mkdir()
    with pytest.raises(TrackFileError) as err:
        save_uploaded_track("bad.csv", bad.read_bytes(), uploads)
    assert str(err.value) == cli.replace(str(bad), "bad.csv")
    assert list(uploads.iterdir()) == []  # nothing left behind
    with pytest.raises(ValueError, match=r"^\.\./notes\.txt: unknown track file suffix"):  # the name as sent
        save_uploaded_track("../notes.txt", b"hello", uploads)
    ucb = Path(__file__).resolve().parents[2] / "tracks" / "ucb.toml"
    path = save_uploaded_track("../my ucb.toml", ucb.read_bytes(), uploads)
    assert path.parent.parent == uploads and path.name == "my_ucb.toml"


def test_the_model_picture_is_a_full_draw_of_its_figure():
    """Each picture restores the drawn background and draws only what changes over it (`Picture`):
    the pixels are those of drawing the whole figure, and nothing of an earlier picture (another
    model, fewer points, no model yet) is left in them."""
    from rhalc_viz.models.dynamics import DynamicsModels, random_dataset
    from rhalc_viz.viewer._heatmap import Picture

    rng = np.random.default_rng(3)
    small, large = (DynamicsModels.fit(random_dataset(rng, n, noise_std=0.01), restarts=0) for n in (40, 90))
    pic = Picture()
    pic.draw(None, np.zeros((0, 2)), np.zeros(0, dtype=bool))
    first = pic.draw(small.gp_theta, small.gp_theta.X, np.arange(40) >= 20)
    pic.draw(large.gp_theta, large.gp_theta.X, np.arange(90) >= 30)
    again = pic.draw(small.gp_theta, small.gp_theta.X, np.arange(40) >= 20)
    for artist in pic.animated:
        artist.set_animated(False)
    pic.canvas.draw()
    full = np.asarray(pic.canvas.buffer_rgba())[:, :, :3]
    assert np.array_equal(again, full)
    assert np.array_equal(first, again)
    assert len({tuple(c) for c in full.reshape(-1, 3)}) > 100  # the std image, not a blank picture
