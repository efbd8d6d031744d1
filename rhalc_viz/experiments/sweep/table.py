"""sweep.json: every metric of every cell over the seeds (mean and 95 % interval), and paired
comparisons of each cell with its baseline cell, from the statistics in `stats.py`."""

from __future__ import annotations

import math

from ...sim.metrics import RunMetrics
from ..stats import T_INTERVAL, compare, paired, quality_block, safety_block, t_interval
from .grid import Cell, Study

SKIPPED = ("config", "seed")
"""Top-level keys of metrics.json that are not metrics (the run's configuration and seed)."""
COUNTS = ("inside", "expected")
"""Calibration counts and the Gaussian's shares; their coverage (the share inside) is kept."""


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
    names = list(dict.fromkeys(k for f in flat for k in f))
    out = {}
    for name in names:
        per_seed = [f.get(name) for f in flat]
        out[name] = {**t_interval(per_seed), "per_seed": per_seed}
    return out


def versus(a: dict, b: dict) -> dict:
    """Per metric of `a`: the paired difference a - b over the seeds both have (its mean and 95 %
    interval), and in how many of those seeds a is lower and higher."""
    out = {}
    for name, sa in a.items():
        if name not in b:
            continue
        xs, ys = sa["per_seed"], b[name]["per_seed"]
        diffs = [x - y for x, y in zip(xs, ys) if x is not None and y is not None]
        lower, higher = paired(xs, ys), paired(ys, xs)
        out[name] = {"diff": t_interval(diffs), "lower": lower.wins, "higher": higher.wins, "pairs": lower.pairs}
    return out


def build_sweep_table(study: Study, runs: dict[str, list[dict | None]], missing: list[dict]) -> dict:
    """The content of sweep.json from each cell's per-seed metrics (cell name -> list, None = missing)."""
    cells = study.cells()
    blocks = {c.name: metric_block(runs[c.name]) for c in cells}
    quality = {c.name: quality_block(runs[c.name]) for c in cells}
    out_cells = []
    for cell in cells:
        ref: Cell = study.reference(cell)
        entry = {
            "name": cell.name,
            "settings": cell.settings,
            "runs": sum(m is not None for m in runs[cell.name]),
            "baseline": None if ref.name == cell.name else ref.name,
            "metrics": blocks[cell.name],
            "learning_safety": safety_block(runs[cell.name]),
            "vs_baseline": None,
            "quality_vs_baseline": None,
        }
        if ref.name != cell.name:
            entry["vs_baseline"] = versus(blocks[cell.name], blocks[ref.name])
            entry["quality_vs_baseline"] = compare(quality[cell.name], quality[ref.name], cell.name, ref.name).as_dict()
        out_cells.append(entry)
    return {**study.describe(), "interval": T_INTERVAL, "cells": out_cells, "missing": missing}
