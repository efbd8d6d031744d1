"""The simulation loop: one object owns the true car, the controller, the phase and the parts of a run.

The headless runner and the web app drive the same `Simulation`: `step()` advances one control
step and returns an immutable `Snapshot`; other threads only read snapshots and `post()` commands,
which are applied together at the start of the next step. The parts, one concept each:

- `Learner` (learning.py): the dataset, the models, refits, pruning and the calibration counts;
- `Laps` (laps.py): lap progress, races, crashes, safety counts and the stall watch;
- `RecordLog` (records.py): the step records and the controller's timings;
- `CommandQueue` (commands.py) and `Settings` (settings.py): the commands and the values they change;
- `Snapshot` (snapshot.py): what the step leaves for the other threads.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..car import DT, THETA, V, X, Y, CarParams, step as car_step
from ..control import Controller, ControllerConfig, Plan
from ..models.dynamics import Dataset, DynamicsModels
from ..models.quality import model_quality
from ..threads import one_blas_thread
from ..track import Track
from .commands import Command, CommandQueue
from .config import CONTROLLER_OPTIONS, SimConfig
from .drivers import admissible, pilot_input, pose_on_centre, random_input
from .laps import Laps, Progress
from .learning import Learner
from .metrics import RunMetrics
from .records import RECORDS_KEPT_ENDLESS, RecordLog, StepRecord, Timing
from .scenarios import Phase, Scenario
from .settings import SETTINGS, Settings
from .snapshot import Area, Snapshot, Tallies

__all__ = ["RECORDS_KEPT_ENDLESS", "RecordLog", "SimConfig", "Simulation", "Snapshot", "StepRecord"]

FAULT_KINDS = ("fallbacks", "fit_failures", "condition_failures", "callback_errors")
"""Faults every run counts from the start (others appear when first counted)."""
CRASH_RESTART_SPEED = 0.5
"""After a crash the car goes on from the centre line at most this fast (m/s)."""
_CONTROLLER_FIELDS = {f.name for f in dataclasses.fields(ControllerConfig)}


class Simulation:
    """Owns all mutable state of one run and drives its parts.

    The run follows `config.scenario` (`make_scenario`), or `scenario`, a `Scenario` of your own.
    """

    def __init__(self, config: SimConfig = SimConfig(), car: CarParams = CarParams(),
                 scenario: Scenario | None = None) -> None:
        self.car = car
        self._commands = CommandQueue()
        self._applied = 0
        self._run = -1
        self._tracks: dict[str, Track] = {}
        self.reset(config, scenario)

    # ------------------------------------------------------------ commands (any thread)

    def post(self, name: str, value=None) -> int:
        """Queue a change (`commands.COMMANDS`); it applies at the start of the next step, and from
        then on `Snapshot.applied` is at least the id returned. Thread-safe."""
        return self._commands.post(name, value)

    def _apply_commands(self) -> bool:
        """Apply the queued commands in order; True if there were any."""
        commands = self._commands.take()
        for command in commands:
            try:
                self._apply(command)
            finally:
                self._applied = command.id
        return bool(commands)

    def _apply(self, command: Command) -> None:
        name, value = command.name, command.value
        if name == "reset" and value is None:  # the same run again, its own scenario too
            self.reset(self.config, self.scenario)
        elif name == "reset":
            self.reset(value)
        elif name == "fault":
            self.faults[value] = self.faults.get(value, 0) + 1
        else:
            try:
                self.settings = self.settings.changed(name, value)
            except (TypeError, ValueError) as exc:
                self.message = f"ignored the {name} command: {exc}"
                return
            if name == "horizon":
                self.plan = None
            if name == "learning" and not self.learning:
                self.learner.drop_pending()

    # ------------------------------------------------------------ set-up

    def reset(self, config: SimConfig, scenario: Scenario | None = None) -> None:
        """Start a new run of `config`, following `scenario` if given, else `config.scenario` (the
        commands posted so far stay queued)."""
        if scenario is not None and not isinstance(scenario, Scenario):
            raise TypeError(f"scenario must be a Scenario (or None for config.scenario), got {type(scenario).__name__}")
        if hasattr(self, "learner"):
            self.learner.drop_pending()  # the old run's refit is of no use to the new one
        self.config = config
        self.scenario: Scenario = scenario if scenario is not None else config.make_scenario()
        for phase in self.scenario.phases:
            if phase.track is not None:
                self.track_named(phase.track)
        self.rng = np.random.default_rng(config.seed)
        self.noise_rng = np.random.default_rng([config.seed, 1])
        """Observation noise, a stream of its own: every step is observed, learning or not."""
        self.controller = Controller(config.backend, self.car)
        self.settings = Settings.from_config(config)
        self.faults = dict.fromkeys(FAULT_KINDS, 0)
        self.message = ""
        self.learner = Learner(config, self.car, self._report_fault)
        self.laps = Laps(config)
        self._keep = RECORDS_KEPT_ENDLESS if config.endless else None
        """Records (and timings per phase) the logs keep: all of a run that ends."""
        self.records: RecordLog[StepRecord] = RecordLog(self._keep)
        self._timings: dict[str, RecordLog[Timing]] = {}
        self.step_index = 0
        self._grade_owed = False
        """`quality_every`'s grading of a step that refitted, owed to the next step."""
        self.time = 0.0
        self.state = np.zeros(4)
        self.control = np.zeros(2)
        self.plan: Plan | None = None
        self.area: Area | None = None
        self.phase_index = -1
        self.done = False
        self._run += 1
        self._next_phase()
        self._snapshot = self._make_snapshot()

    def _report_fault(self, kind: str, message: str) -> None:
        self.faults[kind] = self.faults.get(kind, 0) + 1
        self.message = f"step {self.step_index}: {message}"

    def track_named(self, name: str) -> Track:
        if name not in self._tracks:
            self._tracks[name] = Track.from_name(name)
        return self._tracks[name]

    # ------------------------------------------------------------ the current phase and settings

    @property
    def phase(self) -> Phase:
        return self.scenario.phases[self.phase_index]

    @property
    def track(self) -> Track | None:
        return None if self.phase.track is None else self.track_named(self.phase.track)

    @property
    def learning(self) -> bool:
        return self.settings.resolved(self.phase).learning

    @property
    def gamma(self) -> float:
        return self.settings.resolved(self.phase).gamma

    def controller_config(self) -> ControllerConfig:
        phase, settings = self.phase, self.settings.resolved(self.phase)
        mode = phase.mode
        if mode != "oed":
            mode = "rhalc" if settings.gamma > 0 else "tracking"
        live = {name: getattr(settings, name) for name in SETTINGS if name in _CONTROLLER_FIELDS}
        fixed = {name: getattr(self.config, name) for name in CONTROLLER_OPTIONS if name not in live}
        return ControllerConfig(
            mode=mode,
            **live,
            **fixed,
            margin=self.car.width / 2,
            horizon_scale=self.learner.horizon_scale,
            area=self.area if phase.track is None else ControllerConfig.area,
        )

    # ------------------------------------------------------------ the parts' values, by their old names

    @property
    def data(self) -> Dataset:
        return self.learner.data

    @property
    def models(self) -> DynamicsModels | None:
        return self.learner.models

    @property
    def pruned_rows(self) -> int:
        return self.learner.pruned_rows

    @property
    def crashes(self) -> tuple[tuple[float, float], ...]:
        return self.laps.crashes

    @property
    def s(self) -> float:
        return self.laps.s

    @property
    def phase_steps(self) -> int:
        return self.laps.phase_steps

    @property
    def safety(self) -> dict[str, dict]:
        """{phase: {steps, crashes, steps_body_outside, min_clearance}}."""
        return {phase: dataclasses.asdict(st) for phase, st in self.laps.safety.items()}

    # ------------------------------------------------------------ phases

    def _next_phase(self) -> None:
        """Close the current phase and start the next one (or finish)."""
        if self.phase_index >= 0:
            self._close_phase()
            if self.learning:
                self.learner.end_learning()
        if self.phase_index + 1 >= len(self.scenario.phases):
            if self.config.endless:
                self._start_phase(self.phase, fresh=True)
                return
            self.done = True
            return
        self.phase_index += 1
        phase = self.phase
        if phase.name != "initial" and self.learner.models is None:
            self.learner.refit()
        self._start_phase(phase, fresh=phase.fresh_start or self.phase_index == 0)

    def _start_phase(self, phase: Phase, fresh: bool) -> None:
        track = self.track
        if fresh:
            self.state = np.zeros(4) if track is None else pose_on_centre(track, 0.0)
            self.plan = None
        self.laps.start(track, self.state[[X, Y]], fresh)
        self.area = None
        if track is None:
            c, half = self.state[[X, Y]], self.config.free_area / 2
            self.area = (c[0] - half, c[0] + half, c[1] - half, c[1] + half)

    def _close_phase(self) -> None:
        phase, track = self.phase, self.track
        if phase.steps is None and track is not None:
            self.laps.close(phase.track, track)

    def _maybe_end_phase(self, track: Track | None) -> None:
        phase = self.phase
        if phase.steps is not None:
            if self.laps.phase_steps >= phase.steps:
                self._next_phase()
            return
        if not self.laps.lap_ends(track, self.settings.v_ref):
            return
        if self.config.endless and self.phase_index + 1 >= len(self.scenario.phases):
            self._close_phase()
            self.laps.next_lap(track)
            return
        self._next_phase()

    # ------------------------------------------------------------ the step

    @one_blas_thread
    def step(self) -> Snapshot:
        """Advance one control step (dt of simulated time) and return the new snapshot."""
        if self._apply_commands() and self.done:
            self._snapshot = self._make_snapshot()  # the settings changed; the run stays ended
        if self.done:
            return self._snapshot
        phase, track = self.phase, self.track
        x0 = self.state.copy()
        plan = None
        if phase.driver == "pilot":
            u = self._pilot_input(track)
        elif phase.driver == "random":
            u = random_input(self.state, self.rng, self.car)
        else:
            plan = self._controller_plan(track)
            u = plan.control
        u = admissible(x0, u, self.car)
        x1 = car_step(x0, u, DT, self.car)
        self.control = u
        xp = self.learner.data.features(x0, u, DT)
        observed = x1[[X, Y, THETA]] - x0[[X, Y, THETA]] + self.noise_rng.normal(0.0, self.config.noise_std, 3)
        self.learner.grade(phase.name, x0, xp, observed, plan)
        fits = self.learner.fits
        if self.learning:
            self.learner.collect(phase.name, x0, xp, observed)
        self.state = x1
        self.step_index += 1
        self.time += DT
        where = self.laps.advance(track, x1[[X, Y]], phase.name, self.car.width / 2)
        self._record(plan, where, refitted=self.learner.fits != fits)
        if where.crashed:
            self._on_crash(track)
        self.laps.watch_stall(self.state[V])
        self._maybe_end_phase(track)
        self._snapshot = self._make_snapshot()
        return self._snapshot

    def _pilot_input(self, track: Track | None) -> np.ndarray:
        return pilot_input(self.state, self.laps.s, track, self.rng, self.car)

    def _controller_plan(self, track: Track | None) -> Plan:
        plan = self.controller.plan(
            self.state, self.learner.models, self.controller_config(), track=track,
            s_hint=self.laps.s if track is not None else None, previous=self.plan,
        )
        if plan.status == "fallback":
            self.faults["fallbacks"] += 1
            self.message = f"step {self.step_index}: controller fallback ({plan.reason})"
        self.plan = plan
        timings = self._timings.setdefault(self.phase.name, RecordLog(self._keep))
        timings.append(Timing(plan.time_total * 1e3, plan.iterations, plan.status == "fallback"))
        return plan

    def _on_crash(self, track: Track) -> None:
        self.laps.crash(self.phase.name, self.state[[X, Y]])
        # Put the car back on the centre line, heading along the track, and go on.
        s = self.laps.s
        self.state = pose_on_centre(track, s, min(self.state[V], CRASH_RESTART_SPEED))
        self.plan = None
        self.message = f"step {self.step_index}: crash at s = {s:.1f} m"

    def _record(self, plan: Plan | None, where: Progress, refitted: bool = False) -> None:
        q, models = self.config.quality_every, self.learner.models
        rmse = float("nan")
        due = bool(q) and models is not None and (self.step_index % q == 0 or self._grade_owed)
        # A step that refitted the models is the longest of the run already: its grading (40-90 ms
        # at 300 rows) comes one step later, so that the two never add up (the app at 1x).
        self._grade_owed = due and refitted
        if due and not refitted:
            rmse = float(np.mean([m["rmse"] for m in model_quality(models, self.car).values()]))
        s, u = self.state, self.control
        self.records.append(
            StepRecord(
                step=self.step_index,
                time=self.time,
                x=float(s[X]),
                y=float(s[Y]),
                theta=float(s[THETA]),
                v=float(s[V]),
                a=float(u[0]),
                alpha=float(u[1]),
                s=float(self.laps.s),
                lateral=float(where.lateral),
                phase=self.phase.name,
                track=self.phase.track or "free-area",
                crashed=where.crashed,
                scp_ms=plan.time_total * 1e3 if plan is not None else float("nan"),
                iterations=plan.iterations if plan is not None else 0,
                status=plan.status if plan is not None else "",
                entropy=float(np.sum(plan.entropy)) if plan is not None else float("nan"),
                n_data=len(self.learner.data),
                model_rmse=rmse,
            )
        )

    # ------------------------------------------------------------ reading

    def snapshot(self) -> Snapshot:
        """The snapshot after the last step (or reset). Thread-safe."""
        return self._snapshot

    def _tallies(self) -> Tallies:
        learner, laps = self.learner, self.laps
        return Tallies(
            races=laps.races,
            safety=laps.safety,
            timings={phase: log.tail() for phase, log in self._timings.items()},
            calibration=learner.calibration,
            variance_scale=learner.variance_scale,
            pruned_rows=learner.pruned_rows,
        )

    def _make_snapshot(self) -> Snapshot:
        learner, laps, settings, phase = self.learner, self.laps, self.settings, self.phase
        records = self.records.tail()
        return Snapshot(
            step=self.step_index,
            time=self.time,
            phase=phase.name,
            track=phase.track,
            geometry=self.track,
            area=self.area,
            state=self.state.copy(),
            control=self.control.copy(),
            s=float(laps.s),
            lateral=float(records[-1].lateral) if len(records) else 0.0,
            lap=laps.laps_done(self.track),
            plan=self.plan,
            n_data=len(learner.data),
            settings=settings.resolved(phase),
            done=self.done,
            crashes=laps.crashes,
            faults=dict(self.faults),
            data=learner.data,
            data_xy=learner.data_xy,
            models=learner.models,
            records=records,
            tallies=self._tallies(),
            config=self.config,
            scenario=self.scenario,
            car=self.car,
            run=self._run,
            applied=self._applied,
            message=self.message,
            refit_due=learner.refit_due,
        )

    @one_blas_thread
    def run(self, max_steps: int | None = None, progress=None) -> None:
        """Step until the scenario is done (or max_steps); `progress(sim)` is called after each step."""
        n = 0
        while not self.done and (max_steps is None or n < max_steps):
            self.step()
            n += 1
            if progress is not None:
                progress(self)

    def scp_stats(self) -> dict:
        """{phase: {step_ms_median, step_ms_p90, iterations_median, fallbacks}} (`Tallies.scp_stats`)."""
        return self._snapshot.tallies.scp_stats()

    def calibration_summary(self) -> dict:
        """{phase: {"one_step": {gp: coverage}, "horizon": {k: coverage}}} (`Coverage.to_dict`)."""
        return self._snapshot.tallies.calibration_summary()

    @one_blas_thread
    def metrics(self) -> RunMetrics:
        """The run's metrics so far (`Snapshot.metrics`)."""
        return self._snapshot.metrics()
