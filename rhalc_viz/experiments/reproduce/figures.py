"""The figures of seed 0, laid out like the paper's Figs. 2 and 3 (fig_offline.png, fig_online.png),
and the kappa ablation and calibration figures (fig_kappa.png, fig_calibration.png)."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

from ...sim.metrics import RunMetrics
from ...track import Track
from ..run import TrajectoryPath, draw_track, save_figure
from ..sweep.engine import load_metrics
from .study import GPS, MODEL_TYPES


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def read_trajectory(path: Path) -> list[dict] | None:
    try:
        with open(path, newline="") as f:
            return list(csv.DictReader(f))
    except OSError:
        return None


def _panel(ax, rows: list[dict] | None, track_name: str, title: str, colour_by_phase: bool, phases=None,
           stalled: bool = False) -> None:
    track = Track.from_name(track_name)
    draw_track(ax, track)
    ax.set_title(title, fontsize=10)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if rows is None:
        ax.text(0.5, 0.5, "run missing", transform=ax.transAxes, ha="center", va="center", color="red")
        return
    rows = [r for r in rows if r["track"] == track_name and (phases is None or r["phase"] in phases)]
    if not rows:
        ax.text(0.5, 0.5, "no laps on this track", transform=ax.transAxes, ha="center", va="center", color="red")
        return
    path = TrajectoryPath.from_steps([r["x"] for r in rows], [r["y"] for r in rows], [r["phase"] for r in rows],
                                     [r["crashed"] == "True" for r in rows])  # csv's text of a bool
    path.plot(ax, colour_by_phase)
    if stalled:
        ax.plot(path.x[-1], path.y[-1], "s", color="#ff7f0e", ms=8, mfc="none", mew=2, label="end (lap given up)")
    ax.plot([], [], color="#bbbbbb", ls="--", lw=0.8, label="reference (centre line)")
    ax.legend(loc="best", fontsize=7)


def _unfinished(metrics: RunMetrics | None, track: str) -> bool:
    r = None if metrics is None else metrics.races.get(track)
    return r is not None and not r.completed and not r.crashed


def _race_verdict(metrics: RunMetrics | None, track: str) -> str:
    r = None if metrics is None else metrics.races.get(track)
    return "" if r is None else "crashed" if r.crashed else f"lap {r.verdict}"


@dataclasses.dataclass(frozen=True, eq=False)
class _Seed0:
    """A variant's seed-0 run: its trajectory rows and metrics (both None if the run is missing)."""

    rows: list[dict] | None
    metrics: RunMetrics | None

    @classmethod
    def load(cls, out: Path, name: str) -> "_Seed0":
        d = Path(out) / "runs" / name / "seed0"
        m = load_metrics(d)
        return cls(read_trajectory(d / "trajectory.csv") if m is not None else None, m)


def _offline_figure(out: Path) -> None:
    plt = _pyplot()
    runs = {"optimal experiment (OE)": _Seed0.load(out, "oed"), "randomised experiment (RE)": _Seed0.load(out, "random")}
    fig, axes = plt.subplots(2, 2, figsize=(11, 10.5))
    for i, track in enumerate(("upenn", "ucb")):
        for j, (label, run) in enumerate(runs.items()):
            m = run.metrics
            _panel(axes[i, j], run.rows, track, f"Offline learning, {label}: race on {track}\n{_race_verdict(m, track)}",
                   colour_by_phase=False, phases={"racing"}, stalled=_unfinished(m, track))
    fig.suptitle("Offline learning (seed 0): race laps with the learned models (cf. paper Fig. 2)")
    fig.tight_layout()
    save_figure(fig, Path(out) / "fig_offline.png")


def _online_figure(out: Path) -> None:
    plt = _pyplot()
    runs = {"with active learning (AL)": _Seed0.load(out, "online-al"),
            "without active learning (non-AL)": _Seed0.load(out, "online-noal")}
    fig, axes = plt.subplots(2, 2, figsize=(11, 10.5))
    for j, (label, run) in enumerate(runs.items()):
        rows, m = run.rows, run.metrics
        lc = "" if m is None else f", {m.learning_crashes} crash(es) while learning"
        _panel(axes[0, j], rows, "upenn", f"Online learning on upenn, {label}\n{_race_verdict(m, 'upenn')}{lc}",
               colour_by_phase=True, stalled=_unfinished(m, "upenn"))
        _panel(axes[1, j], rows, "ucb", f"Testing on ucb, {label}\n{_race_verdict(m, 'ucb')}", colour_by_phase=True,
               stalled=_unfinished(m, "ucb"))
    fig.suptitle("Simultaneous learning and control (seed 0) (cf. paper Fig. 3)")
    fig.tight_layout()
    save_figure(fig, Path(out) / "fig_online.png")


def make_figures(out: Path) -> None:
    """fig_offline.png (paper Fig. 2) and fig_online.png (paper Fig. 3) from the seed-0 runs."""
    _offline_figure(out)
    _online_figure(out)


def _kappa_panels(top, bottom, by_kappa: dict) -> None:
    kappas = [e["kappa"] for e in by_kappa.values()]
    for arm, style in (("AL", dict(ls="-", marker="o")), ("non-AL", dict(ls="--", marker="s", mfc="none"))):
        safety = [e[arm]["safety"] for e in by_kappa.values()]
        share = [s["runs_with_crash"] / s["runs"] if s["runs"] else float("nan") for s in safety]
        top.plot(kappas, share, color="black", label=f"{arm} (gamma {10 if arm == 'AL' else 0})", **style)
        for gp, colour in zip(GPS, ("C0", "C1", "C2")):
            rmse = [e[arm]["quality"][gp]["rmse"]["mean"] for e in by_kappa.values()]
            bottom.plot(kappas, [float("nan") if r is None else r for r in rmse], color=colour,
                        label=f"{arm} {gp}", **style)


def make_kappa_figure(out: Path, table: dict) -> None:
    """fig_kappa.png: per learning track, the share of runs that left the track while learning and
    the mean RMSE of each GP, against kappa, for AL (gamma 10) and non-AL (gamma 0)."""
    plt = _pyplot()
    ablation = table["kappa_ablation"]
    fig, axes = plt.subplots(2, len(ablation), figsize=(5.5 * len(ablation), 8), squeeze=False)
    for j, (track, by_kappa) in enumerate(ablation.items()):
        top, bottom = axes[0, j], axes[1, j]
        _kappa_panels(top, bottom, by_kappa)
        top.axvline(table["default_kappa"], color="grey", lw=0.8, ls=":", label="default kappa")
        top.set_title(f"learning on {track}: runs that left the track while learning")
        top.set_ylabel("share of runs")
        top.set_ylim(-0.03, 1.03)
        bottom.axvline(table["default_kappa"], color="grey", lw=0.8, ls=":")
        bottom.set_title(f"learning on {track}: model RMSE (mean over seeds)")
        bottom.set_ylabel("RMSE on the Table I grid")
        for ax in (top, bottom):
            ax.set_xlabel("kappa")
            ax.legend(fontsize=7)
    fig.suptitle(f"Uncertainty-aware track margins: the kappa ablation ({table['seeds']} seeds; kappa 0 = the paper)")
    fig.tight_layout()
    save_figure(fig, Path(out) / "fig_kappa.png")


def make_calibration_figure(out: Path, table: dict) -> None:
    """fig_calibration.png: reliability curves, the observed share of errors inside k sigma against
    the share a calibrated Gaussian gives. Top: per GP (one step) and for the horizon's last
    position, for each Table I row without the paper's inputs; learning solid, racing and test
    dashed. Bottom: AL's horizon positions at every step k of the horizon, per phase."""
    plt = _pyplot()
    fig, grid = plt.subplots(2, 4, figsize=(19, 10))
    axes, per_k = grid[0], grid[1]
    titles = [f"{gp}: one-step errors" for gp in GPS] + ["position at the horizon's end"]
    al = table["calibration"].get("AL", {})
    titles += [f"AL, {phase}: position at horizon step k" for phase in al] + [""] * (4 - len(al))
    for ax, title in zip([*axes, *per_k], titles):
        if not title:
            ax.axis("off")
            continue
        ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls=":", label="calibrated")
        ax.set_title(title)
        ax.set_xlabel("expected share inside k sigma")
        ax.set_ylabel("observed share")
        ax.set_aspect("equal")

    def curve(ax, b, **style):
        if b:
            keys = list(b["coverage"])
            ax.plot([b["expected"][k] for k in keys], [b["coverage"][k] for k in keys], **style)

    for i, label in enumerate(MODEL_TYPES):
        for phase, c in table["calibration"].get(label, {}).items():
            style = dict(color=f"C{i}", ls="-" if phase == "learning" else "--", marker="o", ms=3)
            steps = list(c["horizon"])
            blocks = [c["one_step"][gp] for gp in GPS] + [c["horizon"][steps[-1]] if steps else None]
            for ax, b in zip(axes, blocks):
                curve(ax, b, label=f"{label}, {phase}", **style)
    for ax, c in zip(per_k, al.values()):
        for j, (k, b) in enumerate(c["horizon"].items()):
            curve(ax, b, color=plt.cm.viridis(j / max(len(c["horizon"]) - 1, 1)), marker="o", ms=3, label=f"k = {k}")
    for ax in [*axes, *per_k]:
        if ax.lines:
            ax.legend(fontsize=7)
    fig.suptitle(f"Calibration of the learned models ({table['seeds']} seeds, pooled)")
    fig.tight_layout()
    save_figure(fig, Path(out) / "fig_calibration.png")
