"""sweep.md: the headline numbers of every cell (Table I RMSE, safety while learning, SCP time,
race laps) against its baseline, then every metric of sweep.json except the calibration's."""

from __future__ import annotations

from ..stats import GPS
from ..text import cell_text, fmt, markdown_table, missing_section
from .grid import value_text

HEADLINE_SCP = ("scp.learning.step_ms_median", "scp.learning.iterations_median")


def _settings(t: dict, cell: dict) -> list[str]:
    return [value_text(cell["settings"][a]) for a in t["axes"]]


def _lower(cell: dict, metric: str) -> str:
    v = (cell["vs_baseline"] or {}).get(metric)
    return "" if v is None else f" ({v['lower']}/{v['pairs']} lower)"


def _laps(cell: dict) -> str:
    """Race laps completed of the runs, per track."""
    counts = []
    for key, s in cell["metrics"].items():
        if key.startswith("races.") and key.endswith(".completed"):
            done = [x for x in s["per_seed"] if x is not None]
            counts.append(f"{key.split('.')[1]} {round(sum(done))}/{len(done)}")
    return ", ".join(sorted(counts)) or "—"


def _quality_section(t: dict) -> list[str]:
    rows = []
    for c in t["cells"]:
        rmse = [f"model_quality.{gp}.rmse" for gp in GPS]
        rows.append([*_settings(t, c), c["runs"], c["baseline"] or "itself",
                     *(cell_text(c["metrics"].get(k), 4) + _lower(c, k) for k in rmse)])
    return ["## Model quality: Table I RMSE\n",
            "Mean over seeds [95 % interval]; (k/n lower): seeds where the cell's RMSE is below its baseline "
            "cell's, of the seeds both have.\n",
            *markdown_table(" | ".join([*t["axes"], "runs", "baseline", *(f"{gp} RMSE" for gp in GPS)]), rows), ""]


def _safety_section(t: dict) -> list[str]:
    rows = []
    for c in t["cells"]:
        s = c["learning_safety"]
        crash = f"{s['runs_with_crash']}/{s['runs']}" if s["runs"] else "—"
        scp = (cell_text(c["metrics"].get(k), 1) + _lower(c, k) for k in HEADLINE_SCP)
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
