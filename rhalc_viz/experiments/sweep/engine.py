"""Running a study's runs, in local processes (the default) or on a Dask cluster, resuming finished ones.

A run is a `Task`: a cell of the study with one seed, in its folder runs/<cell name>/seed<s>.
`execute` runs it in a temporary folder on whichever machine gets it and returns the files' bytes
(an `Outcome`); the client writes them with `store`, metrics.json last. So no shared file system is
needed, and a run folder whose metrics.json exists, parses and belongs to the task's configuration
is finished (`load_metrics`) and not redone; any other run folder is wiped and redone.

A failing run returns its traceback (error.txt in its folder) and the others go on. On Dask, a run
whose worker dies is rescheduled by the scheduler on another worker (up to
`distributed.scheduler.allowed-failures` times), so only that run is lost and redone. Ctrl-C stops
the local workers, or cancels the cluster's runs; the interrupted runs have no metrics.json and the
next call redoes them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing
import shutil
import signal
import sys
import tempfile
import time
import traceback
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from functools import partial
from pathlib import Path, PurePosixPath
from typing import Callable

from ...files import atomic_write, jsonable, read_json, write_json
from ...sim.config import SimConfig
from ...sim.metrics import RunMetrics
from .grid import Cell, Study

RunFn = Callable[[SimConfig, Path], object]
"""`run_fn(config, run_dir)`: one run into its folder; `run_scenario`, or a test's fake (picklable, top-level)."""
CONNECT_TIMEOUT_S = 10
"""How long the client waits for a Dask scheduler to answer."""


@dataclasses.dataclass(frozen=True)
class Task:
    """One run: a cell with one seed."""

    cell: Cell
    config: SimConfig
    """The cell's configuration with the run's seed."""

    def path(self, out: Path) -> Path:
        return Path(out, "runs", self.cell.name, f"seed{self.config.seed}")


@dataclasses.dataclass(frozen=True)
class Outcome:
    """What a run sends back to the client: its files, and why it failed."""

    files: dict[str, bytes]
    """File name ('/'-separated, relative to the run folder) -> content; error.txt for a failed run."""
    error: str | None = None
    """One line: the exception of a failed run; None for a finished one."""


def tasks(study: Study) -> list[Task]:
    return [Task(cell, study.config(cell, s)) for cell in study.cells() for s in range(study.seeds)]


def _agrees(recorded, expected) -> bool:
    """The recorded configuration agrees with the expected one on every field it records (a field
    added to `SimConfig` since the run was made does not make it unfinished)."""
    if isinstance(recorded, dict) and isinstance(expected, dict):
        return all(_agrees(v, expected[k]) for k, v in recorded.items() if k in expected)
    return recorded == expected


def load_metrics(path: Path, config: SimConfig | None = None) -> RunMetrics | None:
    """The run's metrics.json if it exists, parses and belongs to `config`; else None."""
    try:
        m = RunMetrics.from_dict(read_json(Path(path) / "metrics.json"))
    except (TypeError, AttributeError):  # not a run's metrics
        return None
    if m is None or config is None:
        return m
    same = (m.scenario, m.seed, m.objective, m.kappa, m.track, m.gp_inputs) == (
        config.scenario, config.seed, config.objective, config.kappa, config.track, config.gp_inputs)
    return m if same and (m.config is None or _agrees(m.config, jsonable(dataclasses.asdict(config)))) else None


def read_wall(path: Path) -> dict:
    """{"wall_s", "cpu_s"} of a run (None where unknown)."""
    w = read_json(Path(path) / "wall.json")
    w = w if isinstance(w, dict) else {}
    return {k: float(w[k]) if isinstance(w.get(k), (int, float)) else None for k in ("wall_s", "cpu_s")}


def execute(run_fn: RunFn, task: Task) -> Outcome:
    """Run `task` from scratch in a temporary folder and return its files; a failing run does not
    raise (error.txt holds the traceback). Runs on a local worker or a Dask worker."""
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
            return Outcome({"error.txt": traceback.format_exc().encode()}, f"{type(exc).__name__}: {exc}")
        write_json(path / "wall.json", {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0})
        restarts = task.cell.fresh_restarts
        if restarts and (path / "dataset.npz").exists():  # refit the run's dataset from scratch
            from ...models.dynamics import Dataset
            from ...models.quality import fresh_fit_quality

            t1 = time.perf_counter()
            quality = fresh_fit_quality(Dataset.load(path / "dataset.npz"), restarts, seed=task.config.seed)
            write_json(path / "fresh_fit.json", {"restarts": restarts, "model_quality": quality,
                                                 "seconds": time.perf_counter() - t1})
        return Outcome({p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()})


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


@dataclasses.dataclass(frozen=True)
class Engine:
    """Where the runs run: `jobs` processes on this machine, or the workers of the Dask scheduler at
    `scheduler` (tcp://HOST:PORT; needs the `cluster` extra)."""

    jobs: int = 2
    scheduler: str | None = None
    mp_context: str = "spawn"
    """multiprocessing start method of the local processes; tests use fork."""

    def __post_init__(self) -> None:
        if self.scheduler is not None and not self.scheduler.strip():
            raise ValueError("--scheduler must be an address like tcp://HOST:8786")
        if self.scheduler is None and self.jobs < 1:
            raise ValueError(f"--jobs must be >= 1, got {self.jobs}")

    @contextlib.contextmanager
    def _executor(self, runs: int):
        if self.scheduler is None:
            # the workers ignore Ctrl-C: the parent handles it, then stops them
            with ProcessPoolExecutor(min(self.jobs, runs), mp_context=multiprocessing.get_context(self.mp_context),
                                     initializer=signal.signal, initargs=(signal.SIGINT, signal.SIG_IGN)) as pool:
                yield pool
            return
        try:
            import distributed
        except ImportError:
            raise ValueError(f"--scheduler {self.scheduler} needs Dask's distributed: pip install -e '.[cluster]'") from None
        try:
            client = distributed.Client(self.scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            raise OSError(f"--scheduler {self.scheduler}: no Dask scheduler answers there ({exc}); start one with "
                          "`dask scheduler` and workers with `dask worker ADDRESS`") from None
        # pure=False: a run is never taken from a cache; a lost worker's run is rescheduled by Dask
        with client, client.get_executor(pure=False) as pool:
            yield pool

    def outcomes(self, run_fn: RunFn, tasks: list[Task]) -> Iterator[tuple[Task, Outcome]]:
        """Each task with its outcome, as the runs finish."""
        if not tasks:
            return
        with self._executor(len(tasks)) as pool:
            futures = {pool.submit(execute, run_fn, t): t for t in tasks}
            try:
                for fut in as_completed(futures):
                    try:
                        outcome = fut.result()
                    except Exception as exc:  # no outcome: the worker died (on Dask: too often, KilledWorker)
                        error = f"{type(exc).__name__}: {' '.join(str(exc).split())}"  # one line
                        outcome = Outcome({"error.txt": (error + "\n").encode()}, error)
                    yield futures.pop(fut), outcome  # popped: the client keeps no run's files
            except BaseException:  # Ctrl-C, or the consumer stopped early: drop the queued runs, stop the others
                if self.scheduler is not None:
                    pool.shutdown(wait=False)  # cancels the cluster's runs
                else:  # the pool's workers are this process's only children; the pool reaps them as it exits
                    for proc in multiprocessing.active_children():
                        proc.terminate()
                raise


@dataclasses.dataclass(frozen=True)
class StudyRuns:
    """What `run_study` left in the output folder, by cell name and seed."""

    study: Study
    desc: str
    """The command's name in messages."""
    metrics: dict[str, list[RunMetrics | None]]
    """Cell name -> each seed's metrics (None: the run is missing)."""
    folders: dict[str, list[Path]]
    """Cell name -> each seed's run folder."""
    missing: list[dict]
    """{cell, seed, reason} of every run without metrics."""
    this_call: dict
    """What this call did: {runs_done, runs_failed, wall_s, engine} (the tables' `this_call`)."""

    def write(self, out: Path, stem: str, table: dict, markdown: str, figures=None) -> dict:
        """Write `table` as stem.json and `markdown` as stem.md into `out`, `figures(out, table)` when
        given, then the closing lines on stderr (failures, how many runs finished, where the results
        are); returns `table`."""
        json_path, md_path = out / f"{stem}.json", out / f"{stem}.md"
        write_json(json_path, table)
        with atomic_write(md_path) as f:
            f.write(markdown)
        if figures is not None:
            figures(out, table)
        runs = sum(len(ms) for ms in self.metrics.values())
        if self.this_call["runs_failed"]:
            print(f"{self.desc}: {self.this_call['runs_failed']} of {self.this_call['runs_done']} runs failed; see "
                  f"{md_path} (missing runs)", file=sys.stderr)
        print(f"{self.desc}: {runs - len(self.missing)} of {runs} runs finished; results in {md_path} and "
              f"{json_path}", file=sys.stderr)
        return table


def run_study(study: Study, out: Path, engine: Engine, run_fn: RunFn | None, desc: str) -> StudyRuns:
    """Run every unfinished run of `study` into `out` on `engine` with a progress bar on stderr named
    `desc` (each run's files are written as it finishes), then read every run's files back."""
    from tqdm import tqdm

    from ...track import Track
    from ..run import run_scenario

    for track in ({study.fixed.get("track")} | {cell.settings.get("track") for cell in study.cells()}) - {None}:
        Track.from_name(track)  # raises a TrackFileError / ValueError that names the problem
    all_tasks = tasks(study)
    todo = [t for t in all_tasks if load_metrics(t.path(out), t.config) is None]
    failures: dict[Path, str] = {}
    t0 = time.perf_counter()
    with tqdm(total=len(all_tasks), initial=len(all_tasks) - len(todo), desc=desc, unit="run", file=sys.stderr) as bar:
        for task, outcome in engine.outcomes(run_fn or partial(run_scenario, progress=False), todo):
            store(outcome, task.path(out))
            if outcome.error is not None:
                failures[task.path(out)] = outcome.error
                tqdm.write(f"{desc}: run failed: {task.cell.label or task.cell.name} seed {task.config.seed}: "
                           f"{outcome.error}", file=sys.stderr)
            bar.update(1)
            bar.set_postfix(failed=len(failures), refresh=False)
    this_call = {"runs_done": len(todo), "runs_failed": len(failures), "wall_s": time.perf_counter() - t0,
                 "engine": engine.scheduler or f"{engine.jobs} local processes"}
    metrics, folders, missing = {}, {}, []
    for task in all_tasks:
        path, name, m = task.path(out), task.cell.name, load_metrics(task.path(out), task.config)
        metrics.setdefault(name, []).append(m)
        folders.setdefault(name, []).append(path)
        if m is None:
            missing.append({"cell": task.cell.label or name, "seed": task.config.seed,
                            "reason": failures.get(path, "no metrics.json (not run or interrupted)")})
    return StudyRuns(study, desc, metrics, folders, missing, this_call)
