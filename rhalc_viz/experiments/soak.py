"""Soak benchmark: thousands of steps of online learning, headless; time per step and memory."""

from __future__ import annotations

import resource
import time
from pathlib import Path

import numpy as np

from ..files import write_json
from ..sim.config import SimConfig
from ..sim.simulation import Simulation


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        return next((int(line.split()[1]) / 1024 for line in f if line.startswith("VmRSS:")), float("nan"))


def soak(out: Path, steps: int = 5000, window: int = 250) -> dict:
    """Learn on upenn with gamma 10 for `steps` steps (endless laps, learning always on); time the
    first `window` steps after the initial phase (the controller's first, the data still growing),
    the first `window` once the data reach `max_data` and the last `window`. From the cap on the data
    keep their size (pruned), so a step that still grew then would be creep, not more data."""
    from tqdm import tqdm

    sim = Simulation(SimConfig(scenario="online-al", track="upenn", steps=steps, endless=True))
    sim.post("learning", True)
    rss_start, ms, rss = rss_mb(), [], []
    for _ in tqdm(range(steps), desc="soak", unit="step"):
        t0 = time.perf_counter()
        sim.step()
        ms.append((time.perf_counter() - t0) * 1e3)
        rss.append(rss_mb())
    first = int(np.argmax([r.phase != "initial" for r in sim.records]))
    capped = next((i for i, r in enumerate(sim.records) if r.n_data >= sim.config.max_data), None)
    start, end = float(np.median(ms[first : first + window])), float(np.median(ms[-window:]))
    cap = float(np.median(ms[capped : capped + window])) if capped is not None and capped + window <= steps else None
    rss_warm = rss[min(first + window, steps - 1)]
    result = dict(
        steps=steps, n_data_end=len(sim.data), max_data=sim.config.max_data, pruned_rows=sim.pruned_rows,
        step_ms_start_median=start, step_ms_end_median=end, end_over_start=end / start,
        cap_step=capped, step_ms_cap_median=cap, end_over_cap=end / cap if cap else None,
        rss_mb_after_first_window=rss_warm, rss_mb_end=rss[-1], rss_growth_mb=rss[-1] - rss_warm,
        rss_mb_at_start=rss_start, peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        crashes=len(sim.crashes), faults=sim.faults,
    )
    write_json(out / "soak.json", result)
    at_cap = (f"{cap:.1f} ms from step {capped}, where the data reach the cap, and {end:.1f} ms at the end "
              f"({end / cap:.2f}x; target <= 1.2x: at a fixed data size nothing should grow)" if cap else
              f"{end:.1f} ms at the end (the data did not reach the cap {window} steps before it)")
    print(f"soak: {steps} steps, {len(sim.data)} data rows at the end (max_data {sim.config.max_data}, "
          f"{sim.pruned_rows} pruned)\n"
          f"  time per step: {start:.1f} ms at the start (fewer data), {at_cap}\n"
          f"  memory: {rss_warm:.0f} MB after the first {window} steps, {rss[-1]:.0f} MB at the end (growth "
          f"{rss[-1] - rss_warm:.1f} MB; target < 50 MB), peak {result['peak_rss_mb']:.0f} MB\n"
          f"  written to {out / 'soak.json'}")
    return result
