"""table.json: the tables built from every run's metrics (Table I, races, safety, calibration, SCP
time, the objective and kappa ablations, wall time), the paper's numbers and the claims."""

from __future__ import annotations

from ...control import DEFAULT_KAPPA
from ..stats import (
    T_INTERVAL,
    calibration_block,
    compare,
    fresh_fit_block,
    percentile,
    quality_block,
    race_counts,
    safety_block,
    scp_median,
)
from .claims import claims
from .study import (
    ABLATION,
    FRESH_FIT_RESTARTS,
    MODEL_TYPES,
    SAFETY_TRACKS,
    TABLE_I,
    TRACKS,
    kappa_list,
    safety_variant,
)

PAPER_TABLE_I = {
    "OE": (0.050, 0.151, 0.058, 0.189, 0.006, 0.017),
    "RE": (0.139, 0.443, 0.084, 0.397, 0.020, 0.046),
    "AL": (0.036, 0.192, 0.041, 0.161, 0.015, 0.070),
    "non-AL": (0.063, 0.296, 0.114, 0.498, 0.038, 0.238),
}
"""Paper Table I, in the order x RMSE, x MAE, y RMSE, y MAE, theta RMSE, theta MAE."""
SCP_PHASES = (
    # label, [(scenario variant name, metrics phase)], paper seconds (mean per step) or None
    ("OED learning", [("oed", "learning")], "0.069"),
    ("race, offline models (UCB + UPenn pooled)", [("oed", "racing"), ("random", "racing")], "0.041 (UCB) / 0.040 (UPenn)"),
    ("online learning, AL", [("online-al", "learning")], "0.104"),
    ("control, online (racing rest of UPenn lap + UCB test lap)",
     [("online-al", "racing"), ("online-al", "test"), ("online-noal", "racing"), ("online-noal", "test")], "0.058"),
    ("online learning, non-AL (gamma 0)", [("online-noal", "learning")], None),
    ("online learning, AL objective marginal", [("online-al-marginal", "learning")], None),
    ("online learning, AL objective variance", [("online-al-variance", "learning")], None),
)
"""The SCP time rows: which runs' phases each pools, and the paper's number."""
# With no information term gamma weighs nothing: online-al with objective none *is* online-noal
# (the same configuration, bit for bit), so that run is not repeated.
_ABLATION_RUNS = {obj: {"logdet": "online-al", "none": "online-noal"}.get(obj, f"online-al-{obj}") for obj in ABLATION}
"""Objective of the ablation -> variant name."""


def kappa_ablation(by_name: dict, kappas) -> dict:
    """{track: {kappa: {AL, non-AL, AL_vs_nonAL}}} for the online runs of the kappa ablation."""
    out = {}
    for track in SAFETY_TRACKS:
        out[track] = {}
        for kappa in kappas:
            arms = {label: by_name[safety_variant(sc, track, kappa).name]
                    for label, sc in (("AL", "online-al"), ("non-AL", "online-noal"))}
            entry = {"kappa": kappa}
            for label, ms in arms.items():
                entry[label] = {"safety": safety_block(ms), "quality": quality_block(ms),
                                "learning_ms_median": scp_median(ms, "learning"),
                                "learning_iterations_median": scp_median(ms, "learning", "iterations_median")}
            entry["AL_vs_nonAL"] = compare(entry["AL"]["quality"], entry["non-AL"]["quality"], "AL", "non-AL").as_dict()
            out[track][f"{kappa:g}"] = entry
    return out


def _model_blocks(by_name: dict, fresh: dict, seeds: int) -> dict:
    return {
        "model_quality": {label: quality_block(by_name[name]) for label, name in TABLE_I.items()},
        "races": {label: race_counts(by_name[sc], TRACKS[sc]) for label, sc in MODEL_TYPES.items()},
        "learning_safety": {label: safety_block(by_name[sc]) for label, sc in MODEL_TYPES.items()},
        "calibration": {label: calibration_block(by_name[name]) for label, name in TABLE_I.items()},
        "fresh_fit": {label: fresh_fit_block(by_name[name], fresh.get(name, [None] * seeds))
                      for label, name in TABLE_I.items()},
        "fresh_fit_restarts": FRESH_FIT_RESTARTS,
    }


def _scp_blocks(by_name: dict) -> dict:
    """Per SCP_PHASES row: median and 90th percentile across runs of each run's median step time."""
    scp_ms, scp_detail = {}, {}
    for label, sources, _paper in SCP_PHASES:
        medians, p90s = [], []
        for name, phase in sources:
            stats = [m.scp[phase] for m in by_name.get(name, []) if m is not None and phase in m.scp]
            medians += [st.step_ms_median for st in stats]
            p90s += [st.step_ms_p90 for st in stats]
        scp_ms[label] = {"median": percentile(medians, 50), "p90": percentile(medians, 90)}
        scp_detail[label] = {"samples": len(medians), "median_of_run_p90": percentile(p90s, 50)}
    return {"scp_ms": scp_ms, "scp_ms_detail": scp_detail}


def _ablation_blocks(by_name: dict) -> dict:
    return {
        "ablation": {obj: quality_block(by_name[n]) for obj, n in _ABLATION_RUNS.items()},
        "ablation_races": {obj: race_counts(by_name[n], ("upenn", "ucb")) for obj, n in _ABLATION_RUNS.items()},
        "ablation_learning_safety": {obj: safety_block(by_name[n]) for obj, n in _ABLATION_RUNS.items()},
    }


def _wall_blocks(walls: dict) -> dict:
    """Wall and cpu time per variant, and what K seeds on J jobs would take."""
    wall = {}
    for name, ws in walls.items():
        w = [x["wall_s"] for x in ws if x["wall_s"] is not None]
        c = [x["cpu_s"] for x in ws if x["cpu_s"] is not None]
        wall[name] = {"median": percentile(w, 50), "max": max(w) if w else None, "runs": len(w),
                      "cpu_median": percentile(c, 50), "cpu_max": max(c) if c else None}
    per_seed_cost = sum(w["median"] for w in wall.values() if w["median"] is not None)
    per_seed_cpu = sum(w["cpu_median"] for w in wall.values() if w["cpu_median"] is not None)
    return {
        "wall_s": wall,
        "projection": {
            "per_seed_all_variants_s": per_seed_cost,
            "per_seed_all_variants_cpu_s": per_seed_cpu,
            "note": "sum over variants of the median wall (cpu) time per run; total for K seeds and J jobs "
                    "~ K * this / J. Wall time includes waiting for a core when the machine is shared; "
                    "cpu time is what the runs would take with J free cores.",
            "seeds10_jobs2_s": 10 * per_seed_cost / 2,
            "seeds10_jobs2_cpu_s": 10 * per_seed_cpu / 2,
        },
    }


def _paper() -> dict:
    names = ["gp_x.rmse", "gp_x.mae", "gp_y.rmse", "gp_y.mae", "gp_theta.rmse", "gp_theta.mae"]
    return {"table_I": {k: dict(zip(names, v)) for k, v in PAPER_TABLE_I.items()},
            "scp_s": {label: p for label, _s, p in SCP_PHASES if p is not None}}


def build_table(by_name: dict, walls: dict, seeds: int, jobs: int, missing: list, kappas=(0.0, DEFAULT_KAPPA),
                fresh: dict | None = None) -> dict:
    """The content of table.json from each variant's per-seed metrics (`by_name`: variant name ->
    list, None = missing run), wall times and fresh fits (`fresh`: variant name -> per-seed model
    quality)."""
    table = {
        "seeds": seeds,
        "interval": T_INTERVAL,
        **_model_blocks(by_name, fresh or {}, seeds),
        **_scp_blocks(by_name),
        **_ablation_blocks(by_name),
        "default_kappa": DEFAULT_KAPPA,
        "kappa_ablation": kappa_ablation(by_name, kappa_list(kappas)),
        **_wall_blocks(walls),
        "missing": missing,
        "paper": _paper(),
    }
    table["claims"] = claims(table)
    return table
