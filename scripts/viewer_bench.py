"""Benchmark the web app with one headless browser connected: `python scripts/viewer_bench.py`.

Starts the app at full speed (or `--speed S` x real time) on online-al / upenn, opens it in headless
Chromium, and reports the time to the first frame, the simulation's speed (steps per wall-clock
second, as a multiple of real time at dt = 0.2 s) per phase, the wall-clock interval between
control steps per phase (p50, p99, max), and the server's resident memory over the run.

    python scripts/viewer_bench.py --seconds 120 --steps 3000          # learning up to the data cap, flat out
    python scripts/viewer_bench.py --speed 1 --seconds 80 --steps 1000  # the intervals at 1x (docs/speed.md)
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from rhalc_viz.car import DT
from rhalc_viz.control import warm_up
from rhalc_viz.experiments.soak import rss_mb
from rhalc_viz.sim.config import SimConfig
from rhalc_viz.viewer import ViewerApp
from rhalc_viz.viewer._browser import open_page


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=120.0, help="how long to run with the page open")
    parser.add_argument("--track", default="upenn")
    parser.add_argument("--speed", type=float, default=0.0, help="x real time (0 = as fast as it goes)")
    parser.add_argument("--steps", type=int, default=None, help="learning steps (default: the scenario's)")
    parser.add_argument("--refit-delay", type=int, default=SimConfig().refit_delay)
    args = parser.parse_args()
    config = SimConfig(scenario="online-al", track=args.track, endless=True, quality_every=10, steps=args.steps,
                       refit_delay=args.refit_delay)
    warm_up()  # as `python app.py serve` does before it starts the loop
    app = ViewerApp(config, port=0, speed=args.speed)
    stepped: list[tuple[float, str, int, int]] = []  # (wall time, phase, step, rows) after every step
    step = app.sim.step

    def timed_step():
        snap = step()
        stepped.append((time.monotonic(), snap.phase, snap.step, snap.n_data))
        return snap

    app.sim.step = timed_step
    app.start()
    try:
        with open_page(app.url) as page:
            print(f"first frame (panel and canvas) after {page.first_frame_s:.2f} s")
            samples = []  # (wall time, step, phase, rss)
            t0 = time.monotonic()
            while time.monotonic() - t0 < args.seconds:
                snap = app.snapshot()
                samples.append((time.monotonic(), snap.step, snap.phase, rss_mb()))
                time.sleep(1.0)
    finally:
        app.stop()
    by_phase: dict[str, list] = {}
    for (t_a, s_a, phase, _), (t_b, s_b, _, _) in zip(samples, samples[1:]):
        by_phase.setdefault(phase, []).append((t_b - t_a, s_b - s_a))
    for phase, parts in by_phase.items():
        wall = sum(p[0] for p in parts)
        steps = sum(p[1] for p in parts)
        print(f"{phase:9s} {steps:5d} steps in {wall:5.1f} s: {steps / wall:6.1f} steps/s = {steps * DT / wall:5.1f}x real time")
    intervals: dict[str, list] = {}
    for (t_a, *_), (t_b, phase, step_b, rows) in zip(stepped, stepped[1:]):
        intervals.setdefault(phase, []).append((t_b - t_a, step_b, rows))
    for phase, parts in intervals.items():
        gaps = [g for g, _, _ in parts]
        p50, p99 = np.percentile(gaps, [50, 99])
        longest = ", ".join(f"{1e3 * g:.0f} ms at step {k} ({n} rows)" for g, k, n in sorted(parts)[::-1][:3])
        print(f"{phase:9s} interval between control steps: p50 {1e3 * p50:.0f} ms, p99 {1e3 * p99:.0f} ms, "
              f"max {1e3 * max(gaps):.0f} ms over {len(gaps)} steps; the longest: {longest}")
    rss = [s[3] for s in samples]
    third = max(1, len(rss) // 3)
    print(f"server memory: {rss[0]:.0f} MB at the start, {rss[third]:.0f} MB after a third, {rss[-1]:.0f} MB at the end")


if __name__ == "__main__":
    main()
