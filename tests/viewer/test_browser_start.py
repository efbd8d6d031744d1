"""The app's first minute in a real headless Chromium: it waits for its first page, and its default
view shows the car. A page of its own per test (Playwright's sync API runs one at a time)."""

from __future__ import annotations

import io
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from test_browser import ARTIFACTS, need_browser
from waiting import wait_for

from rhalc_viz.sim.config import SimConfig
from rhalc_viz.viewer import ViewerApp
from rhalc_viz.viewer._browser import close_notifications, open_page

pytestmark = pytest.mark.browser
STEP = re.compile(r"(\d+) \(t = [\d.]+ s\)")
"""The status panel's step row."""


def _car_pixels(page, app, scene) -> np.ndarray:
    """The screenshot pixels the car covers: those that change when its layer is hidden."""
    def shot() -> np.ndarray:
        page.mouse.move(5, 5)  # no tooltip in the picture
        time.sleep(1.0)
        return np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB"), dtype=int)

    with_car = shot()
    scene.set_layer_visible("car", False)
    without = shot()
    scene.set_layer_visible("car", True)
    changed = np.abs(with_car - without).sum(axis=2) > 60
    return np.argwhere(changed), with_car


@pytest.mark.parametrize("track", ["upenn", "ucb"])
def test_the_default_view_shows_the_car_at_least_30_px_long(track):
    """1280 x 800 as a laptop shows it; measured along the car's longest axis (its true 0.4 m). The
    car is in the middle of the free canvas, clear of viser's notices."""
    need_browser()
    with ViewerApp(SimConfig(scenario="online-al", track=track), port=0) as a:
        a.loop.pause()
        with open_page(a.url, width=1280, height=800) as p:
            wait_for(lambda: a.frames > 0 and len(a.server.get_clients()) == 1, what="the page")
            for _ in range(10):  # the mesh loads in the page after the panel
                pixels, picture = _car_pixels(p, a, a.scene)
                if len(pixels) > 20:
                    break
            # viser's notices (software WebGL in headless Chromium) sit at the top left, clear of the car
            notices = [n.bounding_box() for n in p.locator(".mantine-Notification-root").all()]
            close_notifications(p)
            ARTIFACTS.mkdir(exist_ok=True)
            Image.fromarray(picture.astype(np.uint8)).save(ARTIFACTS / f"default-view-{track}.png")
    assert len(pixels) > 20, "the car is not on the screenshot"
    centred = pixels - pixels.mean(axis=0)
    axis = np.linalg.svd(centred, full_matrices=False)[2][0]  # the car's longest direction on screen
    extent = np.ptp(centred @ axis)
    assert extent >= 30, f"the car is {extent:.0f} px long on {track}"
    row, col = pixels.mean(axis=0)  # in the middle of the canvas left of the 400 px panel
    assert 0.3 * 800 < row < 0.7 * 800 and 0.25 * 880 < col < 0.75 * 880, (row, col)
    (top, left), (bottom, right) = pixels.min(axis=0), pixels.max(axis=0)
    for box in filter(None, notices):
        clear = box["y"] + box["height"] < top or box["x"] + box["width"] < left or box["x"] > right \
            or box["y"] > bottom
        assert clear, f"a notice {box} covers the car {(top, left, bottom, right)}"


def test_the_app_waits_for_its_first_browser(tmp_path):
    """`python app.py` (what `make run` runs), a page opened 20 s later: it sees the run from its start."""
    need_browser()
    root = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen([sys.executable, "app.py", "--port", "0"], cwd=root, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        url = None
        for line in proc.stdout:
            found = re.search(r"RHALC viewer at (http://\S+:\d+)", line)
            if found:
                url = found.group(1)
                assert "waiting for a browser" in line
                break
        assert url, "the app printed no URL"
        time.sleep(20)
        with open_page(url, width=1280, height=800) as p:
            wait_for(lambda: STEP.search(p.inner_text("body")), what="the status")
            text = p.inner_text("body")
            step = int(STEP.search(text).group(1))
            assert step <= 30, f"the page first saw step {step}: the run did not wait for it"
            assert "initial on upenn" in text, text
    finally:
        proc.terminate()
        proc.wait(30)
