"""Statistics over seeds: the t-interval of the mean, the blocks the tables are made of (model
quality, safety while learning, SCP time, calibration, in-loop against fresh fits), and paired
comparisons between two sets of runs. Shared by `sweep` (sweep.json), `reproduce` (table.json) and
`bench` (its rows' percentiles)."""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping

from ..models.calibration import pooled
from ..models.dynamics import GP_NAMES
from ..sim.metrics import ModelError, RunMetrics
from ..sim.scenarios import PHASE_NAMES
from .text import fmt

GPS = GP_NAMES
"""The three GPs, in the order of the tables' columns."""
METRICS = ("rmse", "mae")
"""The Table I errors of each GP: root mean square and maximum absolute error on the grid."""

T_INTERVAL = "95 % t-interval of the mean over seeds: mean +- t(0.975, n-1) * sd / sqrt(n)"
CALIBRATION_PHASES = tuple(phase for phase in PHASE_NAMES if phase != "initial")
"""The phases the controller drives (the initial one has no plans to grade)."""


def t_interval(values) -> dict:
    """{"mean", "lo", "hi"}: the 95 % t-interval of the mean of the non-missing values
    (lo = hi = None with fewer than two values; all None with none)."""
    from scipy import stats

    xs = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    n = len(xs)
    if n == 0:
        return {"mean": None, "lo": None, "hi": None}
    mean = sum(xs) / n
    if n < 2:
        return {"mean": mean, "lo": None, "hi": None}
    sd = math.sqrt(sum((x - mean) ** 2 for x in xs) / (n - 1))
    half = float(stats.t.ppf(0.975, n - 1)) * sd / math.sqrt(n)
    return {"mean": mean, "lo": mean - half, "hi": mean + half}


def percentile(xs, q: float) -> float | None:
    """The q-th percentile of the finite values of xs (None and NaN left out); None without any."""
    import numpy as np

    xs = [float(x) for x in xs if x is not None and math.isfinite(float(x))]
    return float(np.percentile(xs, q)) if xs else None


def quality_value(quality: Mapping[str, ModelError] | None, gp: str, metric: str) -> float | None:
    """One GP's Table I error from a run's `model_quality` (None if the run or the number is missing)."""
    error = None if quality is None else quality.get(gp)
    v = None if error is None else getattr(error, metric)
    return None if v is None or not math.isfinite(float(v)) else float(v)


def quality_block(metrics: list[RunMetrics | None]) -> dict:
    """{gp: {rmse|mae: {mean, lo, hi, per_seed}}}; per_seed is aligned with the seeds (None = missing)."""
    per_seed = {(gp, k): [quality_value(m and m.model_quality, gp, k) for m in metrics] for gp in GPS for k in METRICS}
    return {gp: {k: {**t_interval(per_seed[gp, k]), "per_seed": per_seed[gp, k]} for k in METRICS} for gp in GPS}


def safety_block(ms: list) -> dict:
    """The learning phase's safety over runs: crashes (the car's centre left the track; it is put
    back on the centre line), steps with part of the body beyond a border, and the worst clearance
    (distance of the centre from the nearer border; negative = outside)."""
    learning = [None if m is None else m.safety.get("learning") for m in ms]  # None: no learning phase's counts
    keys = ("crashes", "steps_body_outside", "min_clearance")
    per_seed = {key: [None if st is None else getattr(st, key) for st in learning] for key in keys}
    crashes, body, clearance = ([x for x in per_seed[key] if x is not None] for key in keys)
    return {
        "crashes": sum(crashes), "runs_with_crash": sum(c > 0 for c in crashes), "runs": len(crashes),
        "steps_body_outside": sum(body), "runs_with_body_outside": sum(b > 0 for b in body),
        "min_clearance_median": percentile(clearance, 50), "min_clearance_min": min(clearance) if clearance else None,
        "per_seed": per_seed,
    }


def scp_median(ms: list, phase: str, key: str = "step_ms_median") -> float | None:
    """Median across runs of each run's median SCP time (or iterations) in `phase`."""
    return percentile([getattr(m.scp[phase], key) for m in ms if m is not None and phase in m.scp], 50)


def race_counts(ms: list, tracks) -> dict:
    """{track: {completed, crashed, runs}} of the race laps."""
    out = {}
    for track in tracks:
        rs = [m.races[track] for m in ms if m is not None and track in m.races]
        out[track] = {"completed": sum(r.completed for r in rs), "crashed": sum(r.crashed for r in rs),
                      "runs": len(rs)}
    return out


def calibration_block(ms: list) -> dict:
    """The runs' calibration counts pooled: {phase: {"one_step": {gp: coverage}, "horizon": {k: coverage},
    "horizon_bands": {"cells", "outside"}}} (`rhalc_viz.models.calibration.pooled`), for the phases the
    runs have; horizon_bands counts the (run, k) cells whose 2-sigma share is outside its own band
    (`CoverageCounts.band`; runs recorded before it are left out)."""
    out = {}
    for phase in CALIBRATION_PHASES:
        cals = [dataclasses.asdict(m.calibration[phase]) for m in ms if m is not None and phase in m.calibration]
        if cals:
            steps = sorted({k for c in cals for k in c["horizon"]}, key=int)
            bands = [b["band"] for c in cals for b in c["horizon"].values() if b.get("band")]
            out[phase] = {"one_step": {gp: pooled([c["one_step"].get(gp) for c in cals]) for gp in GPS},
                          "horizon": {k: pooled([c["horizon"].get(k) for c in cals]) for k in steps},
                          "horizon_bands": {"cells": len(bands), "outside": sum(not b["holds"] for b in bands)}}
    return out


def fresh_fit_block(ms: list, fresh: list) -> dict:
    """Per GP: the in-loop final models' Table I RMSE against a fit from scratch to the same dataset
    (`FRESH_FIT_RESTARTS` fresh restarts), and the seeds where the in-loop model is over 10 % worse."""
    out = {}
    for gp in GPS:
        pairs = [(s, a, b) for s, (m, f) in enumerate(zip(ms, fresh))
                 for a, b in [(quality_value(m and m.model_quality, gp, "rmse"), quality_value(f, gp, "rmse"))]
                 if a is not None and b is not None]
        out[gp] = {
            "datasets": len(pairs),
            "in_loop_mean": t_interval([a for _, a, _ in pairs])["mean"],
            "fresh_mean": t_interval([b for _, _, b in pairs])["mean"],
            "within_10pct": sum(a <= 1.1 * b for _, a, b in pairs),
            "worse_seeds": {s: a / b for s, a, b in pairs if a > 1.1 * b},
        }
    return out


def paired(a: list, b: list) -> tuple[int, int]:
    """(seeds where a < b, seeds where both exist)."""
    pairs = [(x, y) for x, y in zip(a, b) if x is not None and y is not None]
    return sum(x < y for x, y in pairs), len(pairs)


def compare(a: dict, b: dict, name_a: str) -> dict:
    """Whether quality block a is more accurate than b (lower mean RMSE on every GP and lower in most
    paired seeds): {"holds", "evidence" (a part per GP), "data" (per GP: mean_a, mean_b, wins, pairs, holds)}."""
    ok, parts, data = True, [], {}
    for gp in GPS:
        ma, mb = a[gp]["rmse"]["mean"], b[gp]["rmse"]["mean"]
        wins, pairs = paired(a[gp]["rmse"]["per_seed"], b[gp]["rmse"]["per_seed"])
        good = ma is not None and mb is not None and ma < mb and pairs > 0 and wins > pairs / 2
        ok &= good
        parts.append(f"{gp}: mean RMSE {fmt(ma)} vs {fmt(mb)}, {name_a} lower in {wins}/{pairs} seeds")
        data[gp] = {"mean_a": ma, "mean_b": mb, "wins": wins, "pairs": pairs, "holds": good}
    return {"holds": ok, "evidence": "; ".join(parts), "data": data}
