"""The benchmark's table, its growth exponents and its speed targets, as printed by `app.py bench`."""

from __future__ import annotations

import dataclasses

import numpy as np

from ...control import DEFAULT_KAPPA
from .problems import MODES
from .rows import GrowthFit
from .scp import KAPPA_SOLVER

_HEAD = ("mode", "backend", "H", "N", "probs", "ms med", "ms p90", "cpu ms", "iters", "gp ms", "qp ms", "other ms",
         "gap ipopt", "notes")


@dataclasses.dataclass(frozen=True)
class Target:
    """A bound on one number of the rows of one solver, which every selected row must meet."""

    label: str
    backend: str
    key: str
    """The row's number (`stats.ROW_KEYS` and the ipopt row's extra keys)."""
    limit: float
    upper: bool = True
    """value <= limit (True) or value >= limit (False)."""
    H: tuple[int, ...] | None = None
    """The horizons it applies to (None = every row)."""
    max_N: int | None = None
    """It applies up to this data size (None = every N)."""
    unit: str = "ms"
    """ms, % (the value is a fraction) or x (a ratio)."""

    def applies(self, row: dict) -> bool:
        return (row["backend"] == self.backend and (self.H is None or row["H"] in self.H)
                and (self.max_N is None or row["N"] <= self.max_N))


TARGETS: tuple[Target, ...] = (
    Target("native median <= 2 ms/step at H=5, N<=150, every mode", "native", "step_ms_median", 2.0, H=(5,), max_N=150),
    Target("native p90 <= 4 ms/step at H=5, N<=150, every mode", "native", "step_ms_p90", 4.0, H=(5,), max_N=150),
    Target("native median <= 10 ms/step at H=20, every mode", "native", "step_ms_median", 10.0, H=(20,)),
    Target("native median <= 25 ms/step at H=30, every mode", "native", "step_ms_median", 25.0, H=(30,)),
    Target("cvxpy median <= 20 ms/step at H=5, N<=150, every mode", "cvxpy", "step_ms_median", 20.0, H=(5,), max_N=150),
    Target("SCP (native) objective within 1 % of IPOPT's or better (median gap) at H=5, 10, 20", "ipopt",
           "objective_gap_median", 0.01, H=(5, 10, 20), unit="%"),
    Target("native >= 20x faster than IPOPT (median wall time) in every IPOPT row", "ipopt", "time_ratio_vs_native",
           20.0, upper=False, unit="x"),
)
"""The compiled controller's targets on the benchmark (the closed-loop ones are `reproduce`'s)."""


@dataclasses.dataclass(frozen=True)
class TargetResult:
    """A target evaluated on the rows of one run."""

    target: Target
    passed: bool | None
    """None when no row has the number."""
    worst: float | None
    """The selected rows' worst value: the largest for an upper bound, the smallest for a lower one."""
    where: str
    """The worst row: 'rhalc H=5 N=150'."""
    margin: float | None
    """How far the worst value is inside the limit (negative = missed by that much), in the value's units."""
    rows: int
    """Rows the target was evaluated on."""
    missing_modes: tuple[str, ...]
    """Modes without a row for it."""
    cpu_ms: float | None = None
    """The worst row's median CPU ms per step (time targets; other jobs inflate the wall time)."""


def evaluate_target(target: Target, rows: list[dict]) -> TargetResult:
    sel = [r for r in rows if target.applies(r) and r.get(target.key) is not None and np.isfinite(r[target.key])]
    missing = tuple(m for m in MODES if not any(r["mode"] == m for r in sel))
    if not sel:
        return TargetResult(target, None, None, "", None, 0, missing)
    pick = max if target.upper else min
    worst = pick(sel, key=lambda r: r[target.key])
    value = float(worst[target.key])
    margin = target.limit - value if target.upper else value - target.limit
    cpu = worst.get("step_cpu_ms_median") if target.unit == "ms" else None
    return TargetResult(target, margin >= 0, value, f"{worst['mode']} H={worst['H']} N={worst['N']}", margin, len(sel),
                        missing, cpu)


def evaluate_targets(rows: list[dict], targets: tuple[Target, ...] = TARGETS) -> list[TargetResult]:
    return [evaluate_target(t, rows) for t in targets]


def _value(v: float, unit: str) -> str:
    if unit == "%":
        return f"{v:+.2%}"
    if unit == "x":
        return f"{v:.1f}x"
    return f"{v:.1f} ms"


def _margin(v: float, unit: str) -> str:
    if unit == "%":
        return f"{abs(v) * 100:.2f} percentage points"
    if unit == "x":
        return f"{abs(v):.1f}x"
    return f"{abs(v):.1f} ms"


def format_target(res: TargetResult) -> str:
    t = res.target
    if res.passed is None:
        return f"target {t.label}: no rows"
    verdict = "PASS" if res.passed else "MISS"
    how = (f"margin {_margin(res.margin, t.unit)}" if res.passed
           else f"missed by {_margin(res.margin, t.unit)}"
           + (f" ({res.worst / t.limit:.2f}x the limit)" if t.unit == "ms" else ""))
    missing = f"; no rows for {', '.join(res.missing_modes)}" if res.missing_modes else ""
    cpu = f", cpu median {res.cpu_ms:.1f} ms" if res.cpu_ms is not None else ""
    return (f"target {t.label}: {verdict}, worst {_value(res.worst, t.unit)} ({res.where}{cpu}) of {res.rows} row(s), "
            f"{how}{missing}")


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
    if r["backend"] != "native":
        notes += (f"; time {_fmt(r.get('time_ratio_vs_native'), '.2f')}x native "
                  f"(cpu {_fmt(r.get('cpu_ratio_vs_native'), '.2f')}x), merit vs native "
                  f"{_fmt(r.get('merit_vs_native_median'), '+.1e')} (median)")
    if r["backend"] == KAPPA_SOLVER:
        notes += f"; kappa {r['kappa']:g} (the others 0)"
    if r.get("merit_vs_native_max") is not None:
        notes += f"; |merit - native| <= {r['merit_vs_native_max']:.0e}"
    return notes


def _cells(r: dict) -> tuple[str, ...]:
    return (r["mode"], r["backend"], str(r["H"]), str(r["N"]), str(r["problems"]),
            _fmt(r["step_ms_median"], ".1f"), _fmt(r["step_ms_p90"], ".1f"),
            _fmt(r["step_cpu_ms_median"], ".1f"), _fmt(r["iterations_median"], ".0f"),
            _fmt(r["gp_ms_median"], ".1f"), _fmt(r["qp_ms_median"], ".1f"), _fmt(r["other_ms_median"], ".1f"),
            _fmt(r["objective_gap_median"], "+.2%"), _notes(r))


def _columns(head: tuple[str, ...], lines: list[tuple[str, ...]], right: set[int]) -> str:
    widths = [max(len(head[i]), *(len(l[i]) for l in lines)) if lines else len(head[i]) for i in range(len(head))]

    def fmt_line(cells):
        return "  ".join(c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths))).rstrip()

    return "\n".join([fmt_line(head), fmt_line(["-" * w for w in widths])] + [fmt_line(l) for l in lines])


def format_table(rows: list[dict]) -> str:
    """One line per row under a header and a rule; numbers right-aligned."""
    return _columns(_HEAD, [_cells(r) for r in rows], set(range(2, len(_HEAD) - 1)))


def format_growth(fits: list[GrowthFit]) -> str:
    """Per mode and solver: the exponents a (time ~ N^a) and b (time ~ H^b) and the points behind them."""
    by_key: dict[tuple[str, str], dict[str, GrowthFit]] = {}
    for f in fits:
        by_key.setdefault((f.mode, f.backend), {})[f.axis] = f

    def cell(f: GrowthFit | None) -> tuple[str, str]:
        if f is None:
            return "-", "-"
        return f"{f.exponent:.2f}", ",".join(str(x) for x, _ in f.points)

    lines = []
    for (mode, backend), axes in by_key.items():
        a, an = cell(axes.get("N"))
        b, bn = cell(axes.get("H"))
        lines.append((mode, backend, a, an, b, bn))
    n_at = next((f.at for f in fits if f.axis == "N"), "?")
    h_at = next((f.at for f in fits if f.axis == "H"), "?")
    head = ("mode", "backend", f"a: ~N^a (H={n_at})", "at N", f"b: ~H^b (N={h_at})", "at H")
    return _columns(head, lines, {2, 4})


def _margins_target(rows: list[dict]) -> str | None:
    sel = [r for r in rows if r["backend"] == KAPPA_SOLVER and r.get("time_ratio_vs_native") is not None]
    if not sel:
        return None
    worst = max(sel, key=lambda r: r["time_ratio_vs_native"])
    return (f"also: uncertainty margins (kappa {DEFAULT_KAPPA:g}) under 1.2x the time per step at kappa 0, same "
            f"problems: worst {worst['time_ratio_vs_native']:.2f}x ({worst['mode']} H={worst['H']} N={worst['N']}) "
            + ("-> PASS" if worst["time_ratio_vs_native"] < 1.2 else "-> MISS"))


def _ipopt_lines(rows: list[dict]) -> list[str]:
    out = []
    for r in rows:
        if r["backend"] != "ipopt" or r["objective_gap_median"] is None:
            continue
        out.append(f"  {r['mode']:8s} H{r['H']:<2d} N{r['N']:<3d}: gap {r['objective_gap_median']:+.2%}, "
                   f"IPOPT/native time {_fmt(r['time_ratio_vs_native'], '.1f')}x "
                   f"(cpu {_fmt(r['cpu_ratio_vs_native'], '.1f')}x) over {r['problems']} problem(s)")
    return out


def summarize(rows: list[dict]) -> list[str]:
    """Lines on the speed targets (`TARGETS`: PASS / MISS and the margin), the margins' cost, and
    the IPOPT comparison per row."""
    out = [format_target(res) for res in evaluate_targets(rows)]
    margins = _margins_target(rows)
    ipopt = _ipopt_lines(rows)
    return out + ([margins] if margins else []) + (["IPOPT rows (native's gap, time ratio):"] + ipopt if ipopt else [])
