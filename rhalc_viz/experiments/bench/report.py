"""The benchmark's table and its targets, as printed by `app.py bench`."""

from __future__ import annotations

import numpy as np

from ...control import DEFAULT_KAPPA
from .problems import MODES
from .scp import KAPPA_SOLVER

SPEED_TARGETS_MS = {"native": 10.0, "cvxpy": 40.0}
"""Median ms per step at H = 5, N <= 150, in every mode."""
_HEAD = ("mode", "backend", "H", "N", "probs", "ms med", "ms p90", "cpu ms", "iters", "qp ms", "gp ms", "gap med", "notes")


def _fmt(v, spec: str) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return format(v, spec)


def _notes(r: dict) -> str:
    if r["backend"] == "ipopt":
        return (f"IPOPT better {r['ipopt_better']}/{r['compared']}, SCP better {r['scp_better']}/{r['compared']}, "
                f"gap [{_fmt(r['objective_gap_min'], '+.1e')}, {_fmt(r['objective_gap_max'], '+.1e')}], "
                f"time {_fmt(r['time_ratio_vs_native'], '.1f')}x native (cpu {_fmt(r['cpu_ratio_vs_native'], '.1f')}x), "
                f"build {_fmt(r['build_s'], '.2f')} s"
                + (f", {r['failures']} not Solve_Succeeded" if r["failures"] else ""))
    notes = ", ".join(f"{k} {v}" for k, v in r["statuses"].items())
    if r["backend"] == KAPPA_SOLVER:
        notes += (f"; kappa {r['kappa']:g}: time {_fmt(r['time_ratio_vs_native'], '.2f')}x native at kappa 0 "
                  f"(cpu {_fmt(r['cpu_ratio_vs_native'], '.2f')}x)")
    if r.get("merit_vs_native_max") is not None:
        notes += f"; |merit - native| <= {r['merit_vs_native_max']:.0e}"
    return notes


def _cells(r: dict) -> tuple[str, ...]:
    return (r["mode"], r["backend"], str(r["H"]), str(r["N"]), str(r["problems"]),
            _fmt(r["step_ms_median"], ".1f"), _fmt(r["step_ms_p90"], ".1f"),
            _fmt(r["step_cpu_ms_median"], ".1f"), _fmt(r["iterations_median"], ".0f"), _fmt(r["qp_ms_median"], ".1f"),
            _fmt(r["gp_ms_median"], ".1f"), _fmt(r["objective_gap_median"], "+.2%"), _notes(r))


def format_table(rows: list[dict]) -> str:
    """One line per row under a header and a rule; numbers right-aligned."""
    lines = [_cells(r) for r in rows]
    widths = [max(len(_HEAD[i]), *(len(l[i]) for l in lines)) if lines else len(_HEAD[i]) for i in range(len(_HEAD))]
    right = set(range(2, len(_HEAD) - 1))

    def fmt_line(cells):
        return "  ".join(c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths))).rstrip()

    return "\n".join([fmt_line(_HEAD), fmt_line(["-" * w for w in widths])] + [fmt_line(l) for l in lines])


def _speed_target(rows: list[dict], backend: str, target: float) -> str:
    parts, ok = [], True
    for mode in MODES:
        sel = [r for r in rows if r["mode"] == mode and r["backend"] == backend and r["H"] == 5
               and r["N"] <= 150 and r["step_ms_median"] is not None]
        if not sel:
            continue
        worst = max(sel, key=lambda r: r["step_ms_median"])
        ok &= worst["step_ms_median"] <= target
        parts.append(f"{mode} {worst['step_ms_median']:.1f} (N={worst['N']}, cpu {_fmt(worst['step_cpu_ms_median'], '.1f')})")
    return (f"target {backend} median <= {target:g} ms/step at H=5, N<=150, worst N per mode: "
            + ", ".join(parts) + (" -> MET" if ok else " -> NOT MET"))


def _margins_target(rows: list[dict]) -> str | None:
    sel = [r for r in rows if r["backend"] == KAPPA_SOLVER and r["time_ratio_vs_native"] is not None]
    if not sel:
        return None
    worst = max(r["time_ratio_vs_native"] for r in sel)
    return (f"target uncertainty margins (kappa {DEFAULT_KAPPA:g}) under 1.2x the time per step at kappa 0, same "
            "problems: " + ", ".join(f"{r['mode']} H{r['H']} N{r['N']} {r['time_ratio_vs_native']:.2f}x" for r in sel)
            + (" -> MET" if worst < 1.2 else " -> NOT MET"))


def _ipopt_target(rows: list[dict]) -> str | None:
    parts, ok = [], True
    for r in rows:
        if r["backend"] != "ipopt" or r["objective_gap_median"] is None:
            continue
        good = r["objective_gap_median"] <= 0.01 and (r["time_ratio_vs_native"] or 0) >= 5
        ok &= good
        parts.append(f"{r['mode']:8s} H{r['H']:<2d} N{r['N']:<3d}: gap {r['objective_gap_median']:+.2%}, "
                     f"IPOPT/native time {_fmt(r['time_ratio_vs_native'], '.1f')}x "
                     f"(cpu {_fmt(r['cpu_ratio_vs_native'], '.1f')}x)" + ("" if good else "  <- not met"))
    if not parts:
        return None
    return ("target SCP merit within 1 % of IPOPT's (or better) at >= 5x less time: "
            + ("MET" if ok else "NOT MET") + "\n  " + "\n  ".join(parts))


def summarize(rows: list[dict]) -> list[str]:
    """Lines on the targets: native <= 10 ms and cvxpy <= 40 ms (median, H = 5, N <= 150, every
    mode); the margins under 1.2x the time at kappa 0; SCP objective within 1 % of IPOPT's or
    better at >= 5x less time."""
    out = [_speed_target(rows, backend, target) for backend, target in SPEED_TARGETS_MS.items()]
    return out + [line for line in (_margins_target(rows), _ipopt_target(rows)) if line is not None]
