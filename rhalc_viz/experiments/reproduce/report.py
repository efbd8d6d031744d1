"""table.md: the tables of table.json as markdown, with the paper's numbers beside ours."""

from __future__ import annotations

from ..stats import GPS, METRICS
from ..text import cell_text, fmt, markdown_table, missing_section


def _quality(blocks: dict, paper: dict) -> list[str]:
    """Per label: our RMSE and MAE of each GP over the seeds, then the paper's row if it has one."""
    rows = []
    for label, b in blocks.items():
        rows.append([label, f"ours (n = {sum(v is not None for v in b['gp_x']['rmse']['per_seed'])})",
                     *(cell_text(b[gp][m]) for gp in GPS for m in METRICS)])
        if label in paper:
            rows.append([label, "paper", *(f"{v:.3f}" for v in paper[label].values())])
    return markdown_table("model | source | GP_x RMSE | GP_x MAE | GP_y RMSE | GP_y MAE | GP_θ RMSE | GP_θ MAE", rows)


def _safety(s: dict) -> list:
    """Runs with a crash, crashes while learning."""
    return [f"{s['runs_with_crash']}/{s['runs']}", s["crashes"]]


def _clearance(s: dict) -> str:
    return f"{fmt(s['min_clearance_median'])} / {fmt(s['min_clearance_min'])}"


def _coverage(block: dict | None) -> str:
    """Share (%) inside 1 / 2 / 3 sigma."""
    if not block:
        return "—"
    return " / ".join(f"{100 * block['coverage'][k]:.0f}" for k in ("1", "2", "3")) + f" (n {block['n']})"


def _calibration_rows(t: dict):
    for label, by_phase in t["calibration"].items():
        for phase, c in by_phase.items():
            horizon = list(c["horizon"].values()) or [None]
            bands = c.get("horizon_bands") or {"cells": 0}
            yield [label, phase, *(_coverage(c["one_step"][gp]) for gp in GPS), _coverage(horizon[0]),
                   _coverage(horizon[-1]), f"{bands['outside']} / {bands['cells']}" if bands["cells"] else "—"]


def _table_i(t: dict) -> list[str]:
    fresh = [[label, gp, fmt(f["in_loop_mean"], 4), fmt(f["fresh_mean"], 4), f"{f['within_10pct']}/{f['datasets']}",
              ", ".join(f"{s} ({r:.2f})" for s, r in f["worse_seeds"].items()) or "none"]
             for label, by_gp in t["fresh_fit"].items() for gp, f in by_gp.items() if f["datasets"]]
    return [
        "## Table I: model quality\n", *_quality(t["model_quality"], t["paper"]["table_I"]), "",
        "OE = oed, RE = random (25 initial points + 50 learning steps in a free 8 m box); "
        "AL = online-al, non-AL = online-noal (50 initial points + 100 learning steps on upenn). "
        "The GPs take the mid-step speed (v_k + v_k+1) / 2, which carries the acceleration held over the step; "
        "rows marked (paper inputs) take the paper's v_k. The grid has a = 0, where both are the same.\n",
        "## Calibration: prediction errors against the predicted uncertainty\n",
        "Share (%) of errors inside 1 / 2 / 3 predicted standard deviations, pooled over runs. One step: the "
        "observed increment against each GP's prediction at the applied inputs, before the GP saw it, noise "
        "included; a calibrated model gives 68 / 95 / 100. Horizon: the true car driven open loop with the "
        "plan's inputs against the predicted position and its first-order covariance, inside the 1 / 2 / 3 "
        "sigma ellipse; calibrated: 39 / 86 / 99. Runs' steps outside their band: the (run, horizon step) "
        "cells whose own 2-sigma share is outside its 99 % band, a binomial's widened by the steps' "
        "correlation (`coverage_band`; a few per cent for calibrated ellipses).\n",
        *markdown_table("model | phase | GP_x | GP_y | GP_θ | horizon step 1 | last horizon step | "
                        "runs' steps outside their band", _calibration_rows(t)),
        "", "fig_calibration.png: the reliability curves (observed against expected share at 0.5 .. 3 sigma).", "",
        f"## In-loop models against a fit from scratch ({t['fresh_fit_restarts']} fresh restarts)\n",
        "Table I RMSE of the models a run ends with against the best of a fresh fit to the same dataset "
        "(mean over datasets), and how many in-loop models are within 10 % of it.\n",
        *markdown_table("model | GP | in-loop | fresh | within 10 % | seeds over 10 % worse (ratio)", fresh), "",
    ]


def _races(t: dict) -> list[str]:
    races = [[label, track, r["completed"], r["crashed"], r["runs"] - r["completed"] - r["crashed"], r["runs"]]
             for label, tracks in t["races"].items() for track, r in tracks.items()]
    safety = [[label, *_safety(s), f"{s['runs_with_body_outside']}/{s['runs']}", s["steps_body_outside"], _clearance(s)]
              for label, s in t["learning_safety"].items() if s["runs"]]  # OE and RE learn in a free area
    return [
        "## Race laps\n",
        *markdown_table("model | track | completed | crashed | given up (stalled or at the time limit) | runs", races), "",
        "Offline models (OE, RE) race one lap from rest on each track. For AL / non-AL, `upenn` is the learning "
        "lap (a crash counts only in its racing part, after learning stops) and `ucb` is the test lap.\n",
        f"Safety while learning on the track (AL and non-AL; OE and RE learn in a free area), kappa {t['default_kappa']:g}. "
        "After a crash the car is put back on the centre line and goes on. Body outside: steps with part of the car "
        "beyond a border. Clearance: the car centre's distance from the nearer border, worst step of a run "
        "(negative = outside).\n",
        *markdown_table("model | runs with a crash | crashes | runs with the body outside | steps body outside "
                "| worst clearance (m), median / min", safety), "",
    ]


def _scp(t: dict) -> list[str]:
    rows = [[label, t["paper"]["scp_s"].get(label, "—"), fmt(s["median"], 1), fmt(s["p90"], 1),
             fmt(t["scp_ms_detail"][label]["median_of_run_p90"], 1), t["scp_ms_detail"][label]["samples"]]
            for label, s in t["scp_ms"].items()]
    return [
        "## SCP time per control step\n",
        "Ours: median and 90th percentile, across runs, of each run's median step time in that phase (ms). "
        "The paper reports a mean per step (s) on a 3.0 GHz i5 in Julia.\n",
        *markdown_table("phase | paper (s) | ours median (ms) | ours p90 across runs (ms) | median of per-run p90 (ms) | samples", rows),
        "", "The runner records SCP times per phase, not per track, so the offline race time pools UCB and UPenn "
        "(and OE and RE models).\n",
    ]


def _objectives(t: dict) -> list[str]:
    def laps(r):
        return f"{r['completed']} / {r['crashed']} / {r['runs']}"

    s = t["ablation_learning_safety"]
    rows = [[obj, laps(r["upenn"]), laps(r["ucb"]), f"{s[obj]['crashes']} ({s[obj]['runs_with_crash']}/{s[obj]['runs']})"]
            for obj, r in t["ablation_races"].items()]
    return [
        "## Objective ablation (online-al: learn on upenn with gamma 10, test on ucb)\n", *_quality(t["ablation"], {}), "",
        "logdet is the online-al run itself (the AL row of Table I). `none` keeps gamma 10 but drops the information "
        "term, so it optimises the same tracking objective as non-AL: equal numbers are expected.\n",
        *markdown_table("objective | upenn completed / crashed / runs | ucb completed / crashed / runs "
                "| crashes while learning (runs with one)", rows), "",
    ]


def _kappas(t: dict) -> list[str]:
    default = f"{t['default_kappa']:g}"
    entries = [(track, key, e) for track, by_kappa in t["kappa_ablation"].items() for key, e in by_kappa.items()]
    rows = [[track, key, arm, *_safety(a["safety"]), a["safety"]["steps_body_outside"], _clearance(a["safety"]),
             *(cell_text(a["quality"][gp]["rmse"]) for gp in GPS), fmt(a["learning_ms_median"], 1),
             fmt(a["learning_iterations_median"], 0)]
            for track, key, e in entries for arm, a in (("AL", e["AL"]), ("non-AL", e["non-AL"]))]
    cost = [(track, by_kappa["0"]["AL"]["learning_ms_median"], by_kappa[default]["AL"]["learning_ms_median"])
            for track, by_kappa in t["kappa_ablation"].items()]
    return [
        "## Safe active learning: the kappa ablation (not in the paper)\n",
        "Learning on each track (50 initial points, 100 learning steps, then the rest of the lap and a test lap on "
        "ucb) with the track borders of every horizon step moved inwards by kappa times the predicted position std "
        f"along the track normal; kappa 0 is the paper's formulation, {default} the default. "
        "AL = gamma 10, non-AL = gamma 0.\n",
        *markdown_table("track | kappa | arm | runs with a crash | crashes | steps body outside | worst clearance (m), median / min "
                "| GP_x RMSE | GP_y RMSE | GP_θ RMSE | SCP ms/step learning | iterations", rows), "",
        *(f"- Cost on {track}: AL's SCP step while learning, median over runs, {ours:.1f} ms at kappa {default} "
          f"vs {base:.1f} ms at kappa 0 ({ours / base - 1:+.0%})." for track, base, ours in cost if base and ours), "",
        "AL against non-AL at the same kappa (lower RMSE in the mean and in most paired seeds):\n",
        *(f"- {track}, kappa {key}: AL data {'better' if e['AL_vs_nonAL']['holds'] else 'not better on every GP'}: "
          f"{e['AL_vs_nonAL']['evidence']}." for track, key, e in entries), "",
    ]


def _claims(t: dict) -> list[str]:
    return ["## The paper's claims\n", *(
        f"- ({key.split('_')[0]}) {c['claim']}: {'**holds**' if c['holds'] else '**does not hold**'}. {c['evidence']}."
        for key, c in t["claims"].items()), ""]


def _walls(t: dict) -> list[str]:
    rows = [[name, *(fmt(w[k], 1) for k in ("median", "max", "cpu_median", "cpu_max")), w["runs"]]
            for name, w in t["wall_s"].items()]
    p, call = t["projection"], t.get("this_call")
    return [
        "## Wall time per run\n",
        *markdown_table("run | wall median (s) | wall max (s) | cpu median (s) | cpu max (s) | runs timed", rows), "",
        f"One seed of every run: {fmt(p['per_seed_all_variants_s'], 0)} s wall, {fmt(p['per_seed_all_variants_cpu_s'], 0)} "
        f"s cpu (sums of medians). Projected `--seeds 10 --jobs 2`: about {fmt(p['seeds10_jobs2_s'] / 60, 1)} min at "
        f"this call's load, {fmt(p['seeds10_jobs2_cpu_s'] / 60, 1)} min with two free cores (ideal split over the jobs). "
        + (f"This call: {call['runs_done']} runs in {fmt(call['wall_s'] / 60, 1)} min." if call else "") + "\n",
    ]


def render_markdown(t: dict) -> str:
    """table.md from the content of table.json."""
    intro = [f"# RHALC reproduction: {t['seeds']} seeds per scenario\n",
             "Each cell: mean over seeds [95 % interval]. Interval: " + t["interval"] + ". MAE is the maximum "
             "absolute error on the grid (as in the paper). Errors of the GP means against the true increments on "
             "the Table I grid (20 points per input).\n"]
    sections = (_table_i, _races, _scp, _objectives, _kappas, _claims, _walls)
    return "\n".join([*intro, *(line for section in sections for line in section(t)), *missing_section(t["missing"])])
