"""One headless run: a scenario in, its result files out (pure: config in, files out)."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
from pathlib import Path

import numpy as np

from ..files import atomic_write, jsonable, write_json
from ..sim.config import SimConfig
from ..sim.metrics import RunMetrics
from ..sim.replay import REPLAY_FILE, ReplayRecorder
from ..sim.scenarios import PHASE_COLOURS
from ..sim.simulation import Simulation, StepRecord

TRAJECTORY_COLUMNS = (
    "step", "time", "x", "y", "theta", "v", "a", "alpha", "s", "lateral", "phase", "track", "crashed",
    "scp_ms", "iterations", "status",
)


def run_scenario(config: SimConfig, out: str | Path, progress: bool = False, *, record: bool = True) -> RunMetrics:
    """Run `config` to the end and write metrics.json, dataset.npz, trajectory.csv, trajectory.png,
    and with `record` replay.npz (`sim.replay`: what `python app.py replay` shows of every step).

    metrics.json is written last, so its presence marks a finished run. A run that fails (or is
    interrupted) before writing anything leaves no folder it made behind.
    """
    out = Path(out)
    sim = Simulation(config)  # a bad config or dataset fails here, before any folder is made
    with _folder(out):
        recorder = ReplayRecorder(sim.snapshot()) if record else None
        if not record:
            (out / REPLAY_FILE).unlink(missing_ok=True)  # a replay of an earlier run would not match
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=None, desc=f"{config.scenario} seed {config.seed}", unit="step", leave=False)

        def tick(s: Simulation) -> None:
            if recorder is not None:
                recorder.add(s.snapshot())
            if bar is not None:
                bar.update(1)
                bar.set_postfix(phase=s.phase.name, data=len(s.data), crashes=len(s.crashes), refresh=False)

        try:
            sim.run(progress=tick)
        finally:
            if bar is not None:
                bar.close()
        metrics = dataclasses.replace(sim.metrics(), config=jsonable(dataclasses.asdict(config)))
        sim.data.save(out / "dataset.npz")
        write_trajectory_csv(sim.records, out / "trajectory.csv")
        plot_trajectory(sim, out / "trajectory.png")
        if recorder is not None:
            recorder.save(out / REPLAY_FILE)
        write_json(out / "metrics.json", metrics.to_dict())
        return metrics


@contextlib.contextmanager
def _folder(out: Path):
    """Make `out` (and its missing parents) for the block; if the block fails, remove those of them
    that are still empty. A folder that existed before is never removed."""
    made = [p for p in (out, *out.parents) if not p.exists()]  # innermost first
    out.mkdir(parents=True, exist_ok=True)
    try:
        yield
    except BaseException:
        for folder in made:
            try:
                folder.rmdir()
            except OSError:  # something was written into it: keep it and its parents
                break
        raise


def write_trajectory_csv(records: list[StepRecord], path: Path) -> None:
    with atomic_write(path) as f:
        w = csv.writer(f)
        w.writerow(TRAJECTORY_COLUMNS)
        for r in records:
            w.writerow([f"{v:.6g}" if isinstance(v, float) else v for v in (getattr(r, c) for c in TRAJECTORY_COLUMNS)])


def plot_path(ax, x, y, phase, crashed, colour_by_phase: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """A run's path on one track from its per-step columns (each phase in its colour, joined to the next
    phase's first point, or one colour), the crashes as crosses; returns the path's x and y. The row of
    a crash holds the crash point (it is recorded before the car is put back on the centre line); the
    path breaks (NaN) after it, so that no line joins it to where the car went on."""
    xs, ys, ph, crashes = [], [], [], []
    for xi, yi, name, hit in zip(x, y, phase, crashed):
        xs.append(float(xi))
        ys.append(float(yi))
        ph.append(name)
        if hit:
            crashes.append((xs[-1], ys[-1]))
            xs.append(np.nan)
            ys.append(np.nan)
            ph.append(name)
    xs, ys = np.array(xs), np.array(ys)
    if colour_by_phase:
        for name in dict.fromkeys(ph):
            mask = np.array([p == name for p in ph])
            ext = mask.copy()
            ext[1:] |= mask[:-1]
            ax.plot(np.where(ext, xs, np.nan), np.where(ext, ys, np.nan), color=PHASE_COLOURS.get(name, "C0"),
                    lw=1.3, label=name)
    else:
        ax.plot(xs, ys, color="#1f77b4", lw=1.3, label="car")
    if crashes:
        ax.plot(*np.array(crashes).T, "x", color="black", ms=9, mew=2, label=f"crash ({len(crashes)})")
    return xs, ys


def plot_trajectory(sim: Simulation, path: Path) -> None:
    """The paper-style picture: one panel per track (or free area), path coloured by phase."""
    records = sim.records
    tracks = list(dict.fromkeys(r.track for r in records)) or ["free-area"]
    fig, axes = figure(1, len(tracks), figsize=(5.5 * len(tracks), 5.2))
    for ax, name in zip(axes[0], tracks):
        track = sim.track_named(name) if name != "free-area" else None
        draw_track(ax, track)
        rows = [r for r in records if r.track == name]
        plot_path(ax, [r.x for r in rows], [r.y for r in rows], [r.phase for r in rows], [r.crashed for r in rows])
        # a track file's name, not its path, so that the title fits
        ax.set_title(f"{sim.config.scenario}, seed {sim.config.seed}: {name if track is None else track.name}")
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def figure(rows: int, cols: int, **kw):
    """A matplotlib figure and its grid of axes (always 2-D), made without pyplot: no backend is
    chosen for the caller's process and nothing is left open."""
    from matplotlib.figure import Figure

    fig = Figure(**kw)
    return fig, fig.subplots(rows, cols, squeeze=False)


def save_figure(fig, path: Path) -> None:
    """Write `fig` as a PNG (110 dpi) atomically."""
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110)


def draw_track(ax, track) -> None:
    if track is None:
        return
    left, right = track.borders(600)
    centre = track.centre_line(600)
    for line in (left, right):
        closed = np.vstack([line, line[:1]])
        ax.plot(closed[:, 0], closed[:, 1], color="black", lw=1.0)
    closed = np.vstack([centre, centre[:1]])
    ax.plot(closed[:, 0], closed[:, 1], color="#bbbbbb", lw=0.8, ls="--")

