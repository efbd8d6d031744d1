"""table.md: the tables of table.json as markdown, with the paper's numbers beside ours."""

from __future__ import annotations

from ..text import cell_text, fmt, missing_section
from .study import GPS, METRICS
from .table import PAPER_TABLE_I, SCP_PHASES


def _n(block: dict) -> int:
    return sum(v is not None for v in block["gp_x"]["rmse"]["per_seed"])


def _safety_rows(blocks: dict) -> list[str]:
    rows = ["| model | runs with a crash | crashes | runs with the body outside | steps body outside "
            "| worst clearance (m), median / min |", "|---|---|---|---|---|---|"]
    for label, c in blocks.items():
        if not c["runs"]:  # OE and RE learn in a free area
            continue
        rows.append(f"| {label} | {c['runs_with_crash']}/{c['runs']} | {c['crashes']} | {c['runs_with_body_outside']}/{c['runs']} "
                    f"| {c['steps_body_outside']} | {fmt(c['min_clearance_median'])} / {fmt(c['min_clearance_min'])} |")
    return rows


def _quality_rows(blocks: dict, paper: dict | None) -> list[str]:
    head = "| model | source | GP_x RMSE | GP_x MAE | GP_y RMSE | GP_y MAE | GP_θ RMSE | GP_θ MAE |"
    rows = [head, "|" + "---|" * 8]
    for label, block in blocks.items():
        cells = [cell_text(block[gp][m]) for gp in GPS for m in METRICS]
        rows.append(f"| {label} | ours (n = {_n(block)}) | " + " | ".join(cells) + " |")
        if paper is not None and label in paper:
            rows.append(f"| {label} | paper | " + " | ".join(f"{v:.3f}" for v in paper[label]) + " |")
    return rows


def _coverage_cells(block: dict | None, keys=("1", "2", "3")) -> str:
    if not block:
        return "—"
    return " / ".join(f"{100 * block['coverage'][k]:.0f}" for k in keys) + f" (n {block['n']})"


def _calibration_section(t: dict) -> list[str]:
    rows = ["## Calibration: prediction errors against the predicted uncertainty\n",
            "Share (%) of errors inside 1 / 2 / 3 predicted standard deviations, pooled over runs. One step: the "
            "observed increment against each GP's prediction at the applied inputs, before the GP saw it, noise "
            "included; a calibrated model gives 68 / 95 / 100. Horizon: the true car driven open loop with the "
            "plan's inputs against the predicted position and its first-order covariance, inside the 1 / 2 / 3 "
            "sigma ellipse; calibrated: 39 / 86 / 99.\n",
            "| model | phase | GP_x | GP_y | GP_θ | horizon step 1 | last horizon step |", "|---|---|---|---|---|---|---|"]
    for label, by_phase in t["calibration"].items():
        for phase, c in by_phase.items():
            steps = list(c["horizon"])
            first, last = (c["horizon"][steps[0]], c["horizon"][steps[-1]]) if steps else (None, None)
            rows.append(f"| {label} | {phase} | " + " | ".join(_coverage_cells(c["one_step"][gp]) for gp in GPS)
                        + f" | {_coverage_cells(first)} | {_coverage_cells(last)} |")
    rows += ["", "fig_calibration.png: the reliability curves (observed against expected share at 0.5 .. 3 sigma).", ""]
    return rows


def _fresh_fit_section(t: dict) -> list[str]:
    rows = [f"## In-loop models against a fit from scratch ({t['fresh_fit_restarts']} fresh restarts)\n",
            "Table I RMSE of the models a run ends with against the best of a fresh fit to the same dataset "
            "(mean over datasets), and how many in-loop models are within 10 % of it.\n",
            "| model | GP | in-loop | fresh | within 10 % | seeds over 10 % worse (ratio) |", "|---|---|---|---|---|---|"]
    for label, by_gp in t["fresh_fit"].items():
        for gp, f in by_gp.items():
            if f["datasets"]:
                worse = ", ".join(f"{s} ({r:.2f})" for s, r in f["worse_seeds"].items()) or "none"
                rows.append(f"| {label} | {gp} | {fmt(f['in_loop_mean'], 4)} | {fmt(f['fresh_mean'], 4)} | "
                            f"{f['within_10pct']}/{f['datasets']} | {worse} |")
    rows.append("")
    return rows


def _intro(t: dict) -> list[str]:
    """The title and how to read a cell."""
    L: list[str] = []
    add = L.append
    add(f"# RHALC reproduction: {t['seeds']} seeds per scenario\n")
    add("Each cell: mean over seeds [95 % interval]. Interval: " + t["interval"] + ". "
        "MAE is the maximum absolute error on the grid (as in the paper). Errors of the GP means against the "
        "true increments on the Table I grid (20 points per input).\n")
    return L


def _table_i_section(t: dict) -> list[str]:
    """Table I with the paper's rows, then calibration and the fresh fits."""
    L: list[str] = []
    add = L.append
    add("## Table I: model quality\n")
    L.extend(_quality_rows(t["model_quality"], PAPER_TABLE_I))
    add("")
    add("OE = oed, RE = random (25 initial points + 50 learning steps in a free 8 m box); "
        "AL = online-al, non-AL = online-noal (50 initial points + 100 learning steps on upenn). "
        "The GPs take the mid-step speed (v_k + v_k+1) / 2, which carries the acceleration held over the step; "
        "rows marked (paper inputs) take the paper's v_k. The grid has a = 0, where both are the same.\n")
    L.extend(_calibration_section(t))
    L.extend(_fresh_fit_section(t))
    return L


def _races_section(t: dict) -> list[str]:
    """Race laps and the safety while learning."""
    L: list[str] = []
    add = L.append
    add("## Race laps\n")
    add("| model | track | completed | crashed | given up (stalled or at the time limit) | runs |")
    add("|---|---|---|---|---|---|")
    for label, tracks in t["races"].items():
        for track, r in tracks.items():
            add(f"| {label} | {track} | {r['completed']} | {r['crashed']} | {r['runs'] - r['completed'] - r['crashed']} | {r['runs']} |")
    add("")
    add("Offline models (OE, RE) race one lap from rest on each track. For AL / non-AL, `upenn` is the learning "
        "lap (a crash counts only in its racing part, after learning stops) and `ucb` is the test lap.\n")
    add(f"Safety while learning on the track (AL and non-AL; OE and RE learn in a free area), kappa {t['default_kappa']:g}. "
        "After a crash the car is put back on the centre line and goes on. Body outside: steps with part of the car beyond a border. Clearance: the car "
        "centre's distance from the nearer border, worst step of a run (negative = outside).\n")
    L.extend(_safety_rows(t["learning_safety"]))
    add("")
    return L


def _scp_section(t: dict) -> list[str]:
    """SCP time per control step against the paper's."""
    L: list[str] = []
    add = L.append
    add("## SCP time per control step\n")
    add("Ours: median and 90th percentile, across runs, of each run's median step time in that phase (ms). "
        "The paper reports a mean per step (s) on a 3.0 GHz i5 in Julia.\n")
    add("| phase | paper (s) | ours median (ms) | ours p90 across runs (ms) | median of per-run p90 (ms) | samples |")
    add("|---|---|---|---|---|---|")
    for label, _src, paper in SCP_PHASES:
        s, d = t["scp_ms"][label], t["scp_ms_detail"][label]
        add(f"| {label} | {paper or '—'} | {fmt(s['median'], 1)} | {fmt(s['p90'], 1)} | {fmt(d['median_of_run_p90'], 1)} | {d['samples']} |")
    add("")
    add("The runner records SCP times per phase, not per track, so the offline race time pools UCB and UPenn "
        "(and OE and RE models).\n")
    return L


def _objective_section(t: dict) -> list[str]:
    """The information objectives compared on online-al."""
    L: list[str] = []
    add = L.append
    add("## Objective ablation (online-al: learn on upenn with gamma 10, test on ucb)\n")
    L.extend(_quality_rows(t["ablation"], None))
    add("")
    add("logdet is the online-al run itself (the AL row of Table I). `none` keeps gamma 10 but drops the information "
        "term, so it optimises the same tracking objective as non-AL: equal numbers are expected.\n")
    add("| objective | upenn completed / crashed / runs | ucb completed / crashed / runs | crashes while learning (runs with one) |")
    add("|---|---|---|---|")
    for obj, tracks in t["ablation_races"].items():
        u, c, lc = tracks["upenn"], tracks["ucb"], t["ablation_learning_safety"][obj]
        add(f"| {obj} | {u['completed']} / {u['crashed']} / {u['runs']} | {c['completed']} / {c['crashed']} / {c['runs']} "
            f"| {lc['crashes']} ({lc['runs_with_crash']}/{lc['runs']}) |")
    add("")
    return L


def _kappa_section(t: dict) -> list[str]:
    """The kappa ablation: safety, accuracy and cost per kappa."""
    L: list[str] = []
    add = L.append
    add("## Safe active learning: the kappa ablation (not in the paper)\n")
    add("Learning on each track (50 initial points, 100 learning steps, then the rest of the lap and a test lap on "
        "ucb) with the track borders of every horizon step moved inwards by kappa times the predicted position std "
        f"along the track normal; kappa 0 is the paper's formulation, {t['default_kappa']:g} the default. "
        "AL = gamma 10, non-AL = gamma 0.\n")
    add("| track | kappa | arm | runs with a crash | crashes | steps body outside | worst clearance (m), median / min "
        "| GP_x RMSE | GP_y RMSE | GP_θ RMSE | SCP ms/step learning | iterations |")
    add("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for track, by_kappa in t["kappa_ablation"].items():
        for key, e in by_kappa.items():
            for arm in ("AL", "non-AL"):
                sf, q = e[arm]["safety"], e[arm]["quality"]
                add(f"| {track} | {key} | {arm} | {sf['runs_with_crash']}/{sf['runs']} | {sf['crashes']} | "
                    f"{sf['steps_body_outside']} | {fmt(sf['min_clearance_median'])} / {fmt(sf['min_clearance_min'])} | "
                    + " | ".join(cell_text(q[gp]["rmse"]) for gp in GPS)
                    + f" | {fmt(e[arm]['learning_ms_median'], 1)} | {fmt(e[arm]['learning_iterations_median'], 0)} |")
    add("")
    for track, by_kappa in t["kappa_ablation"].items():
        base, ours = by_kappa["0"]["AL"]["learning_ms_median"], by_kappa[f"{t['default_kappa']:g}"]["AL"]["learning_ms_median"]
        if base and ours:
            add(f"- Cost on {track}: AL's SCP step while learning, median over runs, {ours:.1f} ms at kappa "
                f"{t['default_kappa']:g} vs {base:.1f} ms at kappa 0 ({ours / base - 1:+.0%}).")
    add("")
    add("AL against non-AL at the same kappa (lower RMSE in the mean and in most paired seeds):\n")
    for track, by_kappa in t["kappa_ablation"].items():
        for key, e in by_kappa.items():
            verdict = "better" if e["AL_vs_nonAL"]["holds"] else "not better on every GP"
            add(f"- {track}, kappa {key}: AL data {verdict}: {e['AL_vs_nonAL']['evidence']}.")
    add("")
    return L


def _claims_section(t: dict) -> list[str]:
    """Each claim and whether it holds."""
    L: list[str] = []
    add = L.append
    add("## The paper's claims\n")
    for key, c in t["claims"].items():
        verdict = "**holds**" if c["holds"] else "**does not hold**"
        add(f"- ({key.split('_')[0]}) {c['claim']}: {verdict}. {c['evidence']}.")
    add("")
    return L


def _wall_section(t: dict) -> list[str]:
    """Wall and cpu time per run, and the projection."""
    L: list[str] = []
    add = L.append
    add("## Wall time per run\n")
    add("| run | wall median (s) | wall max (s) | cpu median (s) | cpu max (s) | runs timed |")
    add("|---|---|---|---|---|---|")
    for name, w in t["wall_s"].items():
        add(f"| {name} | {fmt(w['median'], 1)} | {fmt(w['max'], 1)} | {fmt(w['cpu_median'], 1)} | {fmt(w['cpu_max'], 1)} | {w['runs']} |")
    p = t["projection"]
    add("")
    add(f"One seed of every run: {fmt(p['per_seed_all_variants_s'], 0)} s wall, {fmt(p['per_seed_all_variants_cpu_s'], 0)} s cpu "
        f"(sums of medians). Projected `--seeds 10 --jobs 2`: about {fmt(p['seeds10_jobs2_s'] / 60, 1)} min at this call's "
        f"load, {fmt(p['seeds10_jobs2_cpu_s'] / 60, 1)} min with two free cores (ideal split over the jobs). "
        + (f"This call: {t['this_call']['runs_done']} runs in {fmt(t['this_call']['wall_s'] / 60, 1)} min." if "this_call" in t else "")
        + "\n")
    return L


def render_markdown(t: dict) -> str:
    """table.md from the content of table.json."""
    sections = (_intro, _table_i_section, _races_section, _scp_section, _objective_section, _kappa_section,
                _claims_section, _wall_section)
    return "\n".join([*(line for section in sections for line in section(t)), *missing_section(t["missing"])])
