"""Replays: what `run` records, the replay app in headless Chromium, comparison, export, track upload.

The browser tests are skipped when the browser is missing, except under CI=true (test_browser.py).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import math
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_browser import ARTIFACTS, CHEAP, need_browser
from waiting import wait_for

from rhalc_viz.cli import main
from rhalc_viz.experiments.run import run_scenario
from rhalc_viz.files import write_json
from rhalc_viz.sim import SimConfig, Simulation
from rhalc_viz.sim.replay import REPLAY_FILE, Replay, ReplayRecorder
from rhalc_viz.viewer import ReplayApp, ViewerApp, export_replay
from rhalc_viz.viewer._browser import CHROMIUM, CHROMIUM_ARGS, close_notifications

CRASHING = ["--steps", "5", "--kappa", "0", "--v-ref", "2"]
"""Five learning steps, no margins, twice the speed: the models are poor and the car leaves the track."""


def _run(folder: Path, *options: str) -> Path:
    main(["run", "--out", str(folder), *CRASHING, *options])
    return folder


@pytest.fixture(scope="session")
def crash_run(tmp_path_factory) -> Path:
    """A short online-al run made by the CLI, with at least one crash."""
    folder = _run(tmp_path_factory.mktemp("runs") / "crash")
    crashed = [row for row in _trajectory(folder) if row["crashed"] == "True"]
    assert crashed, "the crashing run did not crash; make CRASHING harsher"
    return folder


@pytest.fixture(scope="session")
def second_run(tmp_path_factory) -> Path:
    """The same run with another seed (same tracks)."""
    return _run(tmp_path_factory.mktemp("runs") / "seed1", "--seed", "1")


def _trajectory(folder: Path) -> list[dict]:
    with open(folder / "trajectory.csv", newline="") as f:
        return list(csv.DictReader(f))


def _record(folder: Path, config: SimConfig, steps: int) -> list:
    """Run `steps` steps of `config` in-process, recording; write replay.npz and metrics.json."""
    sim = Simulation(config)
    recorder = ReplayRecorder(sim.snapshot())
    snaps = []
    for _ in range(steps):
        snaps.append(sim.step())
        recorder.add(snaps[-1])
    folder.mkdir(parents=True, exist_ok=True)
    recorder.save(folder / REPLAY_FILE)
    write_json(folder / "metrics.json", sim.metrics().to_dict())
    return snaps


# ---------------------------------------------------------------------------- recording (no browser)


def test_frames_are_the_live_snapshots_pruning_included(tmp_path, rng):
    """Every replayed frame has the live snapshot's car, plan, data (through pruning) and models."""
    config = SimConfig(scenario="online-al", track="ucb", steps=8, max_data=40)
    snaps = _record(tmp_path, config, 64)
    replay = Replay.load(tmp_path)
    assert replay.n == len(snaps)
    assert int(replay.a["epoch_sizes"].size) >= 2  # the data were pruned at least once
    probe = rng.normal(size=(6, 4))
    for i, snap in enumerate(snaps):
        frame = replay.frame(i)
        assert (frame.step, frame.phase, frame.track, frame.lap) == (snap.step, snap.phase, snap.track, snap.lap)
        assert np.allclose(frame.state, snap.state, atol=1e-5)
        mine, live = frame.records[-1], snap.records[-1]
        floats = ("time", "x", "y", "theta", "v", "a", "alpha", "s", "lateral", "scp_ms", "entropy", "model_rmse")
        # field by field: Python 3.13 compares dataclasses by their fields, where NaN != NaN
        exact = [f.name for f in dataclasses.fields(mine) if f.name not in floats]
        assert [getattr(mine, k) for k in exact] == [getattr(live, k) for k in exact]
        assert np.allclose([getattr(mine, k) for k in floats], [getattr(live, k) for k in floats],
                           rtol=1e-6, atol=1e-6, equal_nan=True)
        assert frame.n_data == snap.n_data and np.array_equal(frame.data.xp, snap.data.xp)
        assert np.array_equal(frame.data.collected, snap.data.collected)
        assert np.allclose(frame.data_xy, snap.data_xy, equal_nan=True)
        assert (frame.message, frame.faults, frame.settings) == \
            (snap.message, snap.faults, snap.settings)
        assert (frame.plan is None) == (snap.plan is None)
        if snap.plan is not None:
            p, q = frame.plan, snap.plan
            assert np.allclose(p.states, q.states, atol=1e-4) and np.allclose(p.inputs, q.inputs, atol=1e-5)
            assert p.status == q.status and p.iterations == q.iterations
            for name in ("position_cov", "reference", "tightening"):
                a, b = getattr(p, name), getattr(q, name)
                assert (a is None) == (b is None) and (a is None or np.allclose(a, b, atol=1e-4)), name
            assert np.allclose(p.half_planes.upper, q.half_planes.upper, atol=1e-4)
        assert (frame.models is None) == (snap.models is None)
        if snap.models is not None:
            for mine, live in zip(frame.models, snap.models):
                x = probe[:, : mine.dim]
                assert np.allclose(mine.mean(x), live.mean(x), rtol=1e-4, atol=1e-7)
                assert np.allclose(mine.var(x), live.var(x), rtol=1e-3, atol=1e-9)
    assert replay.frame(5).models is replay.frame(5).models  # cached


def test_a_replay_of_the_first_format_still_loads():
    """tests/data/replay_v1: a learning-only run (4 learning steps, v_ref 0.8) written by the
    format-1 recorder, with the trajectory.csv of the same run: its frames hold what the run wrote."""
    folder = Path(__file__).resolve().parents[1] / "data" / "replay_v1"
    replay = Replay.load(folder)
    rows = _trajectory(folder)
    assert replay.n == len(rows) == 54 and replay.tracks == ("upenn",) and replay.config.v_ref == 0.8
    for i, row in enumerate(rows):
        frame = replay.frame(i)
        record = frame.records[-1]
        assert record.step == frame.step == int(row["step"]) == i + 1
        for name in ("x", "y", "theta", "v", "s", "lateral"):
            assert math.isclose(getattr(record, name), float(row[name]), rel_tol=1e-5, abs_tol=1e-6), (i, name)
        assert np.allclose(frame.state, [float(row[k]) for k in ("x", "y", "theta", "v")], rtol=1e-5, atol=1e-6)
        assert (record.phase, record.track, record.status) == (row["phase"], row["track"], row["status"])
        assert (frame.plan is not None) == (row["status"] != "")
        assert frame.settings.v_ref == pytest.approx(0.8) and frame.settings.max_iterations is None
        assert frame.settings.learning and frame.settings.gamma == (10.0 if frame.phase == "learning" else 0.0)
    last = replay.frame(replay.n - 1)
    assert last.plan.states.shape == (6, 4) and last.plan.half_planes.normal.shape == (5, 2)
    assert last.n_data == len(last.data) == 54 and last.models is not None


def test_recording_leaves_the_run_unchanged_and_no_record_writes_none(crash_run, tmp_path):
    replay = Replay.load(crash_run)
    config = replay.config
    metrics = run_scenario(config, tmp_path, record=False)
    assert not (tmp_path / REPLAY_FILE).exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dataset.npz", "metrics.json", "trajectory.csv",
                                                           "trajectory.png"]
    assert [r["x"] for r in _trajectory(tmp_path)] == [r["x"] for r in _trajectory(crash_run)]
    assert metrics.n_data == replay.metrics.n_data
    assert len(_trajectory(crash_run)) == replay.n


def test_events_are_the_recorded_steps(crash_run):
    replay = Replay.load(crash_run)
    rows = _trajectory(crash_run)
    crashes = [int(r["step"]) - 1 for r in rows if r["crashed"] == "True"]
    assert list(replay.events("crash")) == crashes
    phases = [i for i in range(1, len(rows)) if replay.frame(i).phase != replay.frame(i - 1).phase]
    assert set(phases) <= set(replay.events("phase"))
    assert replay.next_event(crashes[0], "crash") == (crashes[1] if len(crashes) > 1 else None)


@pytest.mark.parametrize("damage", ["no folder", "no replay", "corrupt replay", "no metrics", "truncated"])
def test_a_missing_or_corrupt_run_folder_is_one_line_naming_the_file(crash_run, tmp_path, capsys, damage):
    folder = tmp_path / "run"
    if damage != "no folder":
        folder.mkdir()
        for name in ("metrics.json", REPLAY_FILE):
            (folder / name).write_bytes((crash_run / name).read_bytes())
    expect = folder
    if damage == "no replay":
        (folder / REPLAY_FILE).unlink()
        expect = folder / REPLAY_FILE
    elif damage == "corrupt replay":
        (folder / REPLAY_FILE).write_bytes(b"not a zip file")
        expect = folder / REPLAY_FILE
    elif damage == "truncated":
        data = (crash_run / REPLAY_FILE).read_bytes()
        (folder / REPLAY_FILE).write_bytes(data[: len(data) // 2])
        expect = folder / REPLAY_FILE
    elif damage == "no metrics":
        (folder / "metrics.json").unlink()
        expect = folder / "metrics.json"
    with pytest.raises(SystemExit) as exit_:
        main(["replay", str(folder), "--port", "1"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"rhalc-viz: error: {expect}"), err
    assert "python app.py run --out" in err[0]


def test_compare_refuses_runs_on_different_tracks(tmp_path, capsys):
    _record(tmp_path / "ucb", SimConfig(scenario="online-al", track="ucb"), 3)
    _record(tmp_path / "upenn", SimConfig(scenario="online-al", track="upenn"), 3)
    with pytest.raises(SystemExit) as exit_:
        main(["replay", str(tmp_path / "ucb"), str(tmp_path / "upenn"), "--export", str(tmp_path / "out")])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "ran on ucb but" in err and "upenn" in err and "same tracks" in err and "\n" not in err
    assert not (tmp_path / "out").exists()


def test_the_replay_app_plays_at_its_speed_steps_back_and_jumps(tmp_path):
    """At speed 5 a step (0.2 s simulated) takes 0.04 s: ~25 steps in 1 s; a step back redraws the trail."""
    _record(tmp_path, SimConfig(scenario="online-al", track="ucb", steps=5), 60)
    replay = Replay.load(tmp_path)
    app = ReplayApp([replay], port=0, speed=5.0).start()
    try:
        wait_for(lambda: app.drawn == 0, what="the first step drawn")
        app.playing = True
        time.sleep(1.0)
        app.playing = False
        time.sleep(0.2)
        assert 12 <= app.cursor <= 30, app.cursor
        at, generation = app.cursor, app.generation
        wait_for(lambda: app.drawn == at, what="the last step played")
        assert app.step_by(-1) == at - 1 and app.generation == generation + 1
        wait_for(lambda: app.drawn == at - 1, what="one step back")
        trail = app.scenes[0]._trail[-1].points
        assert np.allclose(trail[-1, 1, :2], [replay.records[at - 1].x, replay.records[at - 1].y], atol=1e-5)
        phase = app.jump("phase")  # pilot -> learning after the 50 initial steps
        assert phase == int(replay.events("phase")[0]) if at < 49 else phase is None or phase > at
        assert app.jump("lap") is None and app.seek(10**6) == replay.n - 1
    finally:
        app.stop()


# ---------------------------------------------------------------------------- in the browser


@pytest.fixture(scope="module")
def browser():
    """One headless Debian Chromium for the module's pages."""
    need_browser()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        chromium = pw.chromium.launch(executable_path=str(CHROMIUM), args=list(CHROMIUM_ARGS))
        yield chromium
        chromium.close()


@contextlib.contextmanager
def _page(browser, url: str, ready: str = "slider", width: int = 1400, height: int = 900):
    """A page of `browser` at `url`, once its canvas (and with ready="slider" the replay's slider) shows."""
    page = browser.new_page(viewport={"width": width, "height": height})
    try:
        page.console = []
        page.on("pageerror", lambda e: page.console.append(f"pageerror: {e}"))
        page.goto(url, timeout=60_000)
        if ready == "slider":
            page.get_by_role("slider").first.wait_for(timeout=60_000)
        page.locator("canvas").first.wait_for(timeout=60_000)
        yield page
    finally:
        page.close()


@pytest.fixture(scope="module")
def replay_app(crash_run, browser):
    t0 = time.perf_counter()
    app = ReplayApp([Replay.load(crash_run)], port=0).start()
    print(f"replay of {app.n} steps open in {time.perf_counter() - t0:.2f} s")
    yield app
    app.stop()


@pytest.fixture(scope="module")
def replay_page(replay_app, browser):
    with _page(browser, replay_app.url) as page:
        yield page


def _car_xy(scene) -> np.ndarray:
    return np.asarray(scene.car.position)[:2]


@pytest.mark.browser
def test_replay_loads_a_run(replay_app, replay_page, crash_run):
    names = replay_app.scenes[0].node_names()
    assert {"/track/left", "/car/body", "/trail", "/horizon/line"} <= set(names)
    assert replay_app.n == len(_trajectory(crash_run))
    slider = replay_page.get_by_role("slider").first
    assert slider.get_attribute("aria-valuemax") == str(replay_app.n)
    assert not [m for m in replay_page.console if m.startswith("pageerror")], replay_page.console


@pytest.mark.browser
def test_the_slider_moves_the_car_to_the_recorded_pose(replay_app, replay_page, crash_run):
    rows = _trajectory(crash_run)
    thumb = replay_page.get_by_role("slider").first
    thumb.focus()
    thumb.press("Home")
    wait_for(lambda: replay_app.drawn == 0, what="step 1 drawn")
    target = next(i for i in range(30, len(rows)) if rows[i]["crashed"] == "False")
    t0 = time.perf_counter()
    for _ in range(target):
        thumb.press("ArrowRight")
    wait_for(lambda: replay_app.drawn == target, what=f"step {target + 1} drawn")
    per_move = (time.perf_counter() - t0) / target
    print(f"{per_move * 1e3:.1f} ms per slider move (key press to the scene drawn)")
    row = rows[target]
    assert int(row["step"]) == target + 1
    assert np.allclose(_car_xy(replay_app.scenes[0]), [float(row["x"]), float(row["y"])], atol=2e-4)
    w, _, _, z = replay_app.scenes[0].car.wxyz
    assert abs(math.remainder(2 * math.atan2(z, w) - float(row["theta"]), 2 * math.pi)) < 2e-4
    assert thumb.get_attribute("aria-valuenow") == str(target + 1)
    thumb.press("ArrowLeft")  # back: the trail starts again and still ends at the car
    wait_for(lambda: replay_app.drawn == target - 1, what="one step back")
    trail = replay_app.scenes[0]._trail[-1].points
    assert np.allclose(trail[-1, 1, :2], [float(rows[target - 1]["x"]), float(rows[target - 1]["y"])], atol=2e-4)


@pytest.mark.browser
def test_next_crash_lands_on_the_recorded_crash_step(replay_app, replay_page, crash_run):
    rows = _trajectory(crash_run)
    crash = next(i for i, r in enumerate(rows) if r["crashed"] == "True")
    replay_app.seek(0)
    wait_for(lambda: replay_app.drawn == 0, what="the start")
    replay_page.get_by_role("button", name="crash", exact=True).click()
    wait_for(lambda: replay_app.drawn == crash, what="the crash step")
    assert rows[crash]["crashed"] == "True" and replay_app.cursor == crash
    slider = replay_page.get_by_role("slider").first
    wait_for(lambda: slider.get_attribute("aria-valuenow") == str(crash + 1), what="the slider at the crash")
    status = replay_page.get_by_text(f"{crash + 1} (t = ").first
    assert status.is_visible()
    ARTIFACTS.mkdir(exist_ok=True)
    close_notifications(replay_page)
    replay_page.mouse.move(5, 5)
    time.sleep(0.8)
    replay_page.screenshot(path=str(ARTIFACTS / "replay.png"))


@pytest.mark.browser
def test_compare_shows_two_cars(crash_run, second_run, browser):
    a, b = Replay.load(crash_run), Replay.load(second_run)
    app = ReplayApp([a, b], port=0).start()
    try:
        with _page(browser, app.url) as page:
            first, second = (set(scene.node_names()) for scene in app.scenes)
            assert "/car/body" in first and {"/b/car/body", "/b/track/left", "/b/trail"} <= second
            i = min(a.n, b.n) - 5
            app.seek(i)
            wait_for(lambda: app.drawn == i, what="both runs drawn")
            for scene, replay in zip(app.scenes, (a, b)):
                assert np.allclose(_car_xy(scene), replay.frame(i).state[:2], atol=1e-6)
            assert not np.allclose(_car_xy(app.scenes[0]), _car_xy(app.scenes[1]))
            assert page.get_by_text(second_run.name).first.is_visible()
            page.get_by_role("tab", name="Metrics").click()
            assert page.get_by_text("RMSE gp_x").first.is_visible()
            close_notifications(page)
            page.mouse.move(5, 5)
            time.sleep(0.8)
            page.screenshot(path=str(ARTIFACTS / "replay_compare.png"))
    finally:
        app.stop()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.browser
def test_the_export_plays_from_a_static_server(crash_run, tmp_path, browser):
    out = export_replay([Replay.load(crash_run)], tmp_path / "share")
    assert {"index.html", "README.md", "recording.viser", "client"} <= {p.name for p in out.iterdir()}
    assert "python -m http.server" in (out / "README.md").read_text()
    port = _free_port()
    server = subprocess.Popen([sys.executable, "-m", "http.server", str(port), "--bind", "127.0.0.1"], cwd=out,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for(lambda: _accepts(port), what="the static server")
        with _page(browser, f"http://127.0.0.1:{port}/", ready="canvas") as page:
            page.get_by_role("button", name="Show scene tree").click()
            for node in ("/track", "/car", "/trail"):  # the player's scene tree lists the recorded nodes
                page.get_by_text(node, exact=True).first.wait_for(timeout=30_000)
            close_notifications(page)
            ARTIFACTS.mkdir(exist_ok=True)
            shots = []
            for k in range(2):  # 1.5 s apart: the car drives on
                time.sleep(1.5)
                shots.append(ARTIFACTS / f"replay_export_{k}.png")
                page.screenshot(path=str(shots[-1]))
            first, second = (_png_pixels(p) for p in shots)
            dark = np.all(first < 70, axis=-1).mean()  # the track's borders are near black
            assert dark > 0.002, dark
            moved = np.any(np.abs(first.astype(int) - second.astype(int)) > 40, axis=-1).mean()
            assert 0 < moved < 0.2, moved  # a small part of the picture changes: the car and its plan
            assert not [m for m in page.console if m.startswith("pageerror")], page.console
    finally:
        server.terminate()
        server.wait(10)


def _accepts(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def _png_pixels(path: Path) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB"))


@pytest.mark.browser
def test_uploading_a_malformed_track_shows_the_error_and_the_app_goes_on(tmp_path, browser):
    bad = tmp_path / "bad.csv"
    bad.write_text("x_m,y_m\n1,2\n")
    good = tmp_path / "my-ucb.toml"
    good.write_text((Path(__file__).resolve().parents[2] / "tracks" / "ucb.toml").read_text())
    app = ViewerApp(CHEAP, port=0, speed=0).start()
    app.loop.pause()
    try:
        with _page(browser, app.url, ready="canvas") as page:
            page.get_by_label("gamma", exact=True).wait_for(timeout=60_000)
            upload = page.locator("input[type=file]").first
            upload.set_input_files(str(bad))
            line = page.get_by_text("bad.csv:1: 2 columns").first
            line.wait_for(timeout=30_000)
            assert "expected 4 columns" in line.inner_text()
            ARTIFACTS.mkdir(exist_ok=True)
            close_notifications(page)
            page.screenshot(path=str(ARTIFACTS / "upload_error.png"))
            assert app.loop.alive and app.render_errors == 0
            step = app.snapshot().step
            app.loop.request_step()
            wait_for(lambda: app.snapshot().step == step + 1, what="a step after the bad upload")
            upload.set_input_files(str(good))
            wait_for(lambda: str(app.snapshot().track).endswith("my-ucb.toml"), what="the uploaded track")
            assert app.panel.track.value.endswith("my-ucb.toml")
            page.get_by_text("Loaded my-ucb.toml").first.wait_for(timeout=30_000)
    finally:
        app.stop()
