"""The figures of seed 0, laid out like the paper's Figs. 2 and 3 (fig_offline.png, fig_online.png),
and the kappa ablation and calibration figures (fig_kappa.png, fig_calibration.png)."""

from __future__ import annotations

import csv
from pathlib import Path

from ...track import Track
from ..run import draw_track, figure, plot_path, save_figure
from ..stats import GPS
from ..sweep.engine import load_metrics
from .study import MODEL_TYPES


def _panel(ax, rows: list[dict] | None, track: str, title: str, phases, stalled: bool) -> None:
    """The path on `track` (only its `phases`, in one colour; every phase in its colour if None)."""
    draw_track(ax, Track.from_name(track))
    ax.set_title(title, fontsize=10)
    ax.set(aspect="equal", xlabel="x (m)", ylabel="y (m)")
    rows = None if rows is None else [r for r in rows if r["track"] == track and (phases is None or r["phase"] in phases)]
    if not rows:
        ax.text(0.5, 0.5, "run missing" if rows is None else "no laps on this track", transform=ax.transAxes,
                ha="center", va="center", color="red")
        return
    xs, ys = plot_path(ax, [r["x"] for r in rows], [r["y"] for r in rows], [r["phase"] for r in rows],
                       [r["crashed"] == "True" for r in rows], colour_by_phase=phases is None)  # csv's text of a bool
    if stalled:
        ax.plot(xs[-1], ys[-1], "s", color="#ff7f0e", ms=8, mfc="none", mew=2, label="end (lap given up)")
    ax.plot([], [], color="#bbbbbb", ls="--", lw=0.8, label="reference (centre line)")
    ax.legend(loc="best", fontsize=7)


def _seed0_figure(out: Path, file: str, suptitle: str, runs: dict[str, str], titles: tuple[str, str],
                  phases=None) -> None:
    """A column per variant of `runs` (label -> name), a row per track (upenn, ucb) titled by its
    template in `titles` ({label}, {track}, {verdict} of the race, {crashes} while learning)."""
    fig, axes = figure(2, 2, figsize=(11, 10.5))
    for j, (label, name) in enumerate(runs.items()):
        run = out / "runs" / name / "seed0"
        rows, m = None, load_metrics(run)
        if m is not None:
            try:
                with open(run / "trajectory.csv", newline="") as f:
                    rows = list(csv.DictReader(f))
            except OSError:
                pass
        crashes = "" if m is None else f", {m.learning_crashes} crash(es) while learning"
        for i, (track, title) in enumerate(zip(("upenn", "ucb"), titles)):
            r = None if m is None else m.races.get(track)
            verdict = "" if r is None else "crashed" if r.crashed else f"lap {r.verdict}"
            _panel(axes[i, j], rows, track, title.format(label=label, track=track, verdict=verdict, crashes=crashes),
                   phases, stalled=r is not None and not r.completed and not r.crashed)
    fig.suptitle(suptitle)
    fig.tight_layout()
    save_figure(fig, out / file)


def _kappa_figure(out: Path, table: dict) -> None:
    """Per learning track, the share of runs that left the track while learning and the mean RMSE of
    each GP, against kappa, for AL (gamma 10) and non-AL (gamma 0)."""
    ablation = table["kappa_ablation"]
    fig, axes = figure(2, len(ablation), figsize=(5.5 * len(ablation), 8))
    for (track, by_kappa), top, bottom in zip(ablation.items(), *axes):
        kappas = [e["kappa"] for e in by_kappa.values()]
        for arm, style in (("AL", dict(ls="-", marker="o")), ("non-AL", dict(ls="--", marker="s", mfc="none"))):
            safety = [e[arm]["safety"] for e in by_kappa.values()]
            top.plot(kappas, [s["runs_with_crash"] / s["runs"] if s["runs"] else float("nan") for s in safety],
                     color="black", label=f"{arm} (gamma {10 if arm == 'AL' else 0})", **style)
            for gp, colour in zip(GPS, ("C0", "C1", "C2")):
                rmse = [e[arm]["quality"][gp]["rmse"]["mean"] for e in by_kappa.values()]
                bottom.plot(kappas, [float("nan") if r is None else r for r in rmse], color=colour,
                            label=f"{arm} {gp}", **style)
        top.axvline(table["default_kappa"], color="grey", lw=0.8, ls=":", label="default kappa")
        top.set(title=f"learning on {track}: runs that left the track while learning", ylabel="share of runs",
                ylim=(-0.03, 1.03))
        bottom.axvline(table["default_kappa"], color="grey", lw=0.8, ls=":")
        bottom.set(title=f"learning on {track}: model RMSE (mean over seeds)", ylabel="RMSE on the Table I grid")
        for ax in (top, bottom):
            ax.set_xlabel("kappa")
            ax.legend(fontsize=7)
    fig.suptitle(f"Uncertainty-aware track margins: the kappa ablation ({table['seeds']} seeds; kappa 0 = the paper)")
    fig.tight_layout()
    save_figure(fig, out / "fig_kappa.png")


def _calibration_figure(out: Path, table: dict) -> None:
    """Reliability curves, the observed share of errors inside k sigma against the share a calibrated
    Gaussian gives. Top: per GP (one step) and for the horizon's last position, for each Table I row
    without the paper's inputs; learning solid, racing and test dashed. Bottom: AL's horizon
    positions at every step k of the horizon, per phase."""
    from matplotlib import colormaps

    fig, (top, bottom) = figure(2, 4, figsize=(19, 10))
    al = table["calibration"].get("AL", {})
    titles = [*(f"{gp}: one-step errors" for gp in GPS), "position at the horizon's end",
              *(f"AL, {phase}: position at horizon step k" for phase in al)]
    for ax, title in zip([*top, *bottom], titles):
        ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls=":", label="calibrated")
        ax.set(title=title, xlabel="expected share inside k sigma", ylabel="observed share", aspect="equal")
    for ax in bottom[len(al):]:
        ax.axis("off")

    def curve(ax, b, **style):
        if b:
            keys = list(b["coverage"])
            ax.plot([b["expected"][k] for k in keys], [b["coverage"][k] for k in keys], **style)

    for i, label in enumerate(MODEL_TYPES):
        for phase, c in table["calibration"].get(label, {}).items():
            style = dict(color=f"C{i}", ls="-" if phase == "learning" else "--", marker="o", ms=3)
            horizon = list(c["horizon"].values()) or [None]
            for ax, b in zip(top, [*(c["one_step"][gp] for gp in GPS), horizon[-1]]):
                curve(ax, b, label=f"{label}, {phase}", **style)
    for ax, c in zip(bottom, al.values()):
        for j, (k, b) in enumerate(c["horizon"].items()):
            curve(ax, b, color=colormaps["viridis"](j / max(len(c["horizon"]) - 1, 1)), marker="o", ms=3, label=f"k = {k}")
    for ax in [*top, *bottom]:
        if ax.lines:
            ax.legend(fontsize=7)
    fig.suptitle(f"Calibration of the learned models ({table['seeds']} seeds, pooled)")
    fig.tight_layout()
    save_figure(fig, out / "fig_calibration.png")


def make_figures(out: Path, table: dict) -> None:
    """fig_offline.png (paper Fig. 2) and fig_online.png (paper Fig. 3) from the seed-0 runs, then
    fig_kappa.png and fig_calibration.png from the table."""
    _seed0_figure(out, "fig_offline.png", "Offline learning (seed 0): race laps with the learned models (cf. paper Fig. 2)",
                  {"optimal experiment (OE)": "oed", "randomised experiment (RE)": "random"},
                  ("Offline learning, {label}: race on {track}\n{verdict}",) * 2, phases={"racing"})
    _seed0_figure(out, "fig_online.png", "Simultaneous learning and control (seed 0) (cf. paper Fig. 3)",
                  {"with active learning (AL)": "online-al", "without active learning (non-AL)": "online-noal"},
                  ("Online learning on upenn, {label}\n{verdict}{crashes}", "Testing on ucb, {label}\n{verdict}"))
    _kappa_figure(out, table)
    _calibration_figure(out, table)
