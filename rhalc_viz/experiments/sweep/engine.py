"""Running a list of runs, in local processes (the default) or on a Dask cluster, resuming finished ones.

A run is a `Task`: its configuration and its folder under the output folder. `execute` runs it in a
temporary folder on whichever machine gets it and returns the files' bytes (an `Outcome`); the
client writes them with `store`, metrics.json last. So no shared file system is needed, and a run
folder whose metrics.json exists, parses and belongs to the task's configuration is finished
(`load_metrics`) and not redone; any other run folder is wiped and redone.

A failing run returns its traceback (error.txt in its folder) and the others go on. On Dask, a run
whose worker dies is rescheduled by the scheduler on another worker (up to
`distributed.scheduler.allowed-failures` times), so only that run is lost and redone. Ctrl-C stops
the local workers, or cancels the cluster's runs; the interrupted runs have no metrics.json and the
next call redoes them.
"""

from __future__ import annotations

import dataclasses
import shutil
import sys
import tempfile
import time
import traceback
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path, PurePosixPath
from typing import Callable, Protocol

from ...files import atomic_write, jsonable, read_json, write_json
from ...sim.config import SimConfig
from ...sim.metrics import RunMetrics

RunFn = Callable[[SimConfig, Path], object]
"""`run_fn(config, run_dir)`: one run into its folder (`run_scenario` or a test's fake); a
picklable top-level function."""
CONNECT_TIMEOUT_S = 10
"""How long the client waits for a Dask scheduler to answer."""


@dataclasses.dataclass(frozen=True)
class Task:
    """One run: its configuration and where its files go."""

    config: SimConfig
    folder: str
    """The run's folder relative to the output folder, '/'-separated (runs/<name>/seed<s>)."""
    label: str
    """How messages name the run ("online-al (objective marginal) seed 3")."""
    fresh_restarts: int = 0
    """After the run, refit its dataset from scratch with this many restarts (fresh_fit.json); 0 = no."""

    def path(self, out: Path) -> Path:
        return Path(out).joinpath(*PurePosixPath(self.folder).parts)


@dataclasses.dataclass(frozen=True)
class Outcome:
    """What a run sends back to the client: its files, or the reason it failed."""

    ok: bool
    files: dict[str, bytes]
    """File name ('/'-separated, relative to the run folder) -> content; error.txt for a failed run."""
    error: str | None = None
    """One line: the exception of a failed run."""
    wall_s: float | None = None


@dataclasses.dataclass(frozen=True)
class Executed:
    """What one call of `run_tasks` did."""

    runs_done: int
    """Runs started (the unfinished ones)."""
    failures: dict[Task, str]
    """The error of each failed run."""
    wall_s: float


def _agrees(recorded, expected) -> bool:
    """The recorded configuration agrees with the expected one on every field it records (a field
    added to `SimConfig` since the run was made does not make it unfinished)."""
    if isinstance(recorded, dict) and isinstance(expected, dict):
        return all(_agrees(v, expected[k]) for k, v in recorded.items() if k in expected)
    return recorded == expected


def load_metrics(path: Path, config: SimConfig | None = None) -> RunMetrics | None:
    """The run's metrics.json if it exists, parses and belongs to `config`; else None."""
    values = read_json(Path(path) / "metrics.json")
    try:
        m = RunMetrics.from_dict(values)
    except (TypeError, AttributeError):  # not a run's metrics
        return None
    if m is None or config is None:
        return m
    if (m.scenario, m.seed, m.objective, m.kappa, m.track, m.gp_inputs) != (
            config.scenario, config.seed, config.objective, config.kappa, config.track, config.gp_inputs):
        return None
    if m.config is not None and not _agrees(m.config, jsonable(dataclasses.asdict(config))):
        return None
    return m


def read_wall(path: Path) -> dict:
    """{"wall_s", "cpu_s"} of a run (None where unknown)."""
    w = read_json(Path(path) / "wall.json")

    def get(k):
        return float(w[k]) if isinstance(w, dict) and isinstance(w.get(k), (int, float)) else None

    return {"wall_s": get("wall_s"), "cpu_s": get("cpu_s")}


def pending(tasks: list[Task], out: Path) -> list[Task]:
    """The tasks without a finished run in `out`."""
    return [t for t in tasks if load_metrics(t.path(out), t.config) is None]


def run_scenario_quietly(config: SimConfig, out: Path) -> None:
    """The default `RunFn`: `run_scenario` without its progress bar."""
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


def _read_files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def execute(run_fn: RunFn, task: Task) -> Outcome:
    """Run `task` from scratch in a temporary folder and return its files; never raises for a
    failing run (ok False, error.txt holds the traceback). Runs on a local worker or a Dask worker."""
    from ...threads import limit_blas_threads

    limit_blas_threads(1)  # the workers already share the cores
    with tempfile.TemporaryDirectory(prefix="rhalc-run-") as tmp:
        path = Path(tmp)
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            run_fn(task.config, path)
            if load_metrics(path, task.config) is None:
                raise RuntimeError("the run finished without a readable metrics.json")
        except Exception as exc:  # report it; the other runs go on
            return Outcome(False, {"error.txt": traceback.format_exc().encode()}, f"{type(exc).__name__}: {exc}",
                           time.perf_counter() - t0)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        write_json(path / "wall.json", {"wall_s": wall, "cpu_s": cpu})
        if task.fresh_restarts and (path / "dataset.npz").exists():
            _fresh_fit(path, task.fresh_restarts, task.config.seed)
        return Outcome(True, _read_files(path), wall_s=wall)


def store(outcome: Outcome, path: Path) -> None:
    """Write a run's files into its (wiped) folder, metrics.json last: its presence marks a finished run."""
    names = sorted(outcome.files, key=lambda n: n == "metrics.json")
    for name in names:
        parts = PurePosixPath(name).parts
        if not parts or PurePosixPath(name).is_absolute() or ".." in parts:
            raise ValueError(f"a run sent back the file name {name!r}, which is not inside its folder")
    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    for name in names:
        with atomic_write(path.joinpath(*PurePosixPath(name).parts), "wb") as f:
            f.write(outcome.files[name])


def _failed(exc: BaseException) -> Outcome:
    """The outcome of a run whose worker could not return one (it died, or the result did not arrive)."""
    error = f"{type(exc).__name__}: {' '.join(str(exc).split())}"  # one line
    return Outcome(False, {"error.txt": (error + "\n").encode()}, error)


class Engine(Protocol):
    """Where the runs run: `outcomes` yields each task with its outcome as the runs finish."""

    def outcomes(self, run_fn: RunFn, tasks: list[Task]) -> Iterator[tuple[Task, Outcome]]: ...


def _init_worker() -> None:
    """Pool initializer: Ctrl-C ignored (the parent handles it and then stops the workers)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _stop(pool: ProcessPoolExecutor) -> None:
    """Drop the queued runs and stop the running ones (the pool's workers are this process's only
    multiprocessing children)."""
    import multiprocessing

    procs = multiprocessing.active_children()
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        proc.terminate()
    for proc in procs:
        proc.join(timeout=5)


@dataclasses.dataclass(frozen=True)
class LocalEngine:
    """`jobs` worker processes on this machine."""

    jobs: int
    mp_context: str = "spawn"
    """multiprocessing start method; tests use fork."""

    def outcomes(self, run_fn: RunFn, tasks: list[Task]) -> Iterator[tuple[Task, Outcome]]:
        import multiprocessing

        ctx = multiprocessing.get_context(self.mp_context)
        pool = ProcessPoolExecutor(max_workers=min(self.jobs, len(tasks)), mp_context=ctx, initializer=_init_worker)
        with pool:
            futures = {pool.submit(execute, run_fn, t): t for t in tasks}
            try:
                for fut in as_completed(futures):
                    try:
                        outcome = fut.result()
                    except Exception as exc:  # e.g. the worker process died
                        outcome = _failed(exc)
                    yield futures[fut], outcome
            except BaseException:  # Ctrl-C, or the consumer stopped early
                _stop(pool)
                raise


@dataclasses.dataclass(frozen=True)
class DaskEngine:
    """The workers of the Dask scheduler at `address` (tcp://HOST:PORT); needs the `cluster` extra."""

    address: str

    def _client(self):
        try:
            import distributed
        except ImportError:
            raise ValueError(f"--scheduler {self.address} needs Dask's distributed: pip install -e '.[cluster]'") from None
        try:
            return distributed.Client(self.address, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            raise OSError(f"--scheduler {self.address}: no Dask scheduler answers there ({exc}); start one with "
                          "`dask scheduler` and workers with `dask worker ADDRESS`") from None

    def outcomes(self, run_fn: RunFn, tasks: list[Task]) -> Iterator[tuple[Task, Outcome]]:
        import distributed

        with self._client() as client:
            # pure=False: a run is never taken from a cache; a lost worker's run is rescheduled by Dask
            futures = {client.submit(execute, run_fn, t, pure=False): t for t in tasks}
            try:
                for fut in distributed.as_completed(futures):
                    try:
                        outcome = fut.result()
                    except Exception as exc:  # e.g. KilledWorker: its workers died too often
                        outcome = _failed(exc)
                    yield futures.pop(fut), outcome
                    fut.release()
            except BaseException:
                client.cancel(list(futures))
                raise


def engine_for(jobs: int, scheduler: str | None = None, mp_context: str = "spawn") -> Engine:
    """The Dask cluster at `scheduler` if given, else `jobs` local processes."""
    if scheduler is not None:
        if not scheduler.strip():
            raise ValueError("--scheduler must be an address like tcp://HOST:8786")
        return DaskEngine(scheduler)
    if jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {jobs}")
    return LocalEngine(jobs, mp_context)


def run_tasks(tasks: list[Task], out: Path, engine: Engine, run_fn: RunFn | None = None, *, desc: str) -> Executed:
    """Run the unfinished `tasks` on `engine` into `out` with a progress bar (on stderr, named
    `desc`); each run's files are written as it finishes."""
    from tqdm import tqdm

    todo = pending(tasks, out)
    failures: dict[Task, str] = {}
    t0 = time.perf_counter()
    with tqdm(total=len(tasks), initial=len(tasks) - len(todo), desc=desc, unit="run", file=sys.stderr) as bar:
        if todo:
            for task, outcome in engine.outcomes(run_fn or run_scenario_quietly, todo):
                store(outcome, task.path(out))
                if not outcome.ok:
                    failures[task] = outcome.error
                    tqdm.write(f"{desc}: run failed: {task.label}: {outcome.error}", file=sys.stderr)
                bar.update(1)
                bar.set_postfix(failed=len(failures), refresh=False)
    return Executed(len(todo), failures, time.perf_counter() - t0)
