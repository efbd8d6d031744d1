"""Running the specs in a process pool, and reading a run's folder back.

A run whose metrics.json exists, parses and belongs to its spec is finished and not redone; any
other run folder is wiped and redone. The worker `_worker` is a pure top-level function (config
in, files out), so it pickles for a process pool (or a cluster engine later). A failing run is
reported (error.txt in its folder) and the others go on; Ctrl-C stops the pool and its workers."""

from __future__ import annotations

import shutil
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Callable

from ...files import atomic_write, read_json, write_json
from ...sim.config import SimConfig
from .specs import RunSpec

RunFn = Callable[[SimConfig, Path], object]
"""`run_fn(config, run_dir)`: one run into its folder (`run_scenario` or a test's fake)."""


def load_metrics(path: Path, config: SimConfig | None = None) -> dict | None:
    """The run's metrics.json if it exists, parses and belongs to `config`; else None."""
    m = read_json(Path(path) / "metrics.json")
    if not isinstance(m, dict) or "model_quality" not in m:
        return None
    if config is not None and (
        m.get("scenario") != config.scenario or m.get("seed") != config.seed
        or m.get("objective", "logdet") != config.objective or m.get("kappa", 0.0) != config.kappa
        or m.get("track") != config.track or m.get("gp_inputs", "paper") != config.gp_inputs
    ):
        return None
    return m


def read_wall(path: Path) -> dict:
    """{"wall_s", "cpu_s"} of a run (None where unknown)."""
    w = read_json(Path(path) / "wall.json")

    def get(k):
        return float(w[k]) if isinstance(w, dict) and isinstance(w.get(k), (int, float)) else None

    return {"wall_s": get("wall_s"), "cpu_s": get("cpu_s")}


def _run_scenario(config: SimConfig, out: Path) -> None:
    from ..run import run_scenario

    run_scenario(config, out, progress=False)


def _fresh_fit(path: Path, restarts: int, seed: int) -> None:
    """Refit the run's dataset from scratch (fresh_fit.json beside metrics.json)."""
    from ...models.dynamics import Dataset
    from ...models.quality import fresh_fit_quality

    t1 = time.perf_counter()
    quality = fresh_fit_quality(Dataset.load(path / "dataset.npz"), restarts, seed=seed)
    write_json(path / "fresh_fit.json", {"restarts": restarts, "model_quality": quality,
                                         "seconds": time.perf_counter() - t1})


def _worker(run_fn: RunFn, config: SimConfig, out: str, fresh_restarts: int = 0) -> dict:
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
        _fresh_fit(path, fresh_restarts, config.seed)
    return {"ok": True, "wall_s": wall, "cpu_s": cpu}


def _init_worker() -> None:
    """Pool initializer: one BLAS thread per worker (the workers already share the cores), and
    Ctrl-C ignored (the parent handles it and then stops the workers)."""
    import signal

    from ...threads import limit_blas_threads

    limit_blas_threads(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _stop(pool: ProcessPoolExecutor) -> None:
    """Drop the queued runs and stop the running ones; they have no metrics.json, so the next
    call redoes them from scratch."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        proc.terminate()
    for proc in procs:
        proc.join(timeout=5)


def run_pool(todo: list[RunSpec], jobs: int, out: Path, run_fn: RunFn | None = None, mp_context: str = "spawn",
             bar=None) -> dict[RunSpec, str]:
    """Run `todo` with `jobs` worker processes into `out`; returns the error of each failed run.
    `bar` (tqdm) advances by one per finished run."""
    import multiprocessing

    from tqdm import tqdm

    failures: dict[RunSpec, str] = {}
    if not todo:
        return failures
    run_fn = run_fn or _run_scenario
    ctx = multiprocessing.get_context(mp_context)
    pool = ProcessPoolExecutor(max_workers=min(jobs, len(todo)), mp_context=ctx, initializer=_init_worker)
    with pool:
        futures = {pool.submit(_worker, run_fn, sp.config(), str(sp.path(out)), sp.fresh_restarts): sp for sp in todo}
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
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(failed=len(failures), refresh=False)
        except BaseException:  # Ctrl-C (or any error here)
            _stop(pool)
            raise
    return failures
