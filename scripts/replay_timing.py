"""Time the replay app on a run folder: `python scripts/replay_timing.py DIR [--moves 40]`.

Prints how long the replay takes to open (load + server + panel), the server's time to draw a step,
and the time per slider move in headless Chromium (/usr/bin/chromium): from an arrow key on the
slider until the scene shows the new step.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from rhalc_viz.sim.replay import Replay
from rhalc_viz.threads import limit_blas_threads
from rhalc_viz.viewer import ReplayApp
from rhalc_viz.viewer._browser import CHROMIUM, CHROMIUM_ARGS


def wait(predicate, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError("the replay did not draw the step")
        time.sleep(0.001)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", help="a run folder written by `python app.py run`")
    parser.add_argument("--moves", type=int, default=40, help="slider moves to time")
    args = parser.parse_args()
    limit_blas_threads(1)  # as `python app.py replay` does
    t0 = time.perf_counter()
    replay = Replay.load(args.folder)
    t1 = time.perf_counter()
    app = ReplayApp([replay], port=0).start()
    t2 = time.perf_counter()
    print(f"{replay.n} steps: loaded in {t1 - t0:.2f} s, app open in {t2 - t0:.2f} s")
    try:
        from playwright.sync_api import sync_playwright

        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=list(CHROMIUM_ARGS))
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.goto(app.url)
            thumb = page.get_by_role("slider").first
            thumb.wait_for(timeout=60_000)
            print(f"page with the slider after {time.perf_counter() - t2:.2f} s")
            thumb.focus()
            thumb.press("Home")
            wait(lambda: app.drawn == 0)
            app.draw_seconds.clear()
            moves = []
            for _ in range(args.moves):
                target = app.drawn + 1
                t = time.perf_counter()
                thumb.press("ArrowRight")
                wait(lambda: app.drawn == target)
                moves.append(time.perf_counter() - t)
            jumps = []
            rng = np.random.default_rng(0)
            for target in rng.integers(0, replay.n, 10):  # far jumps (back ones redraw the trail)
                t = time.perf_counter()
                app.seek(int(target))
                wait(lambda: app.drawn == target)
                jumps.append(time.perf_counter() - t)
            browser.close()
    finally:
        app.stop()
    ms = np.array(moves) * 1e3
    draw = np.array(app.draw_seconds) * 1e3
    print(f"slider move (arrow key to scene drawn): median {np.median(ms):.0f} ms, p90 {np.percentile(ms, 90):.0f} ms")
    print(f"server draw of one step: median {np.median(draw):.1f} ms, max {draw.max():.1f} ms")
    print(f"jump to a random step: median {np.median(jumps) * 1e3:.0f} ms, max {max(jumps) * 1e3:.0f} ms")


if __name__ == "__main__":
    main()
