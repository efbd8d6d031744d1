"""The learner: the dataset, the three GPs and how they learn while the car drives.

Each observed step is first graded against the models (the calibration counts, which also drive
the variance scale), then, while learning, added to the data: the GPs are conditioned on the new
row, refitted every `refit_every` rows, and the data pruned past 110 % of `max_data`. Every value
the learner holds (`data`, `data_xy`, `models`, `variance_scale`, `calibration`) is replaced, never
changed in place, so a snapshot can share it.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import math
from typing import Callable, Mapping

import numpy as np

from ..car import DT, X, Y, CarParams, step as car_step
from ..control import Plan
from ..models.calibration import (
    Coverage,
    HorizonScale,
    VarianceScale,
    horizon_squared,
    one_step_squared,
    step_factors,
)
from ..models.dynamics import FIT_RESTARTS, GP_NAMES, Dataset, DynamicsModels, greedy_logdet_subset
from .config import SimConfig
from .drivers import admissible

RESCALE_TOLERANCE = 0.05
"""The models take new variance scales only when one moved by more than this fraction."""
FRESH_UNTIL = 2.0
"""A refit tries fresh hyperparameter starts (`FIT_RESTARTS`) besides the warm one only while the
data have fewer than this many times the rows of the models' first fit, and once more at the end of
a learning phase (`Learner.end_learning`); the refits between take the warm start alone, a quarter
of the cost. In 540 in-loop refits (online AL, seeds 0-8, upenn and ucb, a first fit on the 50 rows
of the random driver) a fresh start found a better optimum only at 60 and 70 rows; without the
refit at the end, 5 of the 360 final (dataset, GP) models of reproduce's Table I were over 10 % worse
than a fresh fit (docs/modelling.md, "Hyperparameter fits")."""


@dataclasses.dataclass(frozen=True)
class PhaseCalibration:
    """One phase's calibration counts (`Coverage`); replaced, never changed, as errors come in."""

    one_step: Mapping[str, Coverage]
    """Per GP: the one-step errors of the observed increments."""
    horizon: Mapping[int, Coverage]
    """Per horizon step k: the true car's open-loop position after k steps against the plan's."""

    @classmethod
    def empty(cls) -> "PhaseCalibration":
        return cls({name: Coverage(1) for name in GP_NAMES}, {})

    def to_dict(self) -> dict:
        """{"one_step": {gp: coverage}, "horizon": {k: coverage}} (`Coverage.to_dict`)."""
        return {"one_step": {name: c.to_dict() for name, c in self.one_step.items()},
                "horizon": {str(k): c.to_dict() for k, c in sorted(self.horizon.items())}}


class Learner:
    """The data and models of one run and the calibration of the models' predictions.

    Faults it survives (a failed fit or update keeps the old models, the data stays) are passed to
    `report(kind, message)`.
    """

    def __init__(self, config: SimConfig, car: CarParams, report: Callable[[str, str], None]) -> None:
        self.config = config
        self.car = car
        self._report = report
        self.data = Dataset.empty(config.gp_inputs)
        self.data_xy = np.zeros((0, 2))
        """(N, 2) where each row was collected (not a GP feature; NaN for loaded rows)."""
        self.models: DynamicsModels | None = None
        self.variance_scale = np.ones(3)
        """The factor on each GP's variances that `models` carry (`VarianceScale`)."""
        self._scale_estimates = [VarianceScale() for _ in GP_NAMES]
        self._horizon_estimate = HorizonScale()
        self.horizon_scale: tuple[float, ...] = ()
        """The factor on each horizon step's position covariance the plans take (`HorizonScale`;
        empty unless `recalibrate_horizon`)."""
        self.calibration: Mapping[str, PhaseCalibration] = {}
        """Per phase name: the calibration counts."""
        self.pruned_rows = 0
        """Rows dropped by pruning so far."""
        self.fits = 0
        """Hyperparameter fits run on the caller's thread so far (`refit`)."""
        self._since_refit = 0
        self._first_fit_rows = 0
        """Rows of the models' first fit (`FRESH_UNTIL`)."""
        self._last_fresh = False
        """Whether the last refit had the fresh starts."""
        self._pending: _PendingRefit | None = None
        if config.dataset is not None:
            self.data = Dataset.load(config.dataset)
            self.data_xy = np.full((len(self.data), 2), math.nan)
            if len(self.data) < 3:
                raise ValueError(f"{config.dataset}: only {len(self.data)} rows; a model needs at least 3")
            self.models = DynamicsModels.fit(self.data, restarts=self._restarts(self.data), seed=config.seed, car=car)

    # ------------------------------------------------------------ grading the models

    def grade(self, phase: str, x0: np.ndarray, xp: np.ndarray, observed: np.ndarray, plan: Plan | None) -> None:
        """Count this step's one-step errors and, for a track plan, where the true car driven open loop
        with the plan's inputs lands against the predicted position covariance (`models.calibration`);
        then carry the new variance scales (when `recalibrate`)."""
        if self.models is None:
            return
        cal = self.calibration.get(phase) or PhaseCalibration.empty()
        squared = one_step_squared(self.models, xp, observed)
        for (name, sq), scale, estimate in zip(squared.items(), self.variance_scale, self._scale_estimates):
            estimate.add(sq * scale)
        one_step = {name: cal.one_step[name].added(sq) for name, sq in squared.items()}
        if self.config.recalibrate:
            self._rescale([e.value for e in self._scale_estimates])
        horizon = cal.horizon
        if plan is not None and plan.position_cov is not None and plan.status != "fallback":
            horizon = dict(horizon)
            squared = self._horizon_errors(x0, plan)  # under the plan's covariances, scaled by horizon_scale
            for k, sq in enumerate(squared, 1):
                horizon[k] = (horizon.get(k) or Coverage(2)).added(float(sq))
            self._horizon_estimate.add(squared * step_factors(self.horizon_scale, len(squared)))
            if self.config.recalibrate_horizon:
                self.horizon_scale = self._horizon_estimate.value
        self.calibration = {**self.calibration, phase: PhaseCalibration(one_step, horizon)}

    def _horizon_errors(self, x0: np.ndarray, plan: Plan) -> np.ndarray:
        """(H,) squared Mahalanobis distances of the true car's open-loop positions under the plan."""
        state, positions = x0, []
        for u in plan.inputs:
            state = car_step(state, admissible(state, u, self.car), DT, self.car)
            positions.append(state[[X, Y]])
        return horizon_squared(np.array(positions), plan.states[1:, :2], plan.position_cov)

    def _rescale(self, scales) -> None:
        """Carry the variance scales `scales` on the models (when one moved by more than 5 %)."""
        scales = np.asarray(scales, dtype=float)
        if np.all(np.abs(scales / self.variance_scale - 1.0) <= RESCALE_TOLERANCE):
            return
        self.models = self.models.scaled(scales / self.variance_scale)
        self.variance_scale = scales

    # ------------------------------------------------------------ learning

    def collect(self, phase: str, x0: np.ndarray, xp: np.ndarray, observed: np.ndarray) -> None:
        """Add the observed increments at the features of this step; update the models."""
        dx, dy, dth = observed
        self.data = self.data.append(xp, dx, dy, dth, collected=phase != "initial")
        self.data_xy = np.vstack([self.data_xy, [[float(x0[X]), float(x0[Y])]]])
        if self.models is None:
            return
        if len(self.data) > 1.1 * self.config.max_data:
            self._prune()
            return
        self._since_refit += 1
        pending = self._pending
        due = self._since_refit >= self._refit_interval()
        if pending is not None and len(self.data) >= pending.due:
            self._take_over()
        elif not due or self.config.refit_delay > 0:
            try:
                self.models = self.models.condition_on(xp, dx, dy, dth)
            except Exception as exc:  # keep the old models; the data stays in the dataset
                self._report("condition_failures", f"could not condition the GPs ({exc}); refitting")
                self.refit()
                return
        if due:
            self._start_refit()

    def _refit_interval(self) -> int:
        """New rows between refits: refit_every, or refit_fraction of the data at the last refit."""
        rows_then = len(self.data) - self._since_refit
        return max(self.config.refit_every, math.ceil(self.config.refit_fraction * rows_then))

    def _prune(self) -> None:
        """Keep the max_data most informative rows (greedy log det), then refit (unless a refit came
        within the last refit_every rows: then the models keep its hyperparameters on the rows kept)."""
        keep = greedy_logdet_subset(self.data, self.models, self.config.max_data)
        self.pruned_rows += len(self.data) - len(keep)
        self.data = self.data.subset(keep)
        self.data_xy = self.data_xy[keep]
        recent = self._since_refit < self.config.refit_every and self._pending is None
        if self.config.refit_delay == 0 and not recent:
            self.refit()
            return
        # The models at once on the rows kept (their hyperparameters as they are), the refit behind.
        self._adopt(lambda: DynamicsModels.with_params(self.data, self.models.params()), scale=False)
        if not recent:
            self._start_refit()

    # ------------------------------------------------------------ refits

    @property
    def refit_due(self) -> int | None:
        """The row count at which the pending refit's models take over (None: none pending)."""
        return None if self._pending is None else self._pending.due

    def _start_refit(self) -> None:
        """Refit on the data so far: at once with `refit_delay` 0, else in the refit worker, its
        models taking over `refit_delay` rows later (`_take_over`)."""
        if self.config.refit_delay == 0:
            self.refit()
            return
        self.drop_pending()
        self._since_refit = 0
        data, init = self.data, self.models
        future = _refit_worker().submit(DynamicsModels.fit, data, init=init, restarts=self._restarts(data),
                                        seed=self._fit_seed(data), car=self.car)
        self._pending = _PendingRefit(future, rows=len(data), due=len(data) + self.config.refit_delay)

    def _take_over(self) -> None:
        """The pending refit's models, conditioned on the rows collected since it started (waiting for
        it if it is not done: the step it takes over at is fixed, however fast the machine)."""
        pending, self._pending = self._pending, None
        since = self.data.subset(np.arange(pending.rows, len(self.data)))
        self._adopt(lambda: pending.future.result().condition_on(since.xp, since.dx, since.dy, since.dtheta))

    def finish_pending(self) -> None:
        """Take the pending refit over now (the learning phase ended: nothing of it is lost)."""
        if self._pending is not None:
            self._take_over()

    def end_learning(self) -> None:
        """A learning phase ended: take a pending refit over, then refit once more with the fresh
        starts unless the last refit had them on the same rows, so that the models a learning phase
        hands on are at the best optimum the data support (`FRESH_UNTIL`), for one refit per phase."""
        self.finish_pending()
        if self.models is not None and not (self._since_refit == 0 and self._last_fresh):
            self.refit(fresh=True)

    def drop_pending(self) -> None:
        """Forget the pending refit (a reset, learning switched off); the models stay as they are."""
        if self._pending is not None:
            self._pending.future.cancel()
            self._pending = None

    def _fit_seed(self, data: Dataset) -> int:
        return self.config.seed * 7919 + len(data)

    def _restarts(self, data: Dataset, fresh: bool = False) -> int:
        """Fresh starts of a refit on `data` (`FRESH_UNTIL`, or `fresh`); the first fit sets the rows
        it counts from."""
        if self.models is None:
            self._first_fit_rows = len(data)
        restarts = FIT_RESTARTS if fresh or len(data) < FRESH_UNTIL * self._first_fit_rows else 0
        self._last_fresh = restarts > 0
        return restarts

    def refit(self, fresh: bool = False) -> None:
        """Fit the hyperparameters afresh (warm-started from the current ones; with the fresh starts
        while the data are new, or with `fresh`) and condition on all data, at once (a pending refit
        is dropped)."""
        self.drop_pending()
        self._since_refit = 0
        self.fits += 1
        if len(self.data) < 3:
            raise ValueError("not enough data to fit the models (need at least 3 rows)")
        data, init = self.data, self.models
        restarts = self._restarts(data, fresh)
        self._adopt(lambda: DynamicsModels.fit(data, init=init, restarts=restarts, seed=self._fit_seed(data),
                                               car=self.car))

    def _adopt(self, fitted: Callable[[], DynamicsModels], scale: bool = True) -> None:
        """Take the models `fitted()` gives (with the variance scales when `scale`); if it fails, keep
        the previous hyperparameters on all the data, or else the previous models."""
        try:
            models = fitted()
            self.models = models.scaled(self.variance_scale) if scale else models
        except Exception as exc:
            self._report("fit_failures", f"hyperparameter fit failed ({exc}); kept the previous models")
            if self.models is not None:
                try:
                    self.models = DynamicsModels.with_params(self.data, self.models.params())
                except Exception:  # the newest rows stay in the dataset for the next refit
                    self._report("condition_failures", f"hyperparameter fit failed ({exc}) and the previous "
                                 "hyperparameters do not take the new rows; kept the previous models")


@dataclasses.dataclass(frozen=True)
class _PendingRefit:
    future: concurrent.futures.Future
    rows: int
    """Rows of the data it fits."""
    due: int
    """The row count at which its models take over."""


@functools.cache
def _refit_worker() -> concurrent.futures.ThreadPoolExecutor:
    """The thread that refits off the loop's thread, one for the process, made at the first refit.
    (numpy and LAPACK release the GIL in the fit's factorisations; its calls limit BLAS through
    `one_blas_thread`, held as long as either thread is inside one.)"""
    return concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="rhalc-refit")
