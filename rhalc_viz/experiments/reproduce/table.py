"""table.json: the tables built from every run's metrics (Table I, races, safety, calibration, SCP
time, the objective and kappa ablations, wall time), the paper's numbers and the claims."""

from __future__ import annotations

from pathlib import Path

from ...control import DEFAULT_KAPPA
from ...files import read_json
from ...sim.metrics import ModelError
from ..stats import (GPS, METRICS, T_INTERVAL, calibration_block, compare, fresh_fit_block, percentile, quality_block,
                     race_counts, safety_block, scp_median)
from ..sweep.engine import StudyRuns, read_wall
from .claims import claims
from .study import (ABLATION, FRESH_FIT_RESTARTS, MODEL_TYPES, TRACKS, TABLE_I, kappa_list,
                    safety_variant)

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


def _kappa_ablation(by_name: dict, kappas: list[float]) -> dict:
    """{track: {kappa: {kappa, AL, non-AL, AL_vs_nonAL}}} for the online runs of the kappa ablation."""
    def arm(ms):
        return {"safety": safety_block(ms), "quality": quality_block(ms),
                "learning_ms_median": scp_median(ms, "learning"),
                "learning_iterations_median": scp_median(ms, "learning", "iterations_median")}

    out = {track: {} for track in TRACKS}
    for track in TRACKS:
        for kappa in kappas:
            al, nal = (arm(by_name[safety_variant(sc, track, kappa).name]) for sc in ("online-al", "online-noal"))
            out[track][f"{kappa:g}"] = {"kappa": kappa, "AL": al, "non-AL": nal,
                                        "AL_vs_nonAL": compare(al["quality"], nal["quality"], "AL")}
    return out


def _scp_blocks(by_name: dict) -> dict:
    """Per SCP_PHASES row: median and 90th percentile across runs of each run's median step time."""
    scp_ms, scp_detail = {}, {}
    for label, sources, _paper in SCP_PHASES:
        stats = [m.scp[phase] for name, phase in sources for m in by_name[name] if m is not None and phase in m.scp]
        medians = [st.step_ms_median for st in stats]
        scp_ms[label] = {"median": percentile(medians, 50), "p90": percentile(medians, 90)}
        scp_detail[label] = {"samples": len(medians),
                             "median_of_run_p90": percentile([st.step_ms_p90 for st in stats], 50)}
    return {"scp_ms": scp_ms, "scp_ms_detail": scp_detail}


def _wall_blocks(folders: dict) -> dict:
    """Wall and cpu time per variant (its runs' wall.json), and what K seeds on J jobs would take."""
    wall = {}
    for name, runs in folders.items():
        walls = [read_wall(run) for run in runs]
        w, c = ([x[k] for x in walls if x[k] is not None] for k in ("wall_s", "cpu_s"))
        wall[name] = {"median": percentile(w, 50), "max": max(w) if w else None, "runs": len(w),
                      "cpu_median": percentile(c, 50), "cpu_max": max(c) if c else None}
    per_seed_cost, per_seed_cpu = (sum(w[k] for w in wall.values() if w[k] is not None)
                                   for k in ("median", "cpu_median"))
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


def _fresh_quality(run: Path) -> dict[str, ModelError] | None:
    """The model quality of a run's fresh_fit.json (None if it is missing)."""
    values = read_json(run / "fresh_fit.json")
    if not isinstance(values, dict) or "model_quality" not in values:
        return None
    return {gp: ModelError(**e) for gp, e in values["model_quality"].items()}


def build_table(runs: StudyRuns, kappas) -> dict:
    """The content of table.json from the runs of `reproduce_study(seeds, kappas)`."""
    m = runs.metrics
    table = {
        "seeds": runs.study.seeds,
        "interval": T_INTERVAL,
        "model_quality": {label: quality_block(m[name]) for label, name in TABLE_I.items()},
        "races": {label: race_counts(m[sc], TRACKS) for label, sc in MODEL_TYPES.items()},
        "learning_safety": {label: safety_block(m[sc]) for label, sc in MODEL_TYPES.items()},
        "calibration": {label: calibration_block(m[name]) for label, name in TABLE_I.items()},
        "fresh_fit": {label: fresh_fit_block(m[name], [_fresh_quality(run) for run in runs.folders[name]])
                      for label, name in TABLE_I.items()},
        "fresh_fit_restarts": FRESH_FIT_RESTARTS,
        **_scp_blocks(m),
        "ablation": {obj: quality_block(m[name]) for obj, name in ABLATION.items()},
        "ablation_races": {obj: race_counts(m[name], TRACKS) for obj, name in ABLATION.items()},
        "ablation_learning_safety": {obj: safety_block(m[name]) for obj, name in ABLATION.items()},
        "default_kappa": DEFAULT_KAPPA,
        "kappa_ablation": _kappa_ablation(m, kappa_list(kappas)),
        **_wall_blocks(runs.folders),
        "missing": runs.missing,
        "paper": {"table_I": {label: dict(zip([f"{gp}.{e}" for gp in GPS for e in METRICS], v))
                              for label, v in PAPER_TABLE_I.items()},
                  "scp_s": {label: p for label, _, p in SCP_PHASES if p is not None}},
    }
    table["claims"] = claims(table)
    return table
