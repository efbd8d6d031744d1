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
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def soak(out: Path, steps: int = 5000, window: int = 250) -> dict:
    """Learn on upenn with gamma 10 for `steps` steps (endless laps, learning always on)."""
    from tqdm import tqdm

    sim = Simulation(SimConfig(scenario="online-al", track="upenn", steps=steps, endless=True))
    sim.post("learning", True)
    times, rss = [], []
    rss_start = rss_mb()
    for _ in tqdm(range(steps), desc="soak", unit="step"):
        t0 = time.perf_counter()
        sim.step()
        times.append(time.perf_counter() - t0)
        rss.append(rss_mb())
    times_ms = np.asarray(times) * 1e3
    # The first window after the initial phase (the controller's first steps) and the last window.
    first = int(np.argmax([r.phase != "initial" for r in sim.records]))
    start = times_ms[first : first + window]
    end = times_ms[-window:]
    result = {
        "steps": steps,
        "n_data_end": len(sim.data),
        "max_data": sim.config.max_data,
        "pruned_rows": sim.pruned_rows,
        "step_ms_start_median": float(np.median(start)),
        "step_ms_end_median": float(np.median(end)),
        "end_over_start": float(np.median(end) / np.median(start)),
        "rss_mb_after_first_window": float(rss[min(first + window, steps - 1)]),
        "rss_mb_end": float(rss[-1]),
        "rss_growth_mb": float(rss[-1] - rss[min(first + window, steps - 1)]),
        "rss_mb_at_start": rss_start,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "crashes": len(sim.crashes),
        "faults": sim.faults,
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "soak.json", result)
    print(
        f"soak: {steps} steps, {len(sim.data)} data rows at the end (max_data {sim.config.max_data}, "
        f"{sim.pruned_rows} pruned)\n"
        f"  time per step: {result['step_ms_start_median']:.1f} ms at the start, "
        f"{result['step_ms_end_median']:.1f} ms at the end ({result['end_over_start']:.2f}x; target <= 1.5x)\n"
        f"  memory: {result['rss_mb_after_first_window']:.0f} MB after the first {window} steps, "
        f"{result['rss_mb_end']:.0f} MB at the end (growth {result['rss_growth_mb']:.1f} MB; target < 50 MB), "
        f"peak {result['peak_rss_mb']:.0f} MB\n"
        f"  written to {out / 'soak.json'}"
    )
    return result
