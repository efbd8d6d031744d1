"""The web app in a real headless Chromium (Debian's /usr/bin/chromium, driven by Playwright).

Skipped when the browser is missing, except under CI=true, where a missing browser fails.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest
from waiting import wait_for

from rhalc_viz.sim.config import SimConfig
from rhalc_viz.viewer import ViewerApp
from rhalc_viz.viewer import _geometry as geo
from rhalc_viz.viewer._browser import CHROMIUM, close_notifications, open_page
from rhalc_viz.viewer._camera import FOLLOW_BOX, PANEL_PX

pytestmark = pytest.mark.browser

ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts"
CHEAP = SimConfig(scenario="online-al", track="ucb", steps=5, endless=True)
"""50 pilot steps (well under a millisecond each) come first: the tests never wait for the controller."""


def need_browser() -> None:
    problem = None
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        problem = "the playwright package is not installed (pip install playwright; no browser download needed)"
    if problem is None and not CHROMIUM.exists():
        problem = f"{CHROMIUM} is missing (apt-get install chromium)"
    if problem is None:
        return
    if os.environ.get("CI") == "true":
        pytest.fail(f"CI=true but the browser tests cannot run: {problem}")
    pytest.skip(problem)


@pytest.fixture(scope="module")
def app():
    need_browser()
    a = ViewerApp(CHEAP, port=0, speed=1.0).start()
    a.loop.pause()  # stay in the pilot's initial phase (learning on) until a test plays
    yield a
    a.stop()


@pytest.fixture(scope="module")
def page(app):
    with open_page(app.url, width=1000, height=700) as p:
        yield p


def click_run(page, label: str) -> None:
    page.get_by_role("button", name=label, exact=True).click()


def test_page_loads_with_the_controls(app, page):
    assert page.first_frame_s < 30
    assert page.get_by_label("gamma", exact=True).is_visible()
    assert page.get_by_label("learning", exact=True).is_visible()
    assert page.locator("canvas").count() >= 1
    assert not [m for m in page.console if m.startswith("pageerror")], page.console


def test_pause_and_step_buttons(app, page):
    click_run(page, "Play")
    wait_for(lambda: not app.loop.paused, what="the Play click")
    click_run(page, "Pause")
    wait_for(lambda: app.loop.paused, what="the Pause click")
    time.sleep(0.2)
    step = app.snapshot().step
    click_run(page, "Step")
    wait_for(lambda: app.snapshot().step == step + 1, what="the Step click")
    time.sleep(0.3)
    assert app.snapshot().step == step + 1


def test_gamma_typed_in_the_browser_reaches_the_controller(app, page):
    assert app.loop.paused
    box = page.get_by_label("gamma", exact=True)
    box.fill("2.5")
    box.press("Tab")
    wait_for(lambda: app.panel.inputs["gamma"].value == 2.5, what="the server to get gamma")
    time.sleep(0.3)  # viser runs the callback (which posts) on its thread pool
    assert app.sim.controller_config().gamma != 2.5  # not before the next step
    step = app.snapshot().step
    click_run(page, "Step")
    wait_for(lambda: app.snapshot().step == step + 1, what="one step")
    assert app.snapshot().settings.gamma == 2.5
    assert app.sim.controller_config().gamma == 2.5


def test_a_second_tab_sees_the_same_gamma(app, page):
    second = page.context.new_page()
    try:
        second.goto(app.url)
        box = second.get_by_label("gamma", exact=True)
        box.wait_for(timeout=20000)
        wait_for(lambda: box.input_value() == "2.5", what="the second tab's gamma")
        box.fill("4")
        box.press("Tab")
        first = page.get_by_label("gamma", exact=True)
        wait_for(lambda: first.input_value() == "4", what="the first tab to follow")
    finally:
        second.close()


def test_unchecking_learning_stops_the_data(app, page):
    run = app.snapshot().run
    app.post("reset", CHEAP)  # back to the start of the pilot's initial phase
    app.loop.request_step()
    wait_for(lambda: app.snapshot().run == run + 1, what="the reset")
    click_run(page, "Play")
    wait_for(lambda: not app.loop.paused, what="the Play click")
    assert app.snapshot().phase == "initial" and app.snapshot().settings.learning
    page.get_by_label("learning", exact=True).uncheck()
    wait_for(lambda: not app.snapshot().settings.learning, what="learning off in the simulation")
    n, step = app.snapshot().n_data, app.snapshot().step
    wait_for(lambda: app.snapshot().step >= step + 10, what="ten more steps")
    assert app.snapshot().n_data == n
    assert not page.get_by_label("learning", exact=True).is_checked()


def test_scene_has_the_track_and_the_car(app, page):
    names = app.scene.node_names()
    assert {"/track/left", "/track/right", "/track/centre", "/car/body", "/trail"} <= set(names)
    assert app.frames > 0
    ARTIFACTS.mkdir(exist_ok=True)
    close_notifications(page)
    page.mouse.move(5, 5)  # no tooltip in the picture
    time.sleep(0.5)
    path = ARTIFACTS / "browser.png"
    page.screenshot(path=str(path))
    assert path.stat().st_size > 10_000


def test_reload_reconnects(app, page):
    app.panel.inputs["gamma"].value = 0.75  # as if set from another tab
    page.reload()
    box = page.get_by_label("gamma", exact=True)
    box.wait_for(timeout=20000)
    wait_for(lambda: box.input_value() == "0.75", what="gamma after the reload")
    wait_for(lambda: len(app.server.get_clients()) == 1, what="the old connection to close")


def test_gamma_is_shown_as_gamma_and_its_presets_set_it(app, page):
    """No control shows a slider position for gamma: the one number is gamma, the presets are values."""
    assert page.get_by_label("gamma (log)").count() == 0
    page.get_by_role("button", name="100", exact=True).click()
    box = page.get_by_label("gamma", exact=True)
    wait_for(lambda: box.input_value() in ("100", "100.0000"), what="gamma 100 in its box")
    wait_for(lambda: app.panel.inputs["gamma"].value == 100.0, what="the server to get gamma 100")
    box.fill("-5")
    box.press("Tab")
    wait_for(lambda: "set to 0" in page.inner_text("body"), what="the note that -5 was clamped")
    assert "gamma: -5 is outside 0..100; set to 0." in page.inner_text("body")


def test_an_upload_is_named_by_its_file_name(app, page, tmp_path):
    ucb = Path(__file__).resolve().parents[2] / "tracks" / "ucb.toml"
    oval = tmp_path / "oval.toml"
    oval.write_bytes(ucb.read_bytes())
    run = app.snapshot().run
    page.locator("input[type=file]").set_input_files(str(oval))
    wait_for(lambda: app.panel.track.value == "oval.toml", what="the Track box to name the upload")
    app.loop.request_step()
    wait_for(lambda: app.snapshot().run > run, what="the run on the upload")
    app.loop.request_step()
    wait_for(lambda: "initial on oval.toml" in page.inner_text("body"), what="the phase line to name the upload")
    assert "rhalc-viewer-" not in page.inner_text("body")


def test_the_camera_buttons_show_the_whole_track_and_follow_the_car(app, page):
    client = next(iter(app.server.get_clients().values()))
    camera = client.camera

    def aimed_at(points) -> bool:
        width = camera.image_width
        position, look_at = geo.bounds_camera(points, fov=camera.fov, aspect=width / camera.image_height,
                                              panel_fraction=min(0.5, PANEL_PX / width))
        return np.allclose(camera.look_at, look_at, atol=1e-3) and np.allclose(camera.position, position, atol=1e-3)

    page.get_by_role("button", name="Whole track", exact=True).click()
    wait_for(lambda: aimed_at(app.scene.track_points), what="the camera on the whole track")
    page.get_by_role("button", name="Follow the car", exact=True).click()
    box = FOLLOW_BOX / 2 * np.array([[-1.0, -1.0], [1.0, 1.0]])
    # where the car is now: a step an earlier test asked for may still come
    wait_for(lambda: aimed_at(app.snapshot().state[:2] + box), what="the camera on the car")
