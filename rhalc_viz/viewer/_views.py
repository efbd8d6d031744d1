"""The panel's read-only views, each drawn from a snapshot: the status table, the live plots and the
GP picture. The render thread updates them; nothing here posts commands."""

from __future__ import annotations

import collections
import math
from pathlib import Path

import numpy as np
import viser

from ..car import DT
from ..sim.records import StepRecord
from ..sim.snapshot import Snapshot
from . import _heatmap

PLOT_POINTS = 500
"""Points kept per live plot."""
PLOT_CATCH_UP = 20 * PLOT_POINTS
"""Records read after a long gap: model_rmse comes every quality_every steps, so the tail of this
many holds enough of it."""
PLOTS = {
    "scp_ms": ("SCP time per step (ms)", "#1f77b4"),
    "lateral": ("tracking error |lateral| (m)", "#d62728"),
    "entropy": ("entropy sum of log det terms", "#9467bd"),
    "model_rmse": ("model RMSE (mean of the 3 GPs)", "#2ca02c"),
}
"""Record field (or |lateral|) -> (title, colour) of its live plot."""


class RateMeter:
    """Steps per second over the last `window` seconds of (time, steps done) samples.

    A step's time varies 10-100x (a pilot step, an SCP step, one that waits for a refit), so a rate
    over a short window jumps; over the window it reads what the run keeps up. None until the
    samples span `least` seconds; `restart()` (on a pause) forgets the samples.
    """

    def __init__(self, window: float = 10.0, least: float = 2.0) -> None:
        self.window, self.least = window, least
        self._samples: collections.deque[tuple[float, int]] = collections.deque()

    def restart(self) -> None:
        self._samples.clear()

    def add(self, t: float, steps: int) -> float | None:
        """Note that `steps` were done at time t (s); returns the rate."""
        samples = self._samples
        samples.append((t, steps))
        while len(samples) > 2 and t - samples[1][0] >= self.window:
            samples.popleft()
        t0, s0 = samples[0]
        return (steps - s0) / (t - t0) if t - t0 >= self.least else None


def track_label(track: str | None) -> str:
    """How the panel names a track: a built-in one by its name, a file (an upload, --track FILE) by
    its file name, not its folder."""
    return "free area" if track is None else Path(track).name


def status_table(snap: Snapshot, paused: bool, rate: float | None, compiling: bool = False) -> str:
    """The status panel's markdown: a two-column table of the run, then the last message; `compiling`:
    the controller's kernels are being compiled, and the run waits for them."""
    plan, settings = snap.plan, snap.settings
    where = track_label(snap.track)
    tightening = None if plan is None or plan.tightening is None or not np.any(plan.tightening) else plan.tightening
    rows = [
        ("step", f"{snap.step} (t = {snap.time:.1f} s)" + ("  **paused**" if paused else "")
                 + ("  **compiling the controller, first run only (about 20 s)**" if compiling else "")),
        ("phase", f"{snap.phase} on {where}, {snap.lap} lap{'' if snap.lap == 1 else 's'} done"
                  + ("  (the run is over)" if snap.done else "")),
        ("gamma / learning", f"{settings.gamma:g} / {'on' if settings.learning else 'off'} ({settings.objective})"),
        ("kappa", f"{settings.kappa:g}" + ("" if tightening is None
                                       else f" (borders in by up to {np.max(tightening) * 100:.0f} cm)")),
        ("N data", f"{snap.n_data} ({int(np.sum(snap.data.collected))} collected)"
                   + ("" if snap.refit_due is None else f", refit pending: its models at {snap.refit_due}")),
    ]
    if plan is not None:
        e = plan.entropy
        rows.append(("last SCP", f"{plan.time_total * 1e3:.0f} ms, {plan.iterations} it, {plan.status}"))
        rows.append(("entropy x / y / theta", f"{e[0]:.1f} / {e[1]:.1f} / {e[2]:.1f}"))
    else:
        rows.append(("last SCP", "(pilot or random inputs)"))
    rows.append(("crashes", str(len(snap.crashes))))
    rows.append(("faults", ", ".join(f"{k} {v}" for k, v in snap.faults.items() if v) or "none"))
    if rate is not None:
        rows.append(("speed", f"{rate:.1f} steps/s = {rate * DT:.1f}x real time"))
    text = "| | |\n|:--|:--|\n" + "\n".join(f"| {k} | {v} |" for k, v in rows)
    return text + (f"\n\n_{snap.message}_" if snap.message else "")


class _Series:
    """The last PLOT_POINTS (x, y) points of one live plot."""

    def __init__(self) -> None:
        self.x: collections.deque = collections.deque(maxlen=PLOT_POINTS)
        self.y: collections.deque = collections.deque(maxlen=PLOT_POINTS)

    def add(self, x: float, y: float) -> None:
        if math.isfinite(y):
            self.x.append(x)
            self.y.append(y)

    def clear(self) -> None:
        self.x.clear()
        self.y.clear()

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.x:
            return np.zeros(1), np.full(1, np.nan)
        return np.array(self.x, dtype=float), np.array(self.y, dtype=float)


class LivePlots:
    """The PLOTS as uPlot handles, fed from the snapshots' step records."""

    def __init__(self, gui: viser.GuiApi) -> None:
        self.handles = {
            key: gui.add_uplot(
                data=(np.zeros(1), np.full(1, np.nan)),
                series=({"label": "t (s)"}, {"label": title.split(" (")[0], "stroke": colour, "width": 1.5}),
                title=title,
                scales={"x": {"time": False, "auto": True}, "y": {"auto": True}},
                legend={"show": False},
                height=130,
            )
            for key, (title, colour) in PLOTS.items()
        }
        self._series = {key: _Series() for key in PLOTS}
        self._run: int | None = None
        self._seen = 0
        """Records of `_run` plotted so far."""

    def update(self, snap: Snapshot) -> None:
        if snap.run != self._run:  # a reset: start the plots again
            self._run = snap.run
            self._seen = 0
            for series in self._series.values():
                series.clear()
        n = len(snap.records)
        new: list[StepRecord] = snap.records[max(self._seen, n - PLOT_CATCH_UP):n]
        if not new and self._seen:
            return
        for rec in new:
            self._series["scp_ms"].add(rec.time, rec.scp_ms)
            if rec.track != "free-area":
                self._series["lateral"].add(rec.time, abs(rec.lateral))
            self._series["entropy"].add(rec.time, rec.entropy)
            self._series["model_rmse"].add(rec.time, rec.model_rmse)
        self._seen = n
        for key, handle in self.handles.items():
            handle.data = self._series[key].arrays()


class ModelPicture:
    """GP_theta's predictive std over (v, alpha) with the data on it (`_heatmap.Picture`)."""

    def __init__(self, gui: viser.GuiApi, drawn_later: bool = False) -> None:
        """`drawn_later`: start with a blank picture (the first `update` draws it), so that building
        the panel does not wait for matplotlib."""
        self._picture = None if drawn_later else _heatmap.Picture()
        first = (np.full((300, 420, 3), 255, np.uint8) if drawn_later
                 else self._picture.draw(None, np.zeros((0, 2)), np.zeros(0, bool)))
        self.image = gui.add_image(first, label="std of dtheta over (v, alpha)", format="png")
        self._drawn: tuple | None = None
        """(models, rows) drawn last."""

    def update(self, snap: Snapshot) -> None:
        """Redraw when the models or the data changed."""
        if self._drawn is not None and self._drawn[0] is snap.models and self._drawn[1] == snap.n_data:
            return
        self._drawn = (snap.models, snap.n_data)
        gp = None if snap.models is None else snap.models.gp_theta
        if self._picture is None:
            self._picture = _heatmap.Picture()
        self.image.image = self._picture.draw(gp, snap.data.xa, snap.data.collected)


def record_series(records, key: str) -> np.ndarray:
    """(N,) the values of PLOTS[key] over `records` (|lateral|, NaN in the free area)."""
    if key == "lateral":
        return np.array([abs(r.lateral) if r.track != "free-area" else np.nan for r in records], dtype=float)
    return np.array([getattr(r, key) for r in records], dtype=float)


class ReplayPlots:
    """The PLOTS of whole recorded runs, one series per run (in its colour), with a cursor at a step.

    uPlot cannot draw NaN (it spoils the axis range), so each plot's x samples are the times where
    some run has a value, a run's gaps among them are bridged linearly, a run without any value is
    left out (a plot without any, e.g. the model RMSE of a run with --quality-every 0, is a note),
    and the cursor is a series that lies along the bottom of the plot and rises to the top at the
    cursor's time (a doubled x sample).
    """

    def __init__(self, gui: viser.GuiApi, runs: list[list[StepRecord]], names: list[str],
                 colours: list[str]) -> None:
        n = max(len(r) for r in runs)
        t = DT * np.arange(1, n + 1, dtype=float)
        self.t = t
        self.series: dict[str, tuple[np.ndarray, list[np.ndarray], float, float]] = {}
        self.handles = {}
        for key, (title, colour) in PLOTS.items():
            ys, kept = [], []
            for k, records in enumerate(runs):
                y = np.full(n, np.nan)
                y[: len(records)] = record_series(records, key)
                if np.isfinite(y).any():
                    ys.append(y)
                    kept.append(k)
            if not ys:
                gui.add_markdown(f"_{title}: not recorded in {'this run' if len(runs) == 1 else 'these runs'}_")
                continue
            x = t[np.any([np.isfinite(y) for y in ys], axis=0)]
            filled = [np.interp(x, t[np.isfinite(y)], y[np.isfinite(y)]) for y in ys]
            values = np.concatenate(filled)
            lo, hi = float(values.min()), float(values.max())
            pad = 0.05 * (hi - lo) if hi > lo else 0.5
            self.series[key] = (x, filled, lo - pad, hi + pad)
            strokes = [colour] if len(runs) == 1 else [colours[k] for k in kept]
            series = [{"label": "t (s)"}]
            series += [{"label": names[k], "stroke": stroke, "width": 1.5} for k, stroke in zip(kept, strokes)]
            series.append({"label": "step", "stroke": "#555555", "width": 1.0, "points": {"show": False}})
            self.handles[key] = gui.add_uplot(
                data=self._data(key, 0), series=tuple(series), title=title,
                scales={"x": {"time": False, "auto": True}, "y": {"auto": True}},
                legend={"show": len(runs) > 1}, height=130,
            )
        self.cursor = 0

    def _data(self, key: str, i: int) -> tuple[np.ndarray, ...]:
        x, ys, lo, hi = self.series[key]
        at = int(np.searchsorted(x, self.t[i]))  # where the cursor's time goes, keeping x ascending
        xs = np.insert(x, [at, at, at], self.t[i])
        cursor = np.full(len(xs), lo)
        cursor[at + 1] = hi
        return (xs, *(np.insert(y, [at, at, at], np.interp(self.t[i], x, y)) for y in ys), cursor)

    def update(self, i: int) -> None:
        """Move the cursor to step index i (0-based)."""
        i = int(np.clip(i, 0, len(self.t) - 1))
        self.cursor = i
        for key, handle in self.handles.items():
            handle.data = self._data(key, i)
