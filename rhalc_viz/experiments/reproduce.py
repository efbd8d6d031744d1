"""`reproduce`: every scenario over many seeds in parallel, then the paper's Table I, race counts,
SCP timings, the objective ablation, the claims, and figures laid out like the paper's Figs. 2-3.

Layout of the output folder:

    DIR/runs/<scenario>[-<objective>][-<track>][-kappa<k>]/seed<s>/
                                                  one `run_scenario` each (metrics.json last) + wall.json
    DIR/table.md, DIR/table.json                  the tables (written atomically)
    DIR/fig_offline.png, DIR/fig_online.png       seed 0, paper Figs. 2 and 3
    DIR/fig_kappa.png                             the kappa ablation: crashes while learning and RMSE

A run whose metrics.json exists and parses is not redone; any other run folder is wiped and redone.
The worker `_worker` is a pure top-level function (config in, files out), so it pickles for a
process pool (or a cluster engine later).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import shutil
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Callable

from ..models.calibration import pooled
from ..control.controller import DEFAULT_KAPPA
from ..files import atomic_write, write_json
from ..sim.config import SimConfig

# ----------------------------------------------------------------------------------------------
# What is run
# ----------------------------------------------------------------------------------------------

GPS = ("gp_x", "gp_y", "gp_theta")
METRICS = ("rmse", "mae")
MODEL_TYPES = {"OE": "oed", "RE": "random", "AL": "online-al", "non-AL": "online-noal"}
"""Paper Table I label -> scenario (objective logdet)."""
PAPER_INPUTS = " (paper inputs)"
"""Suffix of the Table I rows whose GPs take the paper's inputs (v_k instead of v_mid)."""
TABLE_I = {**{label: sc for label, sc in MODEL_TYPES.items()},
           **{label + PAPER_INPUTS: f"{sc}-paper-inputs" for label, sc in MODEL_TYPES.items()}}
"""Table I row -> variant name."""
FRESH_FIT_RESTARTS = 20
"""The Table I runs' datasets are refitted from scratch with this many fresh restarts, to compare the
in-loop models with the best optimum the data support (fresh_fit.json beside metrics.json)."""
ABLATION = ("logdet", "marginal", "variance", "none")
"""Information objectives compared on the online scenario (logdet = online-al itself)."""
TRACKS = {"oed": ("upenn", "ucb"), "random": ("upenn", "ucb"), "online-al": ("upenn", "ucb"), "online-noal": ("upenn", "ucb")}

PAPER_TABLE_I = {
    "OE": (0.050, 0.151, 0.058, 0.189, 0.006, 0.017),
    "RE": (0.139, 0.443, 0.084, 0.397, 0.020, 0.046),
    "AL": (0.036, 0.192, 0.041, 0.161, 0.015, 0.070),
    "non-AL": (0.063, 0.296, 0.114, 0.498, 0.038, 0.238),
}
"""Paper Table I, in the order x RMSE, x MAE, y RMSE, y MAE, theta RMSE, theta MAE."""

T_INTERVAL = "95 % t-interval of the mean over seeds: mean +- t(0.975, n-1) * sd / sqrt(n)"


SAFETY_TRACKS = ("upenn", "ucb")
"""Learning tracks of the kappa ablation: upenn (the online scenario's) and the Berkeley L-shape."""


@dataclasses.dataclass(frozen=True)
class Variant:
    scenario: str
    objective: str = "logdet"
    kappa: float = DEFAULT_KAPPA
    track: str | None = None
    """Learning track (None = the scenario's)."""
    gp_inputs: str = "mid-speed"

    def _differences(self) -> list[tuple[str, str]]:
        """(folder-name part, description) of each setting that is not the scenario's default."""
        out = []
        if self.objective != "logdet":
            out.append((self.objective, f"objective {self.objective}"))
        if self.track is not None:
            out.append((self.track, f"on {self.track}"))
        if self.kappa != DEFAULT_KAPPA:
            out.append((f"kappa{self.kappa:g}", f"kappa {self.kappa:g}"))
        if self.gp_inputs != "mid-speed":
            out.append((f"{self.gp_inputs}-inputs", f"{self.gp_inputs} GP inputs"))
        return out

    @property
    def name(self) -> str:
        return "-".join([self.scenario] + [short for short, _ in self._differences()])

    def describe(self) -> str:
        extra = [long for _, long in self._differences()]
        return self.scenario + (f" ({', '.join(extra)})" if extra else "")


MAIN_VARIANTS = (
    # most expensive first, so that the pool does not end on one long run
    Variant("online-al"),
    Variant("online-al", "marginal"),
    Variant("online-al", "variance"),
    Variant("oed"),
    Variant("online-noal"),
    Variant("random"),
    *(Variant(sc, gp_inputs="paper") for sc in MODEL_TYPES.values()),
)


def safety_variant(scenario: str, track: str, kappa: float) -> Variant:
    """The online run learning on `track` with `kappa` (upenn is the scenario's own track)."""
    return Variant(scenario, kappa=float(kappa), track=None if track == "upenn" else track)


def _kappa_list(kappas) -> list[float]:
    """The ablation's kappas: the given ones, 0 (the paper's formulation) and the default."""
    return sorted({float(k) for k in (*kappas, 0.0, DEFAULT_KAPPA)})


def variants(kappas=()) -> tuple[Variant, ...]:
    """The main runs, then the kappa ablation's (AL and non-AL on each safety track, each kappa)."""
    out = list(MAIN_VARIANTS)
    for kappa in _kappa_list(kappas):
        for track in SAFETY_TRACKS:
            for scenario in ("online-al", "online-noal"):
                v = safety_variant(scenario, track, kappa)
                if v not in out:
                    out.append(v)
    return tuple(out)


VARIANTS = variants()


@dataclasses.dataclass(frozen=True)
class RunSpec:
    variant: Variant
    seed: int

    def config(self) -> SimConfig:
        v = self.variant
        return SimConfig(scenario=v.scenario, seed=self.seed, objective=v.objective, kappa=v.kappa, track=v.track,
                         gp_inputs=v.gp_inputs)

    def path(self, out: Path) -> Path:
        return Path(out) / "runs" / self.variant.name / f"seed{self.seed}"

    def describe(self) -> str:
        return f"{self.variant.describe()} seed {self.seed}"


# ----------------------------------------------------------------------------------------------
# The worker (top level: it pickles)
# ----------------------------------------------------------------------------------------------


def _run_scenario(config: SimConfig, out: Path) -> None:
    from .run import run_scenario

    run_scenario(config, out, progress=False)


def _worker(run_fn: Callable[[SimConfig, Path], object], config: SimConfig, out: str, fresh_restarts: int = 0) -> dict:
    """Run one scenario from scratch into `out`; never raises for a failing run (returns ok False).
    With `fresh_restarts`, also refit the run's dataset from scratch (fresh_fit.json)."""
    path = Path(out)
    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        run_fn(config, path)
        if load_metrics(path, config) is None:
            raise RuntimeError("the run finished without a readable metrics.json")
    except Exception as exc:  # report it; the other runs go on
        wall = time.perf_counter() - t0
        with atomic_write(path / "error.txt") as f:
            f.write(traceback.format_exc())
        return {"ok": False, "error": f"{type(exc).__name__}: {exc}", "wall_s": wall}
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    write_json(path / "wall.json", {"wall_s": wall, "cpu_s": cpu})
    if fresh_restarts and (path / "dataset.npz").exists():
        from ..models.dynamics import Dataset
        from ..models.quality import fresh_fit_quality

        t1 = time.perf_counter()
        quality = fresh_fit_quality(Dataset.load(path / "dataset.npz"), fresh_restarts, seed=config.seed)
        write_json(path / "fresh_fit.json", {"restarts": fresh_restarts, "model_quality": quality,
                                             "seconds": time.perf_counter() - t1})
    return {"ok": True, "wall_s": wall, "cpu_s": cpu}


def _ignore_sigint() -> None:
    """Pool initializer: Ctrl-C is handled by the parent, which then stops the workers."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def load_metrics(path: Path, config: SimConfig | None = None) -> dict | None:
    """The run's metrics.json if it exists, parses and belongs to `config`; else None."""
    try:
        with open(Path(path) / "metrics.json") as f:
            m = json.load(f)
    except (OSError, ValueError):
        return None
    if not isinstance(m, dict) or "model_quality" not in m:
        return None
    if config is not None and (
        m.get("scenario") != config.scenario or m.get("seed") != config.seed
        or m.get("objective", "logdet") != config.objective or m.get("kappa", 0.0) != config.kappa
        or m.get("track") != config.track or m.get("gp_inputs", "paper") != config.gp_inputs
    ):
        return None
    return m


# ----------------------------------------------------------------------------------------------
# The driver
# ----------------------------------------------------------------------------------------------


def reproduce(
    seeds: int,
    jobs: int,
    out: Path,
    *,
    run_fn: Callable[[SimConfig, Path], object] | None = None,
    mp_context: str = "spawn",
    figures: bool = True,
    kappas=(0.0, DEFAULT_KAPPA),
) -> dict:
    """Run every scenario x `seeds` seeds with `jobs` processes into `out`, then write the tables
    and figures; returns the content of table.json. `kappas`: the kappa ablation's values (the
    default kappa is always among them).

    `run_fn(config, run_dir)` replaces `run_scenario` (tests); it must be a picklable top-level
    function. Finished runs (a readable metrics.json) are not redone.
    """
    import multiprocessing

    from tqdm import tqdm

    if seeds < 1 or jobs < 1:
        raise ValueError("seeds and jobs must be >= 1")
    out = Path(out)
    run_fn = run_fn or _run_scenario
    if any(not (math.isfinite(k) and k >= 0) for k in kappas):
        raise ValueError(f"--kappas must be finite numbers >= 0, got {list(kappas)}")
    all_variants = variants(kappas)
    specs = [RunSpec(v, s) for v in all_variants for s in range(seeds)]
    todo = [sp for sp in specs if load_metrics(sp.path(out), sp.config()) is None]
    failures: dict[RunSpec, str] = {}
    # one BLAS thread per worker (set before the spawned workers import numpy)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    bar = tqdm(total=len(specs), initial=len(specs) - len(todo), desc="reproduce", unit="run", file=sys.stderr)
    t_start = time.perf_counter()
    try:
        if todo:
            ctx = multiprocessing.get_context(mp_context)
            pool = ProcessPoolExecutor(max_workers=min(jobs, len(todo)), mp_context=ctx, initializer=_ignore_sigint)
            with pool:
                futures = {pool.submit(_worker, run_fn, sp.config(), str(sp.path(out)),
                                       FRESH_FIT_RESTARTS if sp.variant.name in TABLE_I.values() else 0): sp
                           for sp in todo}
                try:
                    for fut in as_completed(futures):
                        sp = futures[fut]
                        try:
                            res = fut.result()
                        except Exception as exc:  # e.g. the worker process died
                            res = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
                        if not res["ok"]:
                            failures[sp] = res["error"]
                            tqdm.write(f"reproduce: run failed: {sp.describe()}: {res['error']}", file=sys.stderr)
                        bar.update(1)
                        bar.set_postfix(failed=len(failures), refresh=False)
                except BaseException:
                    # Ctrl-C (or any error here): drop the queued runs and stop the running ones;
                    # they have no metrics.json, so the next call redoes them from scratch.
                    procs = list((getattr(pool, "_processes", None) or {}).values())
                    pool.shutdown(wait=False, cancel_futures=True)
                    for proc in procs:
                        proc.terminate()
                    for proc in procs:
                        proc.join(timeout=5)
                    raise
    finally:
        bar.close()
    elapsed = time.perf_counter() - t_start

    runs = {v: [load_metrics(RunSpec(v, s).path(out), RunSpec(v, s).config()) for s in range(seeds)] for v in all_variants}
    walls = {v: [_wall(RunSpec(v, s).path(out)) for s in range(seeds)] for v in all_variants}
    fresh = {v.name: [_read_json(RunSpec(v, s).path(out) / "fresh_fit.json") for s in range(seeds)]
             for v in all_variants if v.name in TABLE_I.values()}
    missing = []
    for v in all_variants:
        for s in range(seeds):
            if runs[v][s] is None:
                sp = RunSpec(v, s)
                missing.append(
                    {"scenario": v.scenario, "objective": v.objective, "kappa": v.kappa, "track": v.track, "seed": s,
                     "reason": failures.get(sp, "no metrics.json (not run or interrupted)")}
                )
    table = build_table(runs, walls, seeds, jobs, missing, kappas, fresh)
    table["this_call"] = {"runs_done": len(todo), "runs_failed": len(failures), "wall_s": elapsed, "jobs": jobs}
    write_json(out / "table.json", table)
    with atomic_write(out / "table.md") as f:
        f.write(render_markdown(table))
    if figures:
        make_figures(out)
        make_kappa_figure(out, table)
        make_calibration_figure(out, table)
    if failures:
        print(f"reproduce: {len(failures)} of {len(todo)} runs failed; see {out / 'table.md'} (missing runs)", file=sys.stderr)
    print(f"reproduce: tables in {out / 'table.md'} and {out / 'table.json'}", file=sys.stderr)
    return table


def _read_json(path: Path) -> dict | None:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def _wall(path: Path) -> dict:
    """{"wall_s", "cpu_s"} of a run (None where unknown)."""
    try:
        with open(path / "wall.json") as f:
            w = json.load(f)
    except (OSError, ValueError):
        w = {}
    get = lambda k: float(w[k]) if isinstance(w, dict) and isinstance(w.get(k), (int, float)) else None  # noqa: E731
    return {"wall_s": get("wall_s"), "cpu_s": get("cpu_s")}


# ----------------------------------------------------------------------------------------------
# Statistics
# ----------------------------------------------------------------------------------------------


def t_interval(values) -> dict:
    """{"mean", "lo", "hi"}: the 95 % t-interval of the mean of the non-missing values
    (lo = hi = None with fewer than two values; all None with none)."""
    from scipy import stats

    xs = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    n = len(xs)
    if n == 0:
        return {"mean": None, "lo": None, "hi": None}
    mean = sum(xs) / n
    if n < 2:
        return {"mean": mean, "lo": None, "hi": None}
    sd = math.sqrt(sum((x - mean) ** 2 for x in xs) / (n - 1))
    half = float(stats.t.ppf(0.975, n - 1)) * sd / math.sqrt(n)
    return {"mean": mean, "lo": mean - half, "hi": mean + half}


def _quality_value(m: dict | None, gp: str, metric: str) -> float | None:
    if m is None:
        return None
    v = m.get("model_quality", {}).get(gp, {}).get(metric)
    return None if v is None or not math.isfinite(float(v)) else float(v)


def quality_block(metrics: list[dict | None]) -> dict:
    """{gp: {rmse|mae: {mean, lo, hi, per_seed}}}; per_seed is aligned with the seeds (None = missing)."""
    out = {}
    for gp in GPS:
        out[gp] = {}
        for metric in METRICS:
            per_seed = [_quality_value(m, gp, metric) for m in metrics]
            out[gp][metric] = {**t_interval(per_seed), "per_seed": per_seed}
    return out


def _percentile(xs: list[float], q: float) -> float | None:
    import numpy as np

    return float(np.percentile(xs, q)) if xs else None


def _paired(a: list, b: list) -> tuple[int, int]:
    """(seeds where a < b, seeds where both exist)."""
    pairs = [(x, y) for x, y in zip(a, b) if x is not None and y is not None]
    return sum(x < y for x, y in pairs), len(pairs)


# ----------------------------------------------------------------------------------------------
# The tables
# ----------------------------------------------------------------------------------------------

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


def _learning_safety(m: dict | None, key: str):
    if m is None:
        return None
    st = m.get("safety", {}).get("learning")
    if st is None:  # a run without the learning phase's counts
        return None
    return st.get(key)


def safety_block(ms: list) -> dict:
    """The learning phase's safety over runs: crashes (the car's centre left the track; it is put
    back on the centre line), steps with part of the body beyond a border, and the worst clearance
    (distance of the centre from the nearer border; negative = outside)."""
    per_seed = {key: [_learning_safety(m, key) for m in ms] for key in ("crashes", "steps_body_outside", "min_clearance")}
    crashes = [c for c in per_seed["crashes"] if c is not None]
    body = [b for b in per_seed["steps_body_outside"] if b is not None]
    clearance = [c for c in per_seed["min_clearance"] if c is not None]
    return {
        "crashes": sum(crashes), "runs_with_crash": sum(c > 0 for c in crashes), "runs": len(crashes),
        "steps_body_outside": sum(body), "runs_with_body_outside": sum(b > 0 for b in body),
        "min_clearance_median": _percentile(clearance, 50), "min_clearance_min": min(clearance) if clearance else None,
        "per_seed": per_seed,
    }


def _scp_median(ms: list, phase: str, key: str = "step_ms_median") -> float | None:
    """Median across runs of each run's median SCP time (or iterations) in `phase`."""
    xs = [float(st[key]) for m in ms if m is not None
          for st in [m.get("scp", {}).get(phase)] if st and st.get(key) is not None]
    return _percentile(xs, 50)


def kappa_ablation(by_name: dict, kappas) -> dict:
    """{track: {kappa: {AL, non-AL, AL_vs_nonAL}}} for the online runs of the kappa ablation."""
    out = {}
    for track in SAFETY_TRACKS:
        out[track] = {}
        for kappa in kappas:
            arms = {label: by_name[safety_variant(sc, track, kappa).name]
                    for label, sc in (("AL", "online-al"), ("non-AL", "online-noal"))}
            entry = {"kappa": kappa}
            for label, ms in arms.items():
                entry[label] = {"safety": safety_block(ms), "quality": quality_block(ms),
                                "learning_ms_median": _scp_median(ms, "learning"),
                                "learning_iterations_median": _scp_median(ms, "learning", "iterations_median")}
            ok, parts, data = _compare(entry["AL"]["quality"], entry["non-AL"]["quality"], "AL", "non-AL")
            entry["AL_vs_nonAL"] = {"holds": ok, "evidence": "; ".join(parts), "data": data}
            out[track][f"{kappa:g}"] = entry
    return out


CALIBRATION_PHASES = ("learning", "racing", "test")


def calibration_block(ms: list) -> dict:
    """The runs' calibration counts pooled: {phase: {"one_step": {gp: coverage}, "horizon": {k: coverage}}}
    (`_calibration.pooled`), for the phases the runs have."""
    out = {}
    for phase in CALIBRATION_PHASES:
        cals = [c for m in ms if m for c in [m.get("calibration", {}).get(phase)] if c]
        if cals:
            steps = sorted({k for c in cals for k in c["horizon"]}, key=int)
            out[phase] = {"one_step": {gp: pooled([c["one_step"].get(gp) for c in cals]) for gp in GPS},
                          "horizon": {k: pooled([c["horizon"].get(k) for c in cals]) for k in steps}}
    return out


def fresh_fit_block(ms: list, fresh: list) -> dict:
    """Per GP: the in-loop final models' Table I RMSE against a fit from scratch to the same dataset
    (`FRESH_FIT_RESTARTS` fresh restarts), and the seeds where the in-loop model is over 10 % worse."""
    out = {}
    for gp in GPS:
        pairs = [(s, a, b) for s, (m, f) in enumerate(zip(ms, fresh))
                 for a, b in [(_quality_value(m, gp, "rmse"), _quality_value(f, gp, "rmse"))]
                 if a is not None and b is not None]
        out[gp] = {
            "datasets": len(pairs),
            "in_loop_mean": t_interval([a for _, a, _ in pairs])["mean"],
            "fresh_mean": t_interval([b for _, _, b in pairs])["mean"],
            "within_10pct": sum(a <= 1.1 * b for _, a, b in pairs),
            "worse_seeds": {s: a / b for s, a, b in pairs if a > 1.1 * b},
        }
    return out


def build_table(runs: dict, walls: dict, seeds: int, jobs: int, missing: list, kappas=(0.0, DEFAULT_KAPPA),
                fresh: dict | None = None) -> dict:
    by_name = {v.name: ms for v, ms in runs.items()}
    fresh = fresh or {}

    model_quality = {label: quality_block(by_name[name]) for label, name in TABLE_I.items()}
    calibration = {label: calibration_block(by_name[name]) for label, name in TABLE_I.items()}
    fresh_fit = {label: fresh_fit_block(by_name[name], fresh.get(name, [None] * seeds)) for label, name in TABLE_I.items()}

    def race_counts(ms: list, tracks) -> dict:
        out = {}
        for track in tracks:
            rs = [m["races"][track] for m in ms if m is not None and track in m.get("races", {})]
            out[track] = {
                "completed": sum(bool(r.get("completed")) for r in rs),
                "crashed": sum(bool(r.get("crashed")) for r in rs),
                "runs": len(rs),
            }
        return out

    races = {label: race_counts(by_name[sc], TRACKS[sc]) for label, sc in MODEL_TYPES.items()}
    learning_safety = {label: safety_block(by_name[sc]) for label, sc in MODEL_TYPES.items()}

    # With no information term gamma weighs nothing: online-al with objective none *is* online-noal
    # (the same configuration, bit for bit), so that run is not repeated.
    abl_names = {
        obj: {"logdet": "online-al", "none": "online-noal"}.get(obj, f"online-al-{obj}") for obj in ABLATION
    }
    ablation = {obj: quality_block(by_name[n]) for obj, n in abl_names.items()}
    ablation_races = {obj: race_counts(by_name[n], ("upenn", "ucb")) for obj, n in abl_names.items()}
    ablation_learning_safety = {obj: safety_block(by_name[n]) for obj, n in abl_names.items()}

    scp_ms, scp_detail = {}, {}
    for label, sources, _paper in SCP_PHASES:
        medians, p90s = [], []
        for name, phase in sources:
            for m in by_name.get(name, []):
                st = (m or {}).get("scp", {}).get(phase)
                if st and st.get("step_ms_median") is not None:
                    medians.append(float(st["step_ms_median"]))
                    if st.get("step_ms_p90") is not None:
                        p90s.append(float(st["step_ms_p90"]))
        scp_ms[label] = {"median": _percentile(medians, 50), "p90": _percentile(medians, 90)}
        scp_detail[label] = {"samples": len(medians), "median_of_run_p90": _percentile(p90s, 50)}

    wall = {}
    for v, ws in walls.items():
        w = [x["wall_s"] for x in ws if x["wall_s"] is not None]
        c = [x["cpu_s"] for x in ws if x["cpu_s"] is not None]
        wall[v.name] = {"median": _percentile(w, 50), "max": max(w) if w else None, "runs": len(w),
                        "cpu_median": _percentile(c, 50), "cpu_max": max(c) if c else None}
    per_seed_cost = sum(w["median"] for w in wall.values() if w["median"] is not None)
    per_seed_cpu = sum(w["cpu_median"] for w in wall.values() if w["cpu_median"] is not None)

    table = {
        "seeds": seeds,
        "interval": T_INTERVAL,
        "model_quality": model_quality,
        "races": races,
        "learning_safety": learning_safety,
        "calibration": calibration,
        "fresh_fit": fresh_fit,
        "fresh_fit_restarts": FRESH_FIT_RESTARTS,
        "scp_ms": scp_ms,
        "scp_ms_detail": scp_detail,
        "ablation": ablation,
        "ablation_races": ablation_races,
        "ablation_learning_safety": ablation_learning_safety,
        "default_kappa": DEFAULT_KAPPA,
        "kappa_ablation": kappa_ablation(by_name, _kappa_list(kappas)),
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
        "missing": missing,
        "paper": {
            "table_I": {k: dict(zip(["gp_x.rmse", "gp_x.mae", "gp_y.rmse", "gp_y.mae", "gp_theta.rmse", "gp_theta.mae"], v))
                        for k, v in PAPER_TABLE_I.items()},
            "scp_s": {label: p for label, _s, p in SCP_PHASES if p is not None},
        },
    }
    table["claims"] = claims(table)
    return table


def _mean(block: dict, gp: str, metric: str = "rmse"):
    return block[gp][metric]["mean"]


def _compare(a: dict, b: dict, name_a: str, name_b: str) -> tuple[bool, list[str], dict]:
    """a more accurate than b: lower mean RMSE on every GP and lower in most paired seeds."""
    ok, parts, data = True, [], {}
    for gp in GPS:
        ma, mb = _mean(a, gp), _mean(b, gp)
        wins, n = _paired(a[gp]["rmse"]["per_seed"], b[gp]["rmse"]["per_seed"])
        good = ma is not None and mb is not None and ma < mb and n > 0 and wins > n / 2
        ok &= good
        parts.append(f"{gp}: mean RMSE {_f(ma)} vs {_f(mb)}, {name_a} lower in {wins}/{n} seeds")
        data[gp] = {"mean_a": ma, "mean_b": mb, "wins": wins, "pairs": n, "holds": good}
    return ok, parts, data


def claims(table: dict) -> dict:
    q, races, lc = table["model_quality"], table["races"], table["learning_safety"]
    out = {}

    for key, (a, b) in {"a_OE_vs_RE": ("OE", "RE"), "a_AL_vs_nonAL": ("AL", "non-AL")}.items():
        ok, parts, data = _compare(q[a], q[b], a, b)
        out[key] = {
            "claim": f"{a} models are more accurate than {b} (RMSE, each GP, in the mean and in most paired seeds)",
            "holds": ok, "evidence": "; ".join(parts), "data": data,
        }

    def laps(label):
        r = races[label]
        return (sum(t["completed"] for t in r.values()), sum(t["crashed"] for t in r.values()), sum(t["runs"] for t in r.values()))

    def unfinished(c):
        return c[2] - c[0] - c[1]

    for label in ("OE", "AL"):
        c = laps(label)
        out[f"b_{label}_finish"] = {
            "claim": f"{label} models finish every race lap without crashing",
            "holds": c[2] > 0 and c[0] == c[2],
            "evidence": f"{c[0]}/{c[2]} laps completed, {c[1]} crashed, {unfinished(c)} not finished (time-out)",
        }
    for worse, better in (("RE", "OE"), ("non-AL", "AL")):
        w, b = laps(worse), laps(better)
        out[f"b_{worse.replace('-', '')}_crash_more"] = {
            "claim": f"{worse} models crash more often in the race laps than {better}",
            "holds": w[1] > b[1],
            "evidence": (f"crashed laps {worse} {w[1]}/{w[2]} vs {better} {b[1]}/{b[2]}; laps not finished without a "
                         f"crash (time-out): {worse} {unfinished(w)}, {better} {unfinished(b)}"),
        }
    out["b_AL_learning_safe"] = {
        "claim": "AL keeps the car on the track while it learns (paper: 'the safety condition is guaranteed')",
        "holds": lc["AL"]["runs"] > 0 and lc["AL"]["crashes"] == 0,
        "evidence": (f"kappa {DEFAULT_KAPPA:g}: crashes during learning: AL {lc['AL']['crashes']} in "
                     f"{lc['AL']['runs_with_crash']}/{lc['AL']['runs']} runs; "
                     f"non-AL {lc['non-AL']['crashes']} in {lc['non-AL']['runs_with_crash']}/{lc['non-AL']['runs']} runs"),
    }
    for track, by_kappa in table["kappa_ablation"].items():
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

    abl = table["ablation"]
    ok_m, parts_m, data_m = _compare(abl["logdet"], abl["marginal"], "logdet", "marginal")
    ok_v, parts_v, data_v = _compare(abl["logdet"], abl["variance"], "logdet", "variance")
    _ok_n, parts_n, data_n = _compare(abl["logdet"], abl["none"], "logdet", "none")
    out["c_logdet_best"] = {
        "claim": "the exact joint entropy (logdet) gives better data than marginal and variance (online-al, RMSE each GP)",
        "holds": ok_m and ok_v,
        "evidence": "vs marginal: " + "; ".join(parts_m) + ". vs variance: " + "; ".join(parts_v)
        + ". (for reference, vs none: " + "; ".join(parts_n) + ")",
        "data": {"marginal": data_m, "variance": data_v, "none": data_n},
    }
    return out


# ----------------------------------------------------------------------------------------------
# table.md
# ----------------------------------------------------------------------------------------------


def _f(x, digits: int = 3) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def _cell(s: dict, digits: int = 3) -> str:
    if s["mean"] is None:
        return "—"
    if s["lo"] is None:
        return _f(s["mean"], digits)
    return f"{_f(s['mean'], digits)} [{_f(s['lo'], digits)}, {_f(s['hi'], digits)}]"


def _n(block: dict) -> int:
    return sum(v is not None for v in block["gp_x"]["rmse"]["per_seed"])


def _safety_rows(blocks: dict) -> list[str]:
    rows = ["| model | runs with a crash | crashes | runs with the body outside | steps body outside "
            "| worst clearance (m), median / min |", "|---|---|---|---|---|---|"]
    for label, c in blocks.items():
        if not c["runs"]:  # OE and RE learn in a free area
            continue
        rows.append(f"| {label} | {c['runs_with_crash']}/{c['runs']} | {c['crashes']} | {c['runs_with_body_outside']}/{c['runs']} "
                    f"| {c['steps_body_outside']} | {_f(c['min_clearance_median'])} / {_f(c['min_clearance_min'])} |")
    return rows


def _quality_rows(blocks: dict, paper: dict | None) -> list[str]:
    head = "| model | source | GP_x RMSE | GP_x MAE | GP_y RMSE | GP_y MAE | GP_θ RMSE | GP_θ MAE |"
    rows = [head, "|" + "---|" * 8]
    for label, block in blocks.items():
        cells = [_cell(block[gp][m]) for gp in GPS for m in METRICS]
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
                rows.append(f"| {label} | {gp} | {_f(f['in_loop_mean'], 4)} | {_f(f['fresh_mean'], 4)} | "
                            f"{f['within_10pct']}/{f['datasets']} | {worse} |")
    rows.append("")
    return rows


def render_markdown(t: dict) -> str:
    L = []
    add = L.append
    add(f"# RHALC reproduction: {t['seeds']} seeds per scenario\n")
    add("Each cell: mean over seeds [95 % interval]. Interval: " + t["interval"] + ". "
        "MAE is the maximum absolute error on the grid (as in the paper). Errors of the GP means against the "
        "true increments on the Table I grid (20 points per input).\n")

    add("## Table I: model quality\n")
    L.extend(_quality_rows(t["model_quality"], PAPER_TABLE_I))
    add("")
    add("OE = oed, RE = random (25 initial points + 50 learning steps in a free 8 m box); "
        "AL = online-al, non-AL = online-noal (50 initial points + 100 learning steps on upenn). "
        "The GPs take the mid-step speed (v_k + v_k+1) / 2, which carries the acceleration held over the step; "
        "rows marked (paper inputs) take the paper's v_k. The grid has a = 0, where both are the same.\n")
    L.extend(_calibration_section(t))
    L.extend(_fresh_fit_section(t))

    add("## Race laps\n")
    add("| model | track | completed | crashed | not finished (time-out) | runs |")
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

    add("## SCP time per control step\n")
    add("Ours: median and 90th percentile, across runs, of each run's median step time in that phase (ms). "
        "The paper reports a mean per step (s) on a 3.0 GHz i5 in Julia.\n")
    add("| phase | paper (s) | ours median (ms) | ours p90 across runs (ms) | median of per-run p90 (ms) | samples |")
    add("|---|---|---|---|---|---|")
    for label, _src, paper in SCP_PHASES:
        s, d = t["scp_ms"][label], t["scp_ms_detail"][label]
        add(f"| {label} | {paper or '—'} | {_f(s['median'], 1)} | {_f(s['p90'], 1)} | {_f(d['median_of_run_p90'], 1)} | {d['samples']} |")
    add("")
    add("The runner records SCP times per phase, not per track, so the offline race time pools UCB and UPenn "
        "(and OE and RE models).\n")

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
                    f"{sf['steps_body_outside']} | {_f(sf['min_clearance_median'])} / {_f(sf['min_clearance_min'])} | "
                    + " | ".join(_cell(q[gp]["rmse"]) for gp in GPS)
                    + f" | {_f(e[arm]['learning_ms_median'], 1)} | {_f(e[arm]['learning_iterations_median'], 0)} |")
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

    add("## The paper's claims\n")
    for key, c in t["claims"].items():
        verdict = "**holds**" if c["holds"] else "**does not hold**"
        add(f"- ({key.split('_')[0]}) {c['claim']}: {verdict}. {c['evidence']}.")
    add("")

    add("## Wall time per run\n")
    add("| run | wall median (s) | wall max (s) | cpu median (s) | cpu max (s) | runs timed |")
    add("|---|---|---|---|---|---|")
    for name, w in t["wall_s"].items():
        add(f"| {name} | {_f(w['median'], 1)} | {_f(w['max'], 1)} | {_f(w['cpu_median'], 1)} | {_f(w['cpu_max'], 1)} | {w['runs']} |")
    p = t["projection"]
    add("")
    add(f"One seed of every run: {_f(p['per_seed_all_variants_s'], 0)} s wall, {_f(p['per_seed_all_variants_cpu_s'], 0)} s cpu "
        f"(sums of medians). Projected `--seeds 10 --jobs 2`: about {_f(p['seeds10_jobs2_s'] / 60, 1)} min at this call's "
        f"load, {_f(p['seeds10_jobs2_cpu_s'] / 60, 1)} min with two free cores (ideal split over the jobs). "
        + (f"This call: {t['this_call']['runs_done']} runs in {_f(t['this_call']['wall_s'] / 60, 1)} min." if "this_call" in t else "")
        + "\n")

    add("## Missing runs\n")
    if not t["missing"]:
        add("None: every run finished.")
    else:
        add("| scenario | variant | seed | reason |")
        add("|---|---|---|---|")
        for m in t["missing"]:
            reason = str(m["reason"]).replace("|", "\\|").replace("\n", " ")
            add(f"| {m['scenario']} | {m['objective']}, kappa {m['kappa']:g}{', ' + m['track'] if m['track'] else ''} "
                f"| {m['seed']} | {reason} |")
        add("")
        add("Means and intervals above are over the runs that finished; rerun the same command to redo the missing ones.")
    add("")
    return "\n".join(L)


# ----------------------------------------------------------------------------------------------
# Figures (seed 0), laid out like the paper's Figs. 2 and 3
# ----------------------------------------------------------------------------------------------


def read_trajectory(path: Path) -> list[dict] | None:
    try:
        with open(path, newline="") as f:
            return list(csv.DictReader(f))
    except OSError:
        return None


def _panel(ax, rows: list[dict] | None, track_name: str, title: str, colour_by_phase: bool, phases=None,
           stalled: bool = False) -> None:
    import numpy as np

    from ..sim.scenarios import PHASE_COLOURS
    from .run import draw_track
    from ..track.geometry import Track

    track = Track.from_name(track_name)
    draw_track(ax, track)
    ax.set_title(title, fontsize=10)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if rows is None:
        ax.text(0.5, 0.5, "run missing", transform=ax.transAxes, ha="center", va="center", color="red")
        return
    rows = [r for r in rows if r["track"] == track_name and (phases is None or r["phase"] in phases)]
    if not rows:
        ax.text(0.5, 0.5, "no laps on this track", transform=ax.transAxes, ha="center", va="center", color="red")
        return
    # The row of a crash holds the state after the car was put back on the centre line; the crash
    # point itself is c(s) + lateral * n(s) from the row's s and lateral. Break the path there.
    xs, ys, ph, crash_pts = [], [], [], []
    for r in rows:
        if r["crashed"] == "True":
            p = track.lift(float(r["s"]), float(r["lateral"]))
            crash_pts.append(p)
            xs += [p[0], np.nan]
            ys += [p[1], np.nan]
            ph += [r["phase"], r["phase"]]
        xs.append(float(r["x"]))
        ys.append(float(r["y"]))
        ph.append(r["phase"])
    xs, ys = np.array(xs), np.array(ys)
    if colour_by_phase:
        names = list(dict.fromkeys(ph))
        for name in names:
            # each phase's points plus the first point of the next phase, so the path stays joined
            mask = np.array([p == name for p in ph])
            ext = mask.copy()
            ext[1:] |= mask[:-1]
            px, py = np.where(ext, xs, np.nan), np.where(ext, ys, np.nan)
            ax.plot(px, py, color=PHASE_COLOURS.get(name, "C0"), lw=1.3, label=name)
    else:
        ax.plot(xs, ys, color="#1f77b4", lw=1.3, label="car")
    if crash_pts:
        c = np.array(crash_pts)
        ax.plot(c[:, 0], c[:, 1], "x", color="black", ms=9, mew=2, label=f"crash ({len(c)})")
    if stalled:
        ax.plot(xs[-1], ys[-1], "s", color="#ff7f0e", ms=8, mfc="none", mew=2, label="end (lap not finished)")
    ax.plot([], [], color="#bbbbbb", ls="--", lw=0.8, label="reference (centre line)")
    ax.legend(loc="best", fontsize=7)


def _unfinished(metrics: dict | None, track: str) -> bool:
    r = (metrics or {}).get("races", {}).get(track)
    return bool(r) and not r["completed"] and not r["crashed"]


def _race_verdict(metrics: dict | None, track: str) -> str:
    if metrics is None or track not in metrics.get("races", {}):
        return ""
    r = metrics["races"][track]
    return "lap completed" if r["completed"] else ("crashed" if r["crashed"] else "lap not finished")


def make_figures(out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    runs = out / "runs"

    def load(name):
        d = runs / name / "seed0"
        m = load_metrics(d)
        return (read_trajectory(d / "trajectory.csv") if m is not None else None), m

    oe, oe_m = load("oed")
    re_, re_m = load("random")
    fig, axes = plt.subplots(2, 2, figsize=(11, 10.5))
    for i, track in enumerate(("upenn", "ucb")):
        for j, (label, rows, m) in enumerate((("optimal experiment (OE)", oe, oe_m), ("randomised experiment (RE)", re_, re_m))):
            _panel(axes[i, j], rows, track, f"Offline learning, {label}: race on {track}\n{_race_verdict(m, track)}",
                   colour_by_phase=False, phases={"racing"}, stalled=_unfinished(m, track))
    fig.suptitle("Offline learning (seed 0): race laps with the learned models (cf. paper Fig. 2)")
    fig.tight_layout()
    with atomic_write(out / "fig_offline.png", "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)

    al, al_m = load("online-al")
    nal, nal_m = load("online-noal")
    fig, axes = plt.subplots(2, 2, figsize=(11, 10.5))
    for j, (label, rows, m) in enumerate((("with active learning (AL)", al, al_m), ("without active learning (non-AL)", nal, nal_m))):
        lc = "" if m is None else f", {m.get('learning_crashes', 0)} crash(es) while learning"
        _panel(axes[0, j], rows, "upenn", f"Online learning on upenn, {label}\n{_race_verdict(m, 'upenn')}{lc}",
               colour_by_phase=True, stalled=_unfinished(m, "upenn"))
        _panel(axes[1, j], rows, "ucb", f"Testing on ucb, {label}\n{_race_verdict(m, 'ucb')}", colour_by_phase=True,
               stalled=_unfinished(m, "ucb"))
    fig.suptitle("Simultaneous learning and control (seed 0) (cf. paper Fig. 3)")
    fig.tight_layout()
    with atomic_write(out / "fig_online.png", "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)


def make_kappa_figure(out: Path, table: dict) -> None:
    """fig_kappa.png: per learning track, the share of runs that left the track while learning and
    the mean RMSE of each GP, against kappa, for AL (gamma 10) and non-AL (gamma 0)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ablation = table["kappa_ablation"]
    fig, axes = plt.subplots(2, len(ablation), figsize=(5.5 * len(ablation), 8), squeeze=False)
    for j, (track, by_kappa) in enumerate(ablation.items()):
        kappas = [e["kappa"] for e in by_kappa.values()]
        top, bottom = axes[0, j], axes[1, j]
        for arm, style in (("AL", dict(ls="-", marker="o")), ("non-AL", dict(ls="--", marker="s", mfc="none"))):
            safety = [e[arm]["safety"] for e in by_kappa.values()]
            share = [s["runs_with_crash"] / s["runs"] if s["runs"] else float("nan") for s in safety]
            top.plot(kappas, share, color="black", label=f"{arm} (gamma {10 if arm == 'AL' else 0})", **style)
            for gp, colour in zip(GPS, ("C0", "C1", "C2")):
                rmse = [e[arm]["quality"][gp]["rmse"]["mean"] for e in by_kappa.values()]
                bottom.plot(kappas, [float("nan") if r is None else r for r in rmse], color=colour,
                            label=f"{arm} {gp}", **style)
        top.axvline(table["default_kappa"], color="grey", lw=0.8, ls=":", label="default kappa")
        top.set_title(f"learning on {track}: runs that left the track while learning")
        top.set_ylabel("share of runs")
        top.set_ylim(-0.03, 1.03)
        bottom.axvline(table["default_kappa"], color="grey", lw=0.8, ls=":")
        bottom.set_title(f"learning on {track}: model RMSE (mean over seeds)")
        bottom.set_ylabel("RMSE on the Table I grid")
        for ax in (top, bottom):
            ax.set_xlabel("kappa")
            ax.legend(fontsize=7)
    fig.suptitle(f"Uncertainty-aware track margins: the kappa ablation ({table['seeds']} seeds; kappa 0 = the paper)")
    fig.tight_layout()
    with atomic_write(Path(out) / "fig_kappa.png", "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)


def make_calibration_figure(out: Path, table: dict) -> None:
    """fig_calibration.png: reliability curves, the observed share of errors inside k sigma against
    the share a calibrated Gaussian gives, per GP (one step) and for the horizon's last position,
    for each Table I row without the paper's inputs; learning solid, racing and test dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(19, 5))
    titles = [f"{gp}: one-step errors" for gp in GPS] + ["position at the horizon's end"]
    for ax, title in zip(axes, titles):
        ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls=":", label="calibrated")
        ax.set_title(title)
        ax.set_xlabel("expected share inside k sigma")
        ax.set_ylabel("observed share")
        ax.set_aspect("equal")
    for i, label in enumerate(MODEL_TYPES):
        for phase, c in table["calibration"].get(label, {}).items():
            style = dict(color=f"C{i}", ls="-" if phase == "learning" else "--", marker="o", ms=3)
            steps = list(c["horizon"])
            blocks = [c["one_step"][gp] for gp in GPS] + [c["horizon"][steps[-1]] if steps else None]
            for ax, b in zip(axes, blocks):
                if b:
                    keys = list(b["coverage"])
                    ax.plot([b["expected"][k] for k in keys], [b["coverage"][k] for k in keys],
                            label=f"{label}, {phase}", **style)
    for ax in axes:
        ax.legend(fontsize=7)
    fig.suptitle(f"Calibration of the learned models ({table['seeds']} seeds, pooled)")
    fig.tight_layout()
    with atomic_write(Path(out) / "fig_calibration.png", "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)
