"""The simulation loop: one object owns the true car, the data, the models, the controller and the phase.

The headless runner and the web app drive the same `Simulation`: `step()` advances one control
step and returns an immutable `Snapshot`; other threads only read snapshots and `post()` commands,
which are applied together at the start of the next step.
"""

from __future__ import annotations

import dataclasses
import math
import queue
import time
from pathlib import Path

import numpy as np

from ..car import DT, THETA, V, X, Y, CarParams, step as car_step
from ..control.controller import Controller, ControllerConfig, Plan
from ..control.pilot import lookahead_distance, pure_pursuit_steer, speed_loop
from ..models.calibration import Coverage, VarianceScale, horizon_squared, one_step_squared
from ..models.dynamics import Dataset, DynamicsModels, greedy_logdet_subset
from ..models.quality import model_quality
from ..track.geometry import Track
from .config import GAMMA_RANGE, HORIZON_RANGE, KAPPA_RANGE, V_REF_RANGE, SimConfig
from .scenarios import Phase, Scenario, make_scenario


RECORDS_KEPT_ENDLESS = 5000
"""Step records (and SCP statistics) an endless run keeps: the app's plots and trail need far fewer."""


@dataclasses.dataclass(frozen=True)
class StepRecord:
    """One row of the trajectory and of the live plots."""

    step: int
    time: float
    x: float
    y: float
    theta: float
    v: float
    a: float
    alpha: float
    s: float
    lateral: float
    phase: str
    track: str
    crashed: bool
    scp_ms: float
    iterations: int
    status: str
    entropy: float
    n_data: int
    model_rmse: float


class RecordLog:
    """Append-only step records, indexed by absolute step count; keeps only the newest `keep`
    (None = all), so that an endless run in the app does not grow without bound."""

    def __init__(self, keep: int | None = None) -> None:
        self.keep = keep
        self._items: list[StepRecord] = []
        self._dropped = 0

    def append(self, record: StepRecord) -> None:
        self._items.append(record)
        if self.keep is not None and len(self._items) > 2 * self.keep:
            drop = len(self._items) - self.keep
            del self._items[:drop]
            self._dropped += drop

    def __len__(self) -> int:
        return self._dropped + len(self._items)

    def __iter__(self):
        return iter(list(self._items))

    def __getitem__(self, index):
        if isinstance(index, slice):
            start, stop, stride = index.indices(len(self))
            lo = self._dropped
            return self._items[max(start - lo, 0) : max(stop - lo, 0) : stride]
        if index < 0:
            return self._items[index]
        if index < self._dropped:
            raise IndexError(f"record {index} was dropped (only the newest {self.keep} are kept)")
        return self._items[index - self._dropped]


@dataclasses.dataclass(frozen=True)
class Snapshot:
    """What the simulation looks like after a step; immutable, safe to read from any thread."""

    step: int
    time: float
    phase: str
    track: str | None
    state: np.ndarray
    control: np.ndarray
    s: float
    lateral: float
    lap: int
    plan: Plan | None
    n_data: int
    learning: bool
    gamma: float
    objective: str
    v_ref: float
    kappa: float
    horizon: int
    done: bool
    crashes: tuple[tuple[float, float], ...]
    faults: dict
    data_xy: np.ndarray
    data_xa: np.ndarray
    data_collected: np.ndarray
    message: str = ""


class Simulation:
    """Owns all mutable state of one run."""

    def __init__(self, config: SimConfig = SimConfig(), car: CarParams = CarParams()) -> None:
        self.car = car
        self._commands: queue.SimpleQueue = queue.SimpleQueue()
        self._tracks: dict[str, Track] = {}
        self.reset(config)

    # ------------------------------------------------------------ commands (any thread)

    def post(self, name: str, value=None) -> None:
        """Queue a change; it applies at the start of the next step. Thread-safe."""
        self._commands.put((name, value))

    def _apply_commands(self) -> None:
        changes = []
        while True:
            try:
                changes.append(self._commands.get_nowait())
            except queue.Empty:
                break
        for name, value in changes:  # values are clamped to the documented ranges
            if name == "gamma":
                self.gamma_override = float(np.clip(np.nan_to_num(value), *GAMMA_RANGE))
            elif name == "learning":
                self.learning_override = bool(value)
            elif name == "objective":
                if value in ("logdet", "marginal", "variance", "none"):
                    self.objective = value
                else:
                    self.message = f"ignored unknown objective {value!r}"
            elif name == "kappa":
                self.kappa = float(np.clip(np.nan_to_num(value), *KAPPA_RANGE))
            elif name == "v_ref":
                self.v_ref = float(np.clip(value, *V_REF_RANGE))
            elif name == "horizon":
                self.horizon = int(np.clip(value, *HORIZON_RANGE))
                self.plan = None
            elif name == "reset":
                self.reset(value if value is not None else self.config)
            else:
                raise ValueError(f"unknown command {name!r}")

    # ------------------------------------------------------------ set-up

    def reset(self, config: SimConfig) -> None:
        self.config = config
        self.scenario: Scenario = make_scenario(config.scenario, track=config.track, gamma=config.gamma, steps=config.steps)
        for phase in self.scenario.phases:
            if phase.track is not None:
                self.track_named(phase.track)
        self.rng = np.random.default_rng(config.seed)
        self.noise_rng = np.random.default_rng([config.seed, 1])
        """Observation noise, a stream of its own: every step is observed, learning or not."""
        self.controller = Controller(config.backend, self.car)
        self.objective = config.objective
        self.v_ref = config.v_ref
        self.kappa = config.kappa
        self.horizon = config.horizon
        self.gamma_override: float | None = None
        self.learning_override: bool | None = None
        self.data = Dataset.empty(config.gp_inputs)
        self.data_xy: list[tuple[float, float]] = []
        """Where each row was collected (not a GP feature; NaN for loaded rows)."""
        self.models: DynamicsModels | None = None
        self._since_refit = 0
        if config.dataset is not None:
            self.data = Dataset.load(config.dataset)
            self.data_xy = [(math.nan, math.nan)] * len(self.data)
            if len(self.data) < 3:
                raise ValueError(f"{config.dataset}: only {len(self.data)} rows; a model needs at least 3")
            self.models = DynamicsModels.fit(self.data, seed=config.seed, car=self.car)
        self.step_index = 0
        self.time = 0.0
        self.state = np.zeros(4)
        self.control = np.zeros(2)
        self.plan: Plan | None = None
        self.records = RecordLog(keep=RECORDS_KEPT_ENDLESS if config.endless else None)
        self.crashes: list[tuple[float, float]] = []
        self.faults = {"fallbacks": 0, "fit_failures": 0, "condition_failures": 0, "callback_errors": 0}
        self.races: dict[str, dict] = {}
        self.safety: dict[str, dict] = {}
        self.calibration: dict[str, dict] = {}
        self.variance_scale = np.ones(3)
        """The factor on each GP's variances that `self.models` carry (`VarianceScale`)."""
        self._scale_estimates = [VarianceScale() for _ in range(3)]
        self.pruned_rows = 0
        self.message = ""
        self._phase_stats: dict[str, dict[str, list]] = {}
        self.phase_index = -1
        self.done = False
        self._next_phase()
        self._snapshot = self._make_snapshot()

    def track_named(self, name: str) -> Track:
        if name not in self._tracks:
            self._tracks[name] = Track.from_name(name)
        return self._tracks[name]

    @property
    def phase(self) -> Phase:
        return self.scenario.phases[self.phase_index]

    @property
    def track(self) -> Track | None:
        return None if self.phase.track is None else self.track_named(self.phase.track)

    @property
    def learning(self) -> bool:
        return self.phase.learning if self.learning_override is None else self.learning_override

    @property
    def gamma(self) -> float:
        return self.phase.gamma if self.gamma_override is None else self.gamma_override

    def _next_phase(self) -> None:
        """Close the current phase and start the next one (or finish)."""
        if self.phase_index >= 0:
            self._close_phase()
        if self.phase_index + 1 >= len(self.scenario.phases):
            if self.config.endless:
                self._start_phase(self.phase, fresh=True)
                return
            self.done = True
            return
        self.phase_index += 1
        phase = self.phase
        if phase.name != "initial" and self.models is None:
            self._refit()
        self._start_phase(phase, fresh=phase.fresh_start or self.phase_index == 0)

    def _start_phase(self, phase: Phase, fresh: bool) -> None:
        track = self.track
        if fresh:
            if track is None:
                self.state = np.zeros(4)
            else:
                f = track.frame(0.0)
                self.state = np.array([f.point[0], f.point[1], math.atan2(f.tangent[1], f.tangent[0]), 0.0])
            self.plan = None
            self.s = 0.0
            self.lap_progress = 0.0
            self.lap = 0
        elif track is not None:
            self.s = track.project(self.state[[X, Y]], getattr(self, "s", None)).s
        if track is None:
            self.s = 0.0
            c = self.state[[X, Y]]
            half = self.config.free_area / 2
            self.area = (c[0] - half, c[0] + half, c[1] - half, c[1] + half)
        self.phase_steps = 0
        self.lap_steps = 0
        self.lap_lateral: list[float] = []
        self.lap_crash: tuple[int, float] | None = None
        self.lap_stalled = False
        self.standstill = 0

    def _close_phase(self) -> None:
        phase, track = self.phase, self.track
        if phase.steps is None and track is not None:
            lat = np.asarray(self.lap_lateral)
            self.races[phase.track] = {
                "completed": self.lap_crash is None and self.lap_progress >= track.length,
                "crashed": self.lap_crash is not None,
                "stalled": self.lap_stalled,
                "crash_step": None if self.lap_crash is None else self.lap_crash[0],
                "crash_s": None if self.lap_crash is None else self.lap_crash[1],
                "steps": self.lap_steps,
                "tracking_rmse": float(np.sqrt(np.mean(lat**2))) if lat.size else float("nan"),
                "max_lateral": float(np.max(np.abs(lat))) if lat.size else float("nan"),
            }

    # ------------------------------------------------------------ the step

    def step(self) -> Snapshot:
        """Advance one control step (dt of simulated time) and return the new snapshot."""
        self._apply_commands()
        if self.done:
            return self._snapshot
        phase, track, dt = self.phase, self.track, DT
        x0 = self.state.copy()
        plan = None
        if phase.driver == "pilot":
            u = self._pilot_input(track)
        elif phase.driver == "random":
            u = self._random_input()
        else:
            plan = self._controller_plan(track)
            u = plan.control
        u = self._admissible(x0, u)
        x1 = car_step(x0, u, dt, self.car)
        self.control = u
        xp = self.data.features(x0, u, dt)
        observed = x1[[X, Y, THETA]] - x0[[X, Y, THETA]] + self.noise_rng.normal(0.0, self.config.noise_std, 3)
        if self.models is not None:
            self._calibrate(x0, xp, observed, plan)
        if self.learning:
            self._collect(x0, xp, observed)
        self.state = x1
        self.step_index += 1
        self.phase_steps += 1
        self.lap_steps += 1
        self.time += dt
        crashed = False
        lateral = 0.0
        if track is not None:
            prev_s = self.s
            proj = track.project(x1[[X, Y]], self.s)
            self.s, lateral = proj.s, proj.lateral
            self.lap_progress += track.wrap_delta(self.s, prev_s)
            self.lap_lateral.append(lateral)
            w_left, w_right = track.half_widths(self.s)
            clearance = w_left - lateral if lateral >= 0 else w_right + lateral
            crashed = clearance < 0
            self._count_safety(clearance)
        self._record(plan, crashed, lateral)
        if crashed:
            self._on_crash(track)
        self._watch_stall()
        self._maybe_end_phase(track)
        self._snapshot = self._make_snapshot()
        return self._snapshot

    def _admissible(self, state: np.ndarray, u: np.ndarray) -> np.ndarray:
        """u within the input bounds; the true car brakes to a stop and does not reverse (nor exceed
        its top speed)."""
        car, dt = self.car, DT
        u = np.clip(u, car.u_min, car.u_max)
        u[0] = np.clip(u[0], (car.v_min - state[V]) / dt, (car.v_max - state[V]) / dt)
        return u

    def _calibrate(self, x0: np.ndarray, xp: np.ndarray, observed: np.ndarray, plan: Plan | None) -> None:
        """Count this step's one-step errors and, for a track plan, where the true car driven open
        loop with the plan's inputs lands against the predicted position covariance (`_calibration`)."""
        cal = self.calibration.setdefault(
            self.phase.name, {"one_step": {name: Coverage(1) for name in ("gp_x", "gp_y", "gp_theta")}, "horizon": {}}
        )
        squared = one_step_squared(self.models, xp, observed)
        for (name, sq), scale, estimate in zip(squared.items(), self.variance_scale, self._scale_estimates):
            cal["one_step"][name].add(sq)
            estimate.add(sq * scale)
        if self.config.recalibrate:
            self._rescale([e.value for e in self._scale_estimates])
        if plan is None or plan.position_cov is None or plan.status == "fallback":
            return
        state, positions = x0, []
        for u in plan.inputs:
            state = car_step(state, self._admissible(state, u), DT, self.car)
            positions.append(state[[X, Y]])
        for k, sq in enumerate(horizon_squared(np.array(positions), plan.states[1:, :2], plan.position_cov), 1):
            cal["horizon"].setdefault(k, Coverage(2)).add(float(sq))

    def _rescale(self, scales) -> None:
        """Carry the variance scales `scales` on the models (when one moved by more than 5 %)."""
        scales = np.asarray(scales, dtype=float)
        if np.all(np.abs(scales / self.variance_scale - 1.0) <= 0.05):
            return
        self.models = self.models.scaled(scales / self.variance_scale)
        self.variance_scale = scales

    def _pilot_input(self, track) -> np.ndarray:
        """Weakly exciting initial-data driver (DESIGN §5)."""
        a = speed_loop(self.state[V], 1.0, self.car)
        alpha = self.rng.uniform(-0.1, 0.1)
        if track is not None:
            target = track.point(self.s + lookahead_distance(self.state[V]))
            alpha += pure_pursuit_steer(self.state, target, self.car)
        return np.array([a, alpha])

    def _random_input(self) -> np.ndarray:
        """Uniform random admissible inputs, a clipped so that v stays within its bounds."""
        car, dt, v = self.car, DT, self.state[V]
        a = self.rng.uniform(car.a_min, car.a_max)
        a = np.clip(a, (car.v_min - v) / dt, (car.v_max - v) / dt)
        return np.array([a, self.rng.uniform(car.steer_min, car.steer_max)])

    def controller_config(self) -> ControllerConfig:
        phase = self.phase
        mode = phase.mode
        gamma = self.gamma
        if mode != "oed":
            mode = "rhalc" if gamma > 0 else "tracking"
        return ControllerConfig(
            mode=mode,
            gamma=gamma if gamma > 0 else 0.0,
            objective=self.objective,
            horizon=self.horizon,
            v_ref=self.v_ref,
            margin=self.car.width / 2,
            kappa=self.kappa,
            allowance_speed=self.config.allowance_speed,
            area=self.area if phase.track is None else ControllerConfig.area,
            scp=self.config.scp,
        )

    def _controller_plan(self, track) -> Plan:
        cfg = self.controller_config()
        plan = self.controller.plan(
            self.state, self.models, cfg, track=track, s_hint=self.s if track is not None else None, previous=self.plan
        )
        if plan.status == "fallback":
            self.faults["fallbacks"] += 1
            self.message = f"step {self.step_index}: controller fallback ({plan.reason})"
        self.plan = plan
        stats = self._phase_stats.setdefault(self.phase.name, {"ms": [], "it": [], "fallbacks": []})
        for key, value in (("ms", plan.time_total * 1e3), ("it", plan.iterations), ("fallbacks", plan.status == "fallback")):
            stats[key].append(value)
            if self.config.endless and len(stats[key]) > 2 * RECORDS_KEPT_ENDLESS:
                del stats[key][:-RECORDS_KEPT_ENDLESS]
        return plan

    def _collect(self, x0, xp, observed) -> None:
        """Add the observed increments at the features of this step; update the models."""
        dx, dy, dth = observed
        self.data = self.data.append(xp, dx, dy, dth, collected=self.phase.name != "initial")
        self.data_xy.append((float(x0[X]), float(x0[Y])))
        if self.models is None:
            return
        if len(self.data) > 1.1 * self.config.max_data:
            self._prune()
            return
        self._since_refit += 1
        if self._since_refit >= self.config.refit_every:
            self._refit()
            return
        try:
            self.models = self.models.condition_on(xp, dx, dy, dth)
        except Exception as exc:  # keep the old models; the data stays in the dataset
            self.faults["condition_failures"] += 1
            self.message = f"step {self.step_index}: could not condition the GPs ({exc}); refitting"
            self._refit()

    def _prune(self) -> None:
        """Keep the max_data most informative rows (greedy log det), then refit."""
        keep = greedy_logdet_subset(self.data, self.models, self.config.max_data)
        self.pruned_rows += len(self.data) - len(keep)
        self.data = self.data.subset(keep)
        self.data_xy = [self.data_xy[i] for i in keep]
        self._refit()

    def _refit(self) -> None:
        self._since_refit = 0
        if len(self.data) < 3:
            raise ValueError("not enough data to fit the models (need at least 3 rows)")
        try:
            fitted = DynamicsModels.fit(
                self.data, init=self.models, seed=self.config.seed * 7919 + len(self.data), car=self.car
            )
            self.models = fitted.scaled(self.variance_scale)
        except Exception as exc:
            self.faults["fit_failures"] += 1
            self.message = f"step {self.step_index}: hyperparameter fit failed ({exc}); kept the previous models"
            if self.models is not None:
                try:
                    self.models = DynamicsModels.with_params(self.data, self.models.params())
                except Exception:  # the newest rows stay in the dataset for the next refit
                    self.faults["condition_failures"] += 1

    def _on_crash(self, track: Track) -> None:
        self.crashes.append((float(self.state[X]), float(self.state[Y])))
        if self.phase.name in ("racing", "test") and self.lap_crash is None:
            self.lap_crash = (self.lap_steps, float(self.s))
        self.safety[self.phase.name]["crashes"] += 1
        # Put the car back on the centre line, heading along the track, and go on.
        f = track.frame(self.s)
        self.state = np.array([f.point[0], f.point[1], math.atan2(f.tangent[1], f.tangent[0]), min(self.state[V], 0.5)])
        self.plan = None
        self.message = f"step {self.step_index}: crash at s = {self.s:.1f} m"

    def _count_safety(self, clearance: float) -> None:
        """Per phase: steps, steps with part of the car's body beyond a border, the worst clearance."""
        st = self.safety.setdefault(
            self.phase.name, {"steps": 0, "crashes": 0, "steps_body_outside": 0, "min_clearance": math.inf}
        )
        st["steps"] += 1
        st["steps_body_outside"] += int(clearance < self.car.width / 2)
        st["min_clearance"] = min(st["min_clearance"], float(clearance))

    def _watch_stall(self) -> None:
        """Count consecutive steps at a standstill (a stalled race lap is given up)."""
        self.standstill = self.standstill + 1 if self.state[V] < 0.05 else 0

    def _maybe_end_phase(self, track) -> None:
        phase = self.phase
        if phase.steps is not None:
            if self.phase_steps >= phase.steps:
                self._next_phase()
            return
        racing_done = self.lap_progress >= track.length
        crashed_out = self.lap_crash is not None and not self.config.endless
        too_long = self.lap_steps > self.config.lap_time_factor * track.length / (self.v_ref * DT)
        self.lap_stalled = self.standstill >= self.config.stall_steps
        if racing_done or crashed_out or too_long or self.lap_stalled:
            if self.config.endless and self.phase_index + 1 >= len(self.scenario.phases):
                self._close_phase()
                self.lap += 1
                self.lap_progress -= track.length if racing_done else self.lap_progress
                self.lap_steps = 0
                self.lap_lateral = []
                self.lap_crash = None
                self.lap_stalled = False
                self.standstill = 0
                return
            self._next_phase()

    def _record(self, plan: Plan | None, crashed: bool, lateral: float) -> None:
        q = self.config.quality_every
        rmse = float("nan")
        if q and self.models is not None and self.step_index % q == 0:
            rmse = float(np.mean([m["rmse"] for m in model_quality(self.models, self.car).values()]))
        s = self.state
        self.records.append(
            StepRecord(
                step=self.step_index,
                time=self.time,
                x=float(s[X]),
                y=float(s[Y]),
                theta=float(s[THETA]),
                v=float(s[V]),
                a=float(self.control[0]),
                alpha=float(self.control[1]),
                s=float(self.s),
                lateral=float(lateral),
                phase=self.phase.name,
                track=self.phase.track or "free-area",
                crashed=crashed,
                scp_ms=plan.time_total * 1e3 if plan is not None else float("nan"),
                iterations=plan.iterations if plan is not None else 0,
                status=plan.status if plan is not None else "",
                entropy=float(np.sum(plan.entropy)) if plan is not None else float("nan"),
                n_data=len(self.data),
                model_rmse=rmse,
            )
        )

    # ------------------------------------------------------------ reading

    def snapshot(self) -> Snapshot:
        return self._snapshot

    def _make_snapshot(self) -> Snapshot:
        data = self.data
        return Snapshot(
            step=self.step_index,
            time=self.time,
            phase=self.phase.name,
            track=self.phase.track,
            state=self.state.copy(),
            control=self.control.copy(),
            s=float(self.s),
            lateral=float(self.records[-1].lateral) if self.records else 0.0,
            lap=self.lap,
            plan=self.plan,
            n_data=len(data),
            learning=self.learning,
            gamma=self.gamma,
            objective=self.objective,
            v_ref=self.v_ref,
            kappa=self.kappa,
            horizon=self.horizon,
            done=self.done,
            crashes=tuple(self.crashes),
            faults=dict(self.faults),
            data_xy=np.array(self.data_xy).reshape(-1, 2),
            data_xa=data.xa.copy(),
            data_collected=data.collected.copy(),
            message=self.message,
        )

    def run(self, max_steps: int | None = None, progress=None) -> None:
        """Step until the scenario is done (or max_steps); `progress(sim)` is called after each step."""
        n = 0
        while not self.done and (max_steps is None or n < max_steps):
            self.step()
            n += 1
            if progress is not None:
                progress(self)

    def scp_stats(self) -> dict:
        out = {}
        for name, st in self._phase_stats.items():
            ms = np.asarray(st["ms"])
            out[name] = {
                "step_ms_median": float(np.median(ms)) if ms.size else float("nan"),
                "step_ms_p90": float(np.percentile(ms, 90)) if ms.size else float("nan"),
                "iterations_median": float(np.median(st["it"])) if st["it"] else float("nan"),
                "fallbacks": int(np.sum(st["fallbacks"])),
            }
        return out

    def calibration_summary(self) -> dict:
        """{phase: {"one_step": {gp: coverage}, "horizon": {k: coverage}}} (`Coverage.to_dict`)."""
        return {
            phase: {"one_step": {name: c.to_dict() for name, c in cal["one_step"].items()},
                    "horizon": {str(k): c.to_dict() for k, c in sorted(cal["horizon"].items())}}
            for phase, cal in self.calibration.items()
        }

    def metrics(self) -> dict:
        quality = model_quality(self.models, self.car) if self.models is not None else {}
        return {
            "scenario": self.config.scenario,
            "seed": self.config.seed,
            "track": self.config.track,
            "objective": self.objective,
            "n_data": len(self.data),
            "model_quality": quality,
            "races": self.races,
            "scp": self.scp_stats(),
            "learning_crashes": self.safety.get("learning", {}).get("crashes", 0),
            "safety": {phase: dict(st) for phase, st in self.safety.items()},
            "calibration": self.calibration_summary(),
            "variance_scale": dict(zip(("gp_x", "gp_y", "gp_theta"), self.variance_scale.tolist())),
            "kappa": self.kappa,
            "gp_inputs": self.data.input_set,
            "pruned_rows": self.pruned_rows,
            "faults": dict(self.faults),
        }
