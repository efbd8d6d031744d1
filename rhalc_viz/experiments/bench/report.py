"""The benchmark's growth exponents, its speed targets and its table, as printed by `app.py bench`."""

from __future__ import annotations

import dataclasses

import numpy as np

from ...control import DEFAULT_KAPPA
from .problems import MODES
from .solves import KAPPA_SOLVER


def growth_exponent(x, y) -> float:
    """Slope a of the least-squares line log y = log c + a log x (needs two distinct x, y > 0)."""
    lx, ly = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    if lx.size < 2 or np.ptp(lx) == 0:
        raise ValueError("growth_exponent needs at least two distinct x")
    return float(np.polyfit(lx, ly, 1)[0])


def growth_fits(rows: list[dict], H: int, N: int) -> list[dict]:
    """Per mode and solver, time ~ x^exponent along each axis: x = N over the rows at horizon H
    (axis 'N', at H) and x = H over the rows at data size N (axis 'H', at N), fitted to the rows'
    median wall times (the points; axes with fewer than two rows are left out)."""
    fits = []
    for mode, backend in dict.fromkeys((r["mode"], r["backend"]) for r in rows):
        own = [r for r in rows if (r["mode"], r["backend"]) == (mode, backend) and (r["step_ms_median"] or 0) > 0]
        for axis, fixed, at in (("N", "H", H), ("H", "N", N)):
            pts = sorted((r[axis], r["step_ms_median"]) for r in own if r[fixed] == at)
            if len({x for x, _ in pts}) >= 2:
                fits.append(dict(mode=mode, backend=backend, axis=axis, at=at,
                                 exponent=growth_exponent(*zip(*pts)), points=pts))
    return fits


def format_growth(fits: list[dict], H: int, N: int) -> str:
    """Per mode and solver: the exponents a (time ~ N^a at H) and b (time ~ H^b at N) and the points behind them."""
    cells: dict[tuple[str, str], dict[str, tuple[str, str]]] = {}
    for f in fits:
        cells.setdefault((f["mode"], f["backend"]), {"N": ("-", "-"), "H": ("-", "-")})[f["axis"]] = (
            f"{f['exponent']:.2f}", ",".join(str(x) for x, _ in f["points"]))
    lines = [(mode, backend, *c["N"], *c["H"]) for (mode, backend), c in cells.items()]
    return _columns(("mode", "backend", f"a: ~N^a (H={H})", "at N", f"b: ~H^b (N={N})", "at H"), lines, {2, 4})


@dataclasses.dataclass(frozen=True)
class Target:
    """A bound on one number of the rows of one solver, which every selected row must meet."""

    label: str
    backend: str
    key: str
    """The row's number (`solves.ROW_KEYS` and the other rows' extra keys)."""
    limit: float
    upper: bool = True
    """value <= limit (True) or value >= limit (False)."""
    H: tuple[int, ...] | None = None
    """The horizons it applies to (None = every row)."""
    max_N: int | None = None
    """It applies up to this data size (None = every N)."""
    fmt: str = "{:.1f} ms"
    """How its values print."""
    modes: tuple[str, ...] = MODES
    """The modes that must have a row for it."""


TARGETS: tuple[Target, ...] = (
    Target("native median <= 2 ms/step at H=5, N<=150, every mode", "native", "step_ms_median", 2.0, H=(5,), max_N=150),
    Target("native p90 <= 4 ms/step at H=5, N<=150, every mode", "native", "step_ms_p90", 4.0, H=(5,), max_N=150),
    Target("native median <= 10 ms/step at H=20, every mode", "native", "step_ms_median", 10.0, H=(20,)),
    Target("native median <= 25 ms/step at H=30, every mode", "native", "step_ms_median", 25.0, H=(30,)),
    Target("cvxpy median <= 20 ms/step at H=5, N<=150, every mode", "cvxpy", "step_ms_median", 20.0, H=(5,), max_N=150),
    Target("SCP (native) objective within 1 % of IPOPT's or better (median gap) at H=5, 10, 20", "ipopt",
           "objective_gap_median", 0.01, H=(5, 10, 20), fmt="{:.2%}"),
    Target("native >= 20x faster than IPOPT (median wall time) in every IPOPT row", "ipopt", "time_ratio_vs_native",
           20.0, upper=False, fmt="{:.1f}x"),
    Target(f"uncertainty margins (kappa {DEFAULT_KAPPA:g}) <= 1.2x the time per step at kappa 0, same problems",
           KAPPA_SOLVER, "time_ratio_vs_native", 1.2, fmt="{:.2f}x", modes=("rhalc", "tracking")),
)
"""The compiled controller's targets on the benchmark (the closed-loop ones are `reproduce`'s)."""


def evaluate_target(target: Target, rows: list[dict]) -> dict:
    """The target on the rows of one run: passed (None without rows), the worst value of the rows
    it applies to, where, its margin inside the limit (negative = missed by that much), the number
    of rows, the modes without a row and, for a time, the worst row's median CPU ms and the median ms
    of its GP kernels and QP solves (a time target below that needs less arithmetic, not less Python)."""
    sel = [r for r in rows if r["backend"] == target.backend and (target.H is None or r["H"] in target.H)
           and (target.max_N is None or r["N"] <= target.max_N) and r.get(target.key) is not None
           and np.isfinite(r[target.key])]
    out = dict(target=target.label, backend=target.backend, key=target.key, limit=target.limit, upper=target.upper,
               passed=None, worst=None, where="", margin=None, rows=len(sel), worst_cpu_ms=None, worst_kernel_ms=None,
               missing_modes=[m for m in target.modes if not any(r["mode"] == m for r in sel)])
    if sel:
        worst = (max if target.upper else min)(sel, key=lambda r: r[target.key])
        value = float(worst[target.key])
        margin = target.limit - value if target.upper else value - target.limit
        timed = target.key.startswith("step_ms")
        out.update(passed=margin >= 0, worst=value, where=f"{worst['mode']} H={worst['H']} N={worst['N']}",
                   margin=margin, worst_cpu_ms=worst.get("step_cpu_ms_median") if timed else None,
                   worst_kernel_ms=worst.get("kernel_ms_median") if timed else None)
    return out


def format_target(target: Target, res: dict) -> str:
    if res["passed"] is None:
        return f"target {target.label}: no rows"
    cpu = f", cpu median {res['worst_cpu_ms']:.1f} ms" if res["worst_cpu_ms"] is not None else ""
    missing = f"; no rows for {', '.join(res['missing_modes'])}" if res["missing_modes"] else ""
    kernels = (f"; its GP kernels and QP solves alone {res['worst_kernel_ms']:.1f} ms"
               if not res["passed"] and res["worst_kernel_ms"] is not None else "")
    return (f"target {target.label}: {'PASS' if res['passed'] else 'MISS'}, worst {target.fmt.format(res['worst'])} "
            f"({res['where']}{cpu}) of {res['rows']} row(s), {'margin' if res['passed'] else 'missed by'} "
            f"{target.fmt.format(abs(res['margin']))}{kernels}{missing}")


def _fmt(v, spec: str) -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


def _notes(r: dict) -> str:
    if r["backend"] == "ipopt":
        return (f"IPOPT better {r['ipopt_better']}/{r['compared']}, SCP better {r['scp_better']}/{r['compared']}, "
                f"gap [{_fmt(r['objective_gap_min'], '+.1e')}, {_fmt(r['objective_gap_max'], '+.1e')}], "
                f"time {_fmt(r['time_ratio_vs_native'], '.1f')}x native "
                f"(cpu {_fmt(r['cpu_ratio_vs_native'], '.1f')}x), build {_fmt(r['build_s'], '.2f')} s"
                + (f", {r['failures']} not Solve_Succeeded" if r["failures"] else ""))
    notes = ", ".join(f"{k} {v}" for k, v in r["statuses"].items())
    if r["backend"] != "native":
        notes += (f"; time {_fmt(r['time_ratio_vs_native'], '.2f')}x native "
                  f"(cpu {_fmt(r['cpu_ratio_vs_native'], '.2f')}x), "
                  f"merit vs native {_fmt(r['merit_vs_native_median'], '+.1e')} (median)")
    if "kappa" in r:
        notes += f"; kappa {r['kappa']:g} (the others 0)"
    if r.get("merit_vs_native_max") is not None:
        notes += f"; |merit - native| <= {r['merit_vs_native_max']:.0e}"
    return notes


def _columns(head: tuple[str, ...], lines: list[tuple[str, ...]], right: set[int]) -> str:
    """The lines under a header and a rule, in columns; the columns `right` right-aligned."""
    widths = [max(len(c) for c in col) for col in zip(head, *lines)]

    def line(cells):
        return "  ".join(c.rjust(w) if i in right else c.ljust(w)
                         for i, (c, w) in enumerate(zip(cells, widths))).rstrip()

    return "\n".join([line(head), line(["-" * w for w in widths])] + [line(cells) for cells in lines])


def format_table(rows: list[dict]) -> str:
    head = ("mode", "backend", "H", "N", "probs", "ms med", "ms p90", "cpu ms", "iters", "gp ms", "qp ms", "other ms",
            "gap ipopt", "notes")
    lines = [(r["mode"], r["backend"], str(r["H"]), str(r["N"]), str(r["problems"]), _fmt(r["step_ms_median"], ".1f"),
              _fmt(r["step_ms_p90"], ".1f"), _fmt(r["step_cpu_ms_median"], ".1f"), _fmt(r["iterations_median"], ".0f"),
              _fmt(r["gp_ms_median"], ".1f"), _fmt(r["qp_ms_median"], ".1f"), _fmt(r["other_ms_median"], ".1f"),
              _fmt(r["objective_gap_median"], "+.2%"), _notes(r)) for r in rows]
    return _columns(head, lines, set(range(2, len(head) - 1)))
