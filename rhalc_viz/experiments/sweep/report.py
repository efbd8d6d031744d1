"""What a sweep writes from its runs: sweep.json (every metric of every cell over the seeds, and paired
against its baseline cell, by the statistics of `stats.py`), sweep.md (the headline numbers: Table I
RMSE, safety while learning, SCP time, race laps; then every metric but the calibration's) and
fig_<axis>.png (Table I RMSE and SCP time against each axis, a line per combination of the others)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ...sim.metrics import RunMetrics
from ..run import figure, save_figure
from ..stats import GPS, T_INTERVAL, compare, paired, quality_block, safety_block, t_interval
from ..text import cell_text, fmt, markdown_table, missing_section
from .engine import StudyRuns
from .grid import value_text

SKIPPED = ("config", "seed")
"""Top-level keys of metrics.json that are not metrics (the run's configuration and seed)."""
COUNTS = ("inside", "expected")
"""Calibration counts and the Gaussian's shares; their coverage (the share inside) is kept."""
HEADLINE_SCP = ("scp.learning.step_ms_median", "scp.learning.iterations_median")
PANELS = tuple((f"model_quality.{gp}.rmse", f"{gp}: Table I RMSE") for gp in GPS) + (
    ("scp.learning.step_ms_median", "SCP time per learning step (ms, run median)"),)


def flatten(metrics: RunMetrics | None) -> dict[str, float | None]:
    """A run's metrics as {"model_quality.gp_x.rmse": value, ...}: every number (a bool as 0 / 1), named
    by the path of its field."""
    out: dict[str, float | None] = {}

    def walk(value, path: list[str]) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                if not (path == [] and k in SKIPPED) and k not in COUNTS:
                    walk(v, path + [str(k)])
        elif isinstance(value, bool):
            out[".".join(path)] = float(value)
        elif isinstance(value, (int, float)):
            out[".".join(path)] = float(value) if math.isfinite(value) else None
        elif value is None and path:
            out[".".join(path)] = None

    walk({} if metrics is None else metrics.to_dict(), [])
    return out


def metric_block(runs: list[RunMetrics | None]) -> dict:
    """{metric: {mean, lo, hi, per_seed}} over the seeds (per_seed aligned with them, None = missing)."""
    flat = [flatten(m) for m in runs]
    per_seed = {name: [f.get(name) for f in flat] for name in dict.fromkeys(k for f in flat for k in f)}
    return {name: {**t_interval(xs), "per_seed": xs} for name, xs in per_seed.items()}


def versus(a: dict, b: dict) -> dict:
    """Per metric of `a`: the paired difference a - b over the seeds both have (its mean and 95 %
    interval), and in how many of those seeds a is lower and higher."""
    out = {}
    for name in [n for n in a if n in b]:  # in a's order
        xs, ys = a[name]["per_seed"], b[name]["per_seed"]
        diffs = [x - y for x, y in zip(xs, ys) if x is not None and y is not None]
        (lower, pairs), (higher, _) = paired(xs, ys), paired(ys, xs)
        out[name] = {"diff": t_interval(diffs), "lower": lower, "higher": higher, "pairs": pairs}
    return out


def build_sweep_table(runs: StudyRuns) -> dict:
    """The content of sweep.json (but `this_call`) from the runs of a study."""
    study, m = runs.study, runs.metrics
    blocks = {c.name: metric_block(m[c.name]) for c in study.cells()}
    cells = []
    for cell in study.cells():
        ref = study.reference(cell).name
        own = ref == cell.name
        cells.append({
            "name": cell.name,
            "settings": cell.settings,
            "runs": sum(x is not None for x in m[cell.name]),
            "baseline": None if own else ref,
            "metrics": blocks[cell.name],
            "learning_safety": safety_block(m[cell.name]),
            "vs_baseline": None if own else versus(blocks[cell.name], blocks[ref]),
            "quality_vs_baseline": None if own else compare(quality_block(m[cell.name]), quality_block(m[ref]),
                                                            cell.name),
        })
    return {**study.describe(), "interval": T_INTERVAL, "cells": cells, "missing": runs.missing}


def _settings(t: dict, cell: dict) -> list[str]:
    return [value_text(cell["settings"][a]) for a in t["axes"]]


def _headline(cell: dict, metric: str, digits: int) -> str:
    """The metric's mean [95 %], and in how many seeds it is below the baseline cell's."""
    v = (cell["vs_baseline"] or {}).get(metric)
    return cell_text(cell["metrics"].get(metric), digits) + ("" if v is None else f" ({v['lower']}/{v['pairs']} lower)")


def _laps(cell: dict) -> str:
    """Race laps completed of the runs, per track."""
    counts = []
    for key, s in cell["metrics"].items():
        if key.startswith("races.") and key.endswith(".completed"):
            done = [x for x in s["per_seed"] if x is not None]
            counts.append(f"{key.split('.')[1]} {round(sum(done))}/{len(done)}")
    return ", ".join(sorted(counts)) or "—"


def _quality_section(t: dict) -> list[str]:
    rmse = [f"model_quality.{gp}.rmse" for gp in GPS]
    rows = [[*_settings(t, c), c["runs"], c["baseline"] or "itself", *(_headline(c, k, 4) for k in rmse)]
            for c in t["cells"]]
    return ["## Model quality: Table I RMSE\n",
            "Mean over seeds [95 % interval]; (k/n lower): seeds where the cell's RMSE is below its baseline "
            "cell's, of the seeds both have.\n",
            *markdown_table(" | ".join([*t["axes"], "runs", "baseline", *(f"{gp} RMSE" for gp in GPS)]), rows), ""]


def _safety_section(t: dict) -> list[str]:
    rows = []
    for c in t["cells"]:
        s = c["learning_safety"]
        crash = f"{s['runs_with_crash']}/{s['runs']}" if s["runs"] else "—"
        scp = (_headline(c, k, 1) for k in HEADLINE_SCP)
        rows.append([*_settings(t, c), crash, fmt(s["min_clearance_median"]), *scp, _laps(c)])
    head = " | ".join([*t["axes"], "runs with a learning crash", "worst clearance (m)", "SCP ms / step",
                       "SCP iterations", "laps completed"])
    return ["## Safety while learning, SCP time, race laps\n",
            "Runs with a crash while learning; the worst clearance of the car's centre from a border (median over "
            "runs; negative = outside); each run's median SCP time and iterations per learning step (mean over "
            "seeds); race laps completed per track.\n", *markdown_table(head, rows), ""]


def _all_metrics_section(t: dict) -> list[str]:
    out = ["## Every metric\n",
           "Per cell: mean [95 % interval] over seeds, and against the baseline cell the paired difference "
           "(cell - baseline) [95 % interval] and the seeds where the cell is lower / higher. The calibration "
           "coverages are in sweep.json.\n"]
    for c in t["cells"]:
        rows = []
        for name, s in c["metrics"].items():
            if not name.startswith("calibration."):
                v = (c["vs_baseline"] or {}).get(name)
                vs = ["", ""] if v is None else [cell_text(v["diff"], 4), f"{v['lower']} / {v['higher']} / {v['pairs']}"]
                rows.append([name, cell_text(s, 4), *vs])
        out += [f"### {c['name']} ({c['runs']} runs; baseline {c['baseline'] or 'itself'})\n",
                *markdown_table("metric | mean [95 %] | minus baseline [95 %] | lower / higher / pairs", rows), ""]
    return out


def render_sweep_markdown(t: dict) -> str:
    """sweep.md from the content of sweep.json."""
    fixed = ", ".join(f"{k} = {value_text(v)}" for k, v in t["fixed"].items()) or "none (the run defaults)"
    base = ", ".join(f"{k} = {value_text(v)}" for k, v in t["baseline"].items())
    intro = [f"# Sweep: {' x '.join(f'{a} ({len(v)})' for a, v in t['axes'].items())}, {t['seeds']} seeds\n",
             f"Fixed settings: {fixed}. Baseline: {base} (each cell is compared with the cell of these values and "
             f"its own on the other axes). Interval: {t['interval']}.\n"]
    sections = (intro, _quality_section(t), _safety_section(t), missing_section(t["missing"]), _all_metrics_section(t))
    return "\n".join(line for section in sections for line in section)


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


def make_axis_figures(out: Path, t: dict) -> None:
    """fig_<axis>.png for every axis of sweep.json's content `t`."""
    for axis, values in t["axes"].items():
        numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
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
        save_figure(fig, Path(out) / f"fig_{axis.replace('.', '_')}.png")
