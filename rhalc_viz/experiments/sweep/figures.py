"""A figure per swept axis (fig_<axis>.png): Table I RMSE of each GP and the SCP time per learning
step against the axis's values, one line per combination of the other axes, with 95 % intervals."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..run import figure, save_figure
from ..stats import GPS
from .grid import value_text

PANELS = tuple((f"model_quality.{gp}.rmse", f"{gp}: Table I RMSE") for gp in GPS) + (
    ("scp.learning.step_ms_median", "SCP time per learning step (ms, run median)"),)


def _numeric(values: list) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def _series(t: dict, axis: str, metric: str) -> dict[str, tuple[list, list, list]]:
    """Per combination of the other axes (its label): the axis values, means and interval half-widths."""
    out: dict[str, tuple[list, list, list]] = {}
    for c in t["cells"]:
        others = ", ".join(f"{k} {value_text(v)}" for k, v in c["settings"].items() if k != axis) or "all runs"
        s = c["metrics"].get(metric) or {"mean": None, "lo": None, "hi": None}
        xs, means, errs = out.setdefault(others, ([], [], []))
        xs.append(c["settings"][axis])
        means.append(np.nan if s["mean"] is None else s["mean"])
        errs.append([0.0 if s["lo"] is None else s["mean"] - s["lo"], 0.0 if s["hi"] is None else s["hi"] - s["mean"]])
    return out


def make_axis_figures(out: Path, t: dict) -> list[Path]:
    """fig_<axis>.png for every axis of sweep.json's content `t`; returns the paths."""
    paths = []
    for axis, values in t["axes"].items():
        numeric = _numeric(values)
        fig, axes = figure(1, len(PANELS), figsize=(4.6 * len(PANELS), 4.2))
        for ax, (metric, title) in zip(axes[0], PANELS):
            for i, (label, (xs, means, errs)) in enumerate(_series(t, axis, metric).items()):
                pos = np.array(xs, float) if numeric else np.array([values.index(x) for x in xs], float)
                pos = pos + (0 if numeric else 0.06 * (i - 0.5))  # categorical: lines side by side
                ax.errorbar(pos, means, yerr=np.array(errs).T, marker="o", ms=4, capsize=3, label=label)
            if not numeric:
                ax.set_xticks(range(len(values)), [value_text(v) for v in values])
            ax.set_title(title, fontsize=10)
            ax.set_xlabel(axis)
        axes[0][0].legend(fontsize=7)
        fig.suptitle(f"{axis}: mean over {t['seeds']} seeds, 95 % intervals")
        fig.tight_layout()
        path = Path(out) / f"fig_{axis.replace('.', '_')}.png"
        save_figure(fig, path)
        paths.append(path)
    return paths
