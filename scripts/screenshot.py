"""Write assets/screenshot.png for the README: `python scripts/screenshot.py`.

Starts the app at full speed, opens it in headless Chromium (/usr/bin/chromium), lets the car
learn until step --step (or --seconds pass) so it has a trail, data points and a predicted
horizon with its uncertainty, pauses it and takes the picture of the default (following) view.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from rhalc_viz.sim.config import SimConfig
from rhalc_viz.viewer import ViewerApp
from rhalc_viz.viewer._browser import close_notifications, open_page

OUT = Path(__file__).resolve().parents[1] / "assets" / "screenshot.png"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--step", type=int, default=130, help="take the picture at this step")
    parser.add_argument("--seconds", type=float, default=90.0, help="or after this many wall-clock seconds")
    parser.add_argument("--track", default="upenn")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    config = SimConfig(scenario="online-al", track=args.track, endless=True, quality_every=10)
    app = ViewerApp(config, port=0, speed=0, wait_for_browser=True)  # as `serve`: from the first tab on
    step = app.sim.step

    def step_and_hold():
        snap = step()
        if snap.step >= args.step:
            app.loop.pause()  # from the loop's own thread: the picture shows exactly this step
        return snap

    app.sim.step = step_and_hold
    app.start()
    try:
        with open_page(app.url, width=1280, height=800) as page:
            print(f"panel after {page.first_frame_s:.1f} s")
            deadline = time.monotonic() + args.seconds
            while time.monotonic() < deadline and app.snapshot().step < args.step:
                time.sleep(0.05)
            app.loop.pause()  # or at the deadline
            time.sleep(1.5)
            close_notifications(page)
            page.mouse.move(5, 5)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(args.out))
            snap = app.snapshot()
            print(f"wrote {args.out}: step {snap.step}, phase {snap.phase}, {snap.n_data} data points")
    finally:
        app.stop()


if __name__ == "__main__":
    main()
