"""The paper's claims (and the safety claims of the kappa ablation), checked on the table."""

from __future__ import annotations

import dataclasses

from ...control import DEFAULT_KAPPA
from ..stats import compare


@dataclasses.dataclass(frozen=True)
class _Laps:
    """Race laps of one model type, summed over its tracks."""

    completed: int
    crashed: int
    runs: int

    @property
    def unfinished(self) -> int:
        """Laps that neither finished nor crashed (time-out)."""
        return self.runs - self.completed - self.crashed

    @classmethod
    def of(cls, races: dict) -> "_Laps":
        return cls(*(sum(t[k] for t in races.values()) for k in ("completed", "crashed", "runs")))


def _accuracy_claims(q: dict) -> dict:
    out = {}
    for key, (a, b) in {"a_OE_vs_RE": ("OE", "RE"), "a_AL_vs_nonAL": ("AL", "non-AL")}.items():
        c = compare(q[a], q[b], a, b)
        out[key] = {
            "claim": f"{a} models are more accurate than {b} (RMSE, each GP, in the mean and in most paired seeds)",
            "holds": c.holds, "evidence": c.evidence, "data": c.data,
        }
    return out


def _race_claims(races: dict) -> dict:
    out = {}
    for label in ("OE", "AL"):
        c = _Laps.of(races[label])
        out[f"b_{label}_finish"] = {
            "claim": f"{label} models finish every race lap without crashing",
            "holds": c.runs > 0 and c.completed == c.runs,
            "evidence": (f"{c.completed}/{c.runs} laps completed, {c.crashed} crashed, "
                         f"{c.unfinished} given up (stalled or at the time limit)"),
        }
    for worse, better in (("RE", "OE"), ("non-AL", "AL")):
        w, b = _Laps.of(races[worse]), _Laps.of(races[better])
        out[f"b_{worse.replace('-', '')}_crash_more"] = {
            "claim": f"{worse} models crash more often in the race laps than {better}",
            "holds": w.crashed > b.crashed,
            "evidence": (f"crashed laps {worse} {w.crashed}/{w.runs} vs {better} {b.crashed}/{b.runs}; laps given up "
                         f"without a crash (stalled or at the time limit): {worse} {w.unfinished}, {better} {b.unfinished}"),
        }
    return out


def _learning_safety_claim(lc: dict) -> dict:
    al, nal = lc["AL"], lc["non-AL"]
    return {"b_AL_learning_safe": {
        "claim": "AL keeps the car on the track while it learns (paper: 'the safety condition is guaranteed')",
        "holds": al["runs"] > 0 and al["crashes"] == 0,
        "evidence": (f"kappa {DEFAULT_KAPPA:g}: crashes during learning: AL {al['crashes']} in "
                     f"{al['runs_with_crash']}/{al['runs']} runs; "
                     f"non-AL {nal['crashes']} in {nal['runs_with_crash']}/{nal['runs']} runs"),
    }}


def _kappa_claims(kappa_ablation: dict) -> dict:
    out = {}
    for track, by_kappa in kappa_ablation.items():
        paper, ours = by_kappa["0"], by_kappa[f"{DEFAULT_KAPPA:g}"]
        al = ours["AL"]["safety"]
        out[f"safe_{track}"] = {
            "claim": (f"learning on {track} with the default kappa {DEFAULT_KAPPA:g}, AL leaves the track in at most "
                      "10 % of the runs and its data stay better than gamma 0's (not in the paper)"),
            "holds": al["runs"] > 0 and 10 * al["runs_with_crash"] <= al["runs"] and ours["AL_vs_nonAL"]["holds"],
            "evidence": (f"AL runs with a learning crash: {al['runs_with_crash']}/{al['runs']} "
                         f"(kappa 0: {paper['AL']['safety']['runs_with_crash']}/{paper['AL']['safety']['runs']}); "
                         f"vs gamma 0 at kappa {DEFAULT_KAPPA:g}: {ours['AL_vs_nonAL']['evidence']}"),
        }
    return out


def _objective_claim(abl: dict) -> dict:
    m = compare(abl["logdet"], abl["marginal"], "logdet", "marginal")
    v = compare(abl["logdet"], abl["variance"], "logdet", "variance")
    n = compare(abl["logdet"], abl["none"], "logdet", "none")
    return {"c_logdet_best": {
        "claim": "the exact joint entropy (logdet) gives better data than marginal and variance (online-al, RMSE each GP)",
        "holds": m.holds and v.holds,
        "evidence": "vs marginal: " + m.evidence + ". vs variance: " + v.evidence
        + ". (for reference, vs none: " + n.evidence + ")",
        "data": {"marginal": m.data, "variance": v.data, "none": n.data},
    }}


def claims(table: dict) -> dict:
    """{key: {claim, holds, evidence[, data]}}: (a) accuracy, (b) race laps and safety while
    learning, the kappa ablation's safety, (c) the information objective."""
    return {
        **_accuracy_claims(table["model_quality"]),
        **_race_claims(table["races"]),
        **_learning_safety_claim(table["learning_safety"]),
        **_kappa_claims(table["kappa_ablation"]),
        **_objective_claim(table["ablation"]),
    }
