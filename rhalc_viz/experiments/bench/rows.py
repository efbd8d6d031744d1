"""The benchmark's statistics: per-solve records summarised into one row per (mode, solver, H, N),
and the growth exponents of the median time in N and in H fitted over the rows."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ...control import DEFAULT_KAPPA
from ..stats import percentile
from .scp import KAPPA_SOLVER

ROW_KEYS = (
    "mode",
    "backend",
    "H",
    "N",
    "problems",
    "step_ms_median",
    "step_ms_p90",
    "step_cpu_ms_median",
    "iterations_median",
    "qp_ms_median",
    "gp_ms_median",
    "other_ms_median",
    "objective_gap_median",
)
"""Keys every row has (ipopt rows and the other SCP rows add a few more; see `rows_for`)."""
GAP_TIE = 1e-4
"""A relative objective gap within this counts as a tie (neither solver better)."""


@dataclasses.dataclass(frozen=True)
class Record:
    """One solve of one problem by one solver."""

    problem: int
    """Index of the problem in its row."""
    where: str
    """'online-al/seed0/step123'."""
    ms: float
    """Wall time (NaN when the solver raised)."""
    cpu_ms: float
    iterations: int | None
    status: str
    phi: float
    """The controller's merit phi at the solver's inputs, with the rows of its start (NaN if none)."""
    success: bool = True
    qp_ms: float | None = None
    """SCP only: time in the QP solver."""
    gp_ms: float | None = None
    """SCP only: time in the GP queries (linearisations and curvature)."""
    other_ms: float | None = None
    """SCP only: the rest of the step (`Plan.time_other`: building the QP data, glue)."""


def _num(v) -> float | None:
    """A float for JSON, None for a missing or non-finite value."""
    return float(v) if v is not None and np.isfinite(v) else None


def _median(x) -> float | None:
    return percentile(x, 50)


def _p90(x) -> float | None:
    return percentile(x, 90)


def _relative_to_native(recs: list[Record], native_phi: dict[int, float], gap) -> list[float]:
    """gap(phi, native phi) for the problems where both merits are finite."""
    return [gap(r.phi, native_phi[r.problem]) for r in recs
            if np.isfinite(r.phi) and np.isfinite(native_phi.get(r.problem, math.nan))]


def _base_row(mode: str, name: str, H: int, N: int, recs: list[Record]) -> dict:
    scp = name != "ipopt"
    return dict(
        mode=mode, backend=name, H=H, N=N, problems=len(recs),
        step_ms_median=_median([r.ms for r in recs]),
        step_ms_p90=_p90([r.ms for r in recs]),
        step_cpu_ms_median=_median([r.cpu_ms for r in recs]),
        iterations_median=_median([r.iterations for r in recs]),
        qp_ms_median=_median([r.qp_ms for r in recs]) if scp else None,
        gp_ms_median=_median([r.gp_ms for r in recs]) if scp else None,
        other_ms_median=_median([r.other_ms for r in recs]) if scp else None,
        objective_gap_median=None,
        merit_median=_median([r.phi for r in recs]),
        statuses={s: sum(r.status == s for r in recs) for s in sorted({r.status for r in recs})},
        per_problem=[dict(problem=r.where, ms=_num(r.ms), cpu_ms=_num(r.cpu_ms), iterations=r.iterations,
                          status=r.status, merit=_num(r.phi)) for r in recs],
    )


def _gap(scp_phi: float, ipopt_phi: float) -> float:
    """The objective gap (SCP phi - IPOPT phi) / max(1, |IPOPT phi|): negative = the SCP is better."""
    return (scp_phi - ipopt_phi) / max(1.0, abs(ipopt_phi))


def _ipopt_fields(recs: list[Record], native_phi: dict[int, float]) -> dict:
    """The native SCP's objective gap to IPOPT (`_gap`) over the problems IPOPT solved."""
    gaps = _relative_to_native(recs, native_phi, lambda phi, native: _gap(native, phi))
    return dict(
        objective_gap_median=_median(gaps),
        objective_gap_min=float(min(gaps)) if gaps else None,
        objective_gap_max=float(max(gaps)) if gaps else None,
        ipopt_better=int(sum(g > GAP_TIE for g in gaps)),
        scp_better=int(sum(g < -GAP_TIE for g in gaps)),
        compared=len(gaps),
        failures=int(sum(not r.success for r in recs)),
    )


def rows_for(mode: str, H: int, N: int, records: dict[str, list[Record]], build_s: float | None) -> list[dict]:
    """One row per solver with records: medians, the 90th percentile of the wall time, statuses,
    the per-problem records; ratios to the native default; every other SCP row's merit relative
    to native's (median, and cvxpy's largest difference); each SCP row's objective gap to IPOPT
    (`objective_gap_median`; on the ipopt row: the native default's, with its spread and counts)
    and IPOPT's build time."""
    native = records.get("native", [])
    native_phi = {r.problem: r.phi for r in native}
    ipopt_phi = {r.problem: r.phi for r in records.get("ipopt", [])}
    native_ms = _median([r.ms for r in native])
    native_cpu = _median([r.cpu_ms for r in native])
    rows = []
    for name, recs in records.items():
        if not recs:
            continue
        row = _base_row(mode, name, H, N, recs)
        if name != "native":
            row["time_ratio_vs_native"] = row["step_ms_median"] / native_ms if row["step_ms_median"] and native_ms else None
            row["cpu_ratio_vs_native"] = (row["step_cpu_ms_median"] / native_cpu
                                          if row["step_cpu_ms_median"] and native_cpu else None)
        if name == KAPPA_SOLVER:
            row["kappa"] = DEFAULT_KAPPA
        if name not in ("native", "ipopt"):
            row["merit_vs_native_median"] = _median(_relative_to_native(
                recs, native_phi, lambda phi, native: (phi - native) / max(1.0, abs(native))))
        if name != "ipopt" and ipopt_phi:
            row["objective_gap_median"] = _median(_relative_to_native(recs, ipopt_phi, _gap))
        if name == "cvxpy":
            diffs = _relative_to_native(recs, native_phi, lambda phi, native: abs(phi - native) / max(1.0, abs(native)))
            row["merit_vs_native_max"] = float(max(diffs)) if diffs else None
        if name == "ipopt":
            row.update(_ipopt_fields(recs, native_phi), build_s=build_s)
        rows.append(row)
    return rows


@dataclasses.dataclass(frozen=True)
class GrowthFit:
    """time ~ c * x^exponent fitted to one solver's median times along one axis."""

    mode: str
    backend: str
    axis: str
    """'N' (at H = `H`) or 'H' (at N = `N`)."""
    at: int
    """The other axis' fixed value."""
    exponent: float
    """The least-squares slope of log(median ms) on log(x)."""
    points: tuple[tuple[int, float], ...]
    """(x, median ms) the fit used."""


def growth_exponent(x, y) -> float:
    """Slope a of the least-squares line log y = log c + a log x (needs two distinct x, y > 0)."""
    lx, ly = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    if lx.size < 2 or np.ptp(lx) == 0:
        raise ValueError("growth_exponent needs at least two distinct x")
    return float(np.polyfit(lx, ly, 1)[0])


def growth_fits(rows: list[dict], H: int, N: int) -> list[GrowthFit]:
    """Per mode and solver: time ~ N^a over the rows at horizon H, and time ~ H^b over the rows at
    data size N, from each row's median wall time (axes with fewer than two rows are left out)."""
    fits = []
    keys = dict.fromkeys((r["mode"], r["backend"]) for r in rows)
    for mode, backend in keys:
        for axis, fixed, at in (("N", "H", H), ("H", "N", N)):
            pts = sorted((r[axis], r["step_ms_median"]) for r in rows
                         if r["mode"] == mode and r["backend"] == backend and r[fixed] == at
                         and r["step_ms_median"] is not None and r["step_ms_median"] > 0)
            if len({x for x, _ in pts}) < 2:
                continue
            fits.append(GrowthFit(mode, backend, axis, at, growth_exponent(*zip(*pts)), tuple(pts)))
    return fits
