"""The paper's claims (and the safety claims of the kappa ablation), checked on the table."""

from __future__ import annotations

from ...control import DEFAULT_KAPPA
from ..stats import compare


def _laps(races: dict) -> dict:
    """Race laps of one model type summed over its tracks; unfinished: neither completed nor crashed."""
    laps = {k: sum(t[k] for t in races.values()) for k in ("completed", "crashed", "runs")}
    return {**laps, "unfinished": laps["runs"] - laps["completed"] - laps["crashed"]}


def claims(table: dict) -> dict:
    """{key: {claim, holds, evidence[, data]}}: (a) accuracy, (b) race laps and safety while
    learning, the kappa ablation's safety, (c) the information objective."""
    out = {}
    q, races = table["model_quality"], table["races"]
    for a, b in (("OE", "RE"), ("AL", "non-AL")):
        out[f"a_{a}_vs_{b.replace('-', '')}"] = {
            "claim": f"{a} models are more accurate than {b} (RMSE, each GP, in the mean and in most paired seeds)",
            **compare(q[a], q[b], a)}
    for label in ("OE", "AL"):
        c = _laps(races[label])
        out[f"b_{label}_finish"] = {
            "claim": f"{label} models finish every race lap without crashing",
            "holds": c["runs"] > 0 and c["completed"] == c["runs"],
            "evidence": (f"{c['completed']}/{c['runs']} laps completed, {c['crashed']} crashed, "
                         f"{c['unfinished']} given up (stalled or at the time limit)")}
    for worse, better in (("RE", "OE"), ("non-AL", "AL")):
        w, b = _laps(races[worse]), _laps(races[better])
        out[f"b_{worse.replace('-', '')}_crash_more"] = {
            "claim": f"{worse} models crash more often in the race laps than {better}",
            "holds": w["crashed"] > b["crashed"],
            "evidence": (f"crashed laps {worse} {w['crashed']}/{w['runs']} vs {better} {b['crashed']}/{b['runs']}; laps "
                         f"given up without a crash (stalled or at the time limit): {worse} {w['unfinished']}, "
                         f"{better} {b['unfinished']}")}
    al, nal = table["learning_safety"]["AL"], table["learning_safety"]["non-AL"]
    out["b_AL_learning_safe"] = {
        "claim": "AL keeps the car on the track while it learns (paper: 'the safety condition is guaranteed')",
        "holds": al["runs"] > 0 and al["crashes"] == 0,
        "evidence": (f"kappa {DEFAULT_KAPPA:g}: crashes during learning: AL {al['crashes']} in "
                     f"{al['runs_with_crash']}/{al['runs']} runs; "
                     f"non-AL {nal['crashes']} in {nal['runs_with_crash']}/{nal['runs']} runs")}
    for track, by_kappa in table["kappa_ablation"].items():
        kappa0, ours = by_kappa["0"]["AL"]["safety"], by_kappa[f"{DEFAULT_KAPPA:g}"]
        al, versus = ours["AL"]["safety"], ours["AL_vs_nonAL"]
        out[f"safe_{track}"] = {
            "claim": (f"learning on {track} with the default kappa {DEFAULT_KAPPA:g}, AL leaves the track in at most "
                      "10 % of the runs and its data stay better than gamma 0's (not in the paper)"),
            "holds": al["runs"] > 0 and 10 * al["runs_with_crash"] <= al["runs"] and versus["holds"],
            "evidence": (f"AL runs with a learning crash: {al['runs_with_crash']}/{al['runs']} "
                         f"(kappa 0: {kappa0['runs_with_crash']}/{kappa0['runs']}); "
                         f"vs gamma 0 at kappa {DEFAULT_KAPPA:g}: {versus['evidence']}")}
    abl = table["ablation"]
    m, v, n = (compare(abl["logdet"], abl[other], "logdet") for other in ("marginal", "variance", "none"))
    out["c_logdet_best"] = {
        "claim": "the exact joint entropy (logdet) gives better data than marginal and variance (online-al, RMSE each GP)",
        "holds": m["holds"] and v["holds"],
        "evidence": (f"vs marginal: {m['evidence']}. vs variance: {v['evidence']}. "
                     f"(for reference, vs none: {n['evidence']})"),
        "data": {"marginal": m["data"], "variance": v["data"], "none": n["data"]}}
    return out
