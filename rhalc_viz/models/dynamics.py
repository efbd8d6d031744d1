"""Training data and the three GP models of the car's increments (paper Sec. IV-A)."""

from __future__ import annotations

import dataclasses
import functools
import zipfile
from pathlib import Path

import numpy as np

from ..car import ACCEL, STEER, THETA, V, CarParams, GPInputs, feature_speed, features_p
from ..threads import one_blas_thread
from .gp import GP, GPBounds, GPParams, se_kernel, sq_dist
from .stack import GPStack

GP_NAMES = ("gp_x", "gp_y", "gp_theta")
FIT_RESTARTS = 3
"""Fresh starts of every hyperparameter fit besides the warm start (see `GP.fit`)."""
FIT_ROWS = 150
"""Hyperparameters are fitted on at most this many rows (a seeded random subset; the GPs are then
conditioned on all rows), so a refit costs at most what it costs at N = 150 (scripts/refit_cost.py)."""


@dataclasses.dataclass(frozen=True)
class Dataset:
    """GP training data: features and the observed increments, one row per collected step."""

    xp: np.ndarray
    """(N, 4) inputs of GP_x and GP_y: [cos theta, sin theta, v, alpha]."""
    dx: np.ndarray
    """(N,) observed x increments."""
    dy: np.ndarray
    """(N,) observed y increments."""
    dtheta: np.ndarray
    """(N,) observed heading increments."""
    collected: np.ndarray
    """(N,) True where the run collected the row, False for initial data."""
    input_set: GPInputs = "mid-speed"
    """Which speed column 2 of xp holds: v_mid (mid-speed) or v_k (paper); see `feature_speed`."""

    def __post_init__(self) -> None:
        feature_speed(0.0, 0.0, 0.0, self.input_set)  # validates the name
        n = len(self.xp)
        if np.ndim(self.xp) != 2 or np.shape(self.xp)[1] != 4:
            raise ValueError(f"Dataset.xp must have shape (N, 4), got {np.shape(self.xp)}")
        for name in ("dx", "dy", "dtheta", "collected"):
            if np.shape(getattr(self, name)) != (n,):
                raise ValueError(f"Dataset.{name} must have shape ({n},) to match xp, got {np.shape(getattr(self, name))}")
        for name in ("xp", "dx", "dy", "dtheta"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"Dataset.{name} holds non-finite values")

    @property
    def xa(self) -> np.ndarray:
        """(N, 2) inputs of GP_theta: [v, alpha]."""
        return self.xp[:, 2:]

    def __len__(self) -> int:
        return len(self.xp)

    @classmethod
    def empty(cls, input_set: GPInputs = "mid-speed") -> "Dataset":
        return cls(np.zeros((0, 4)), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0, dtype=bool), input_set)

    def features(self, state: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """The x_p row of a step from `state` (x, y, theta, v) with input `u` = (a, alpha)."""
        return features_p(state[THETA], feature_speed(state[V], u[ACCEL], dt, self.input_set), u[STEER])

    def append(self, xp, dx, dy, dtheta, collected: bool) -> "Dataset":
        xp = np.atleast_2d(np.asarray(xp, dtype=float))
        m = len(xp)
        return Dataset(
            np.vstack([self.xp, xp]),
            np.concatenate([self.dx, np.broadcast_to(dx, (m,))]),
            np.concatenate([self.dy, np.broadcast_to(dy, (m,))]),
            np.concatenate([self.dtheta, np.broadcast_to(dtheta, (m,))]),
            np.concatenate([self.collected, np.full(m, collected)]),
            self.input_set,
        )

    def subset(self, index) -> "Dataset":
        return Dataset(
            self.xp[index], self.dx[index], self.dy[index], self.dtheta[index], self.collected[index], self.input_set
        )

    def targets(self, name: str) -> np.ndarray:
        return {"gp_x": self.dx, "gp_y": self.dy, "gp_theta": self.dtheta}[name]

    def inputs(self, name: str) -> np.ndarray:
        return self.xa if name == "gp_theta" else self.xp

    def save(self, path: str | Path) -> None:
        """Write an .npz with arrays xp, xa, dx, dy, dtheta, collected and inputs, the input set
        (atomically)."""
        from ..files import atomic_write

        with atomic_write(path, "wb") as f:
            np.savez(f, xp=self.xp, xa=self.xa, dx=self.dx, dy=self.dy, dtheta=self.dtheta, collected=self.collected,
                     inputs=np.array(self.input_set))

    @classmethod
    def load(cls, path: str | Path) -> "Dataset":
        """Read a dataset written by `save`; errors name the file, the array and the fix."""
        path = Path(path)
        fix = "write one with `python app.py run --out DIR` (its dataset.npz)"
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise ValueError(f"{path}: no such dataset file") from None
        except Exception as exc:  # zipfile.BadZipFile, ValueError, OSError ...
            # numpy takes any file that is not a zip for a pickle, and names allow_pickle for an object
            # array; neither is a way to read a dataset, which holds number arrays only
            reason = ("a folder, not a file" if path.is_dir() else
                      "not a zip archive, as .npz files are" if not zipfile.is_zipfile(path) else
                      "it holds Python objects, not number arrays" if "allow_pickle" in str(exc) else str(exc))
            raise ValueError(f"{path}: not a readable .npz dataset ({reason}); {fix}") from None
        missing = [k for k in ("xp", "dx", "dy", "dtheta") if k not in arrays]
        if missing:
            has = f"it has {', '.join(arrays)}" if arrays else "it has no arrays"
            raise ValueError(f"{path}: missing array(s) {', '.join(missing)} ({has}), so not a dataset written by "
                             f"rhalc-viz: expected xp (N x 4), dx, dy, dtheta (N); {fix}")
        collected = arrays.get("collected", np.zeros(len(arrays["xp"]), dtype=bool))
        input_set = str(arrays["inputs"]) if "inputs" in arrays else "paper"  # files from before the option
        try:
            return cls(
                np.asarray(arrays["xp"], dtype=float),
                np.asarray(arrays["dx"], dtype=float),
                np.asarray(arrays["dy"], dtype=float),
                np.asarray(arrays["dtheta"], dtype=float),
                np.asarray(collected, dtype=bool),
                input_set,
            )
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{path}: {exc}") from None


@dataclasses.dataclass(frozen=True)
class DynamicsModels:
    """GP_x, GP_y (inputs x_p) and GP_theta (inputs x_a), each conditioned on the same dataset."""

    gp_x: GP
    gp_y: GP
    gp_theta: GP
    input_set: GPInputs = "mid-speed"
    """The speed input the GPs were trained on (`Dataset.input_set`); the controller's rollout uses it."""

    def __iter__(self):
        return iter((self.gp_x, self.gp_y, self.gp_theta))

    @functools.cached_property
    def stack(self) -> GPStack:
        """The three GPs queried together at x_p (`GPStack`; GP_theta sees its last two columns)."""
        return GPStack(tuple(self), self.gp_x.X, (range(4), range(4), range(2, 4)))

    @property
    def n_data(self) -> int:
        return self.gp_x.n

    @classmethod
    @one_blas_thread
    def fit(
        cls,
        data: Dataset,
        *,
        init: "DynamicsModels | None" = None,
        restarts: int = FIT_RESTARTS,
        seed: int = 0,
        car: CarParams = CarParams(),
        max_rows: int = FIT_ROWS,
    ) -> "DynamicsModels":
        """Fit each GP's hyperparameters by maximum marginal likelihood: the warm start `init` against
        `restarts` fresh starts, within `fit_bounds` (the highest likelihood wins; see `GP.fit`), on
        at most `max_rows` rows; then condition on all of `data`."""
        rows = data
        if len(data) > max_rows:
            rows = data.subset(np.sort(np.random.default_rng(seed).choice(len(data), max_rows, replace=False)))
        gps = {}
        for i, name in enumerate(GP_NAMES):
            start = getattr(init, name).params if init is not None else None
            gp = GP.fit(rows.inputs(name), rows.targets(name), init=start, bounds=fit_bounds(name, car),
                        restarts=restarts, seed=seed + i)
            gps[name] = gp if rows is data else GP(data.inputs(name), data.targets(name), gp.params)
        return cls(**gps, input_set=data.input_set)

    def params(self) -> dict[str, GPParams]:
        """The hyperparameters of each GP, by name (the inverse of `with_params`)."""
        return {name: getattr(self, name).params for name in GP_NAMES}

    @classmethod
    def with_params(cls, data: Dataset, params: dict[str, GPParams]) -> "DynamicsModels":
        gps = {name: GP(data.inputs(name), data.targets(name), params[name]) for name in GP_NAMES}
        return cls(**gps, input_set=data.input_set)

    def condition_on(self, xp: np.ndarray, dx, dy, dtheta) -> "DynamicsModels":
        """Add rows without refitting hyperparameters (cheap Cholesky update)."""
        xp = np.atleast_2d(xp)
        return DynamicsModels(
            self.gp_x.condition_on(xp, np.atleast_1d(dx)),
            self.gp_y.condition_on(xp, np.atleast_1d(dy)),
            self.gp_theta.condition_on(xp[:, 2:], np.atleast_1d(dtheta)),
            self.input_set,
        )


    def scaled(self, scales) -> "DynamicsModels":
        """Each GP's variances times its entry of `scales` (gp_x, gp_y, gp_theta); see `GP.scaled`."""
        return DynamicsModels(*(gp.scaled(c) for gp, c in zip(self, scales)), self.input_set)


def random_dataset(rng: np.random.Generator, n: int, car: CarParams = CarParams(), noise_std: float = 0.0,
                   input_set: GPInputs = "mid-speed") -> Dataset:
    """n steps of the true car from random headings and speeds with random admissible inputs (the
    speed stays within its bounds), observed with Gaussian noise of std `noise_std`."""
    from ..car import DT, step

    theta, v = rng.uniform(-np.pi, np.pi, n), rng.uniform(car.v_min, car.v_max, n)
    a = np.clip(rng.uniform(car.a_min, car.a_max, n), (car.v_min - v) / DT, (car.v_max - v) / DT)
    alpha = rng.uniform(car.steer_min, car.steer_max, n)
    x0 = np.column_stack([np.zeros(n), np.zeros(n), theta, v])
    d = (step(x0, np.column_stack([a, alpha]), DT, car) - x0)[:, :3] + noise_std * rng.normal(size=(n, 3))
    xp = features_p(theta, feature_speed(v, a, DT, input_set), alpha)
    return Dataset(xp, d[:, 0], d[:, 1], d[:, 2], np.ones(n, bool), input_set)


def fit_bounds(name: str, car: CarParams = CarParams()) -> GPBounds:
    """Hyperparameter bounds of GP `name` from the physical range of each input: cos and sin of
    the heading span 2, the speed v_max - v_min, the steering steer_max - steer_min (see
    `GPBounds.for_ranges`)."""
    speed, steer = car.v_max - car.v_min, car.steer_max - car.steer_min
    return GPBounds.for_ranges((speed, steer) if name == "gp_theta" else (2.0, 2.0, speed, steer))


def greedy_logdet_subset(data: Dataset, models: DynamicsModels, k: int) -> np.ndarray:
    """Indices of k rows chosen greedily to maximise sum_g log det(K_g[S, S] + sn2_g I).

    Each pick adds the row with the largest total gain sum_g log d_g, where d_g is the row's
    variance under GP g (noise included) conditioned on the rows already picked: a pivoted
    Cholesky of K_g + sn2_g I per GP (Seeger et al. 2003, "fast forward selection"). The log det is
    submodular, so greedy selection is within (1 - 1/e) of the best subset.
    """
    n = len(data)
    if k >= n:
        return np.arange(n)
    factors = []
    for name in GP_NAMES:
        gp = getattr(models, name)
        p = gp.params
        Z = data.inputs(name) / p.length_scales
        K = se_kernel(sq_dist(Z, Z), p.signal_var)
        K[np.diag_indices(n)] += p.noise_var
        factors.append((K, K.diagonal().copy(), np.zeros((k, n))))
    chosen = np.zeros(k, dtype=int)
    free = np.ones(n, dtype=bool)
    for j in range(k):
        gain = sum(np.log(np.maximum(d, 1e-300)) for _, d, _ in factors)
        gain[~free] = -np.inf
        i = int(np.argmax(gain))
        chosen[j] = i
        free[i] = False
        for K, d, L in factors:
            # New row of the partial Cholesky factor: (K[i] - L[:j, i] . L[:j]) / sqrt(d_i).
            row = (K[i] - L[:j, i] @ L[:j]) / np.sqrt(d[i])
            L[j] = row
            d -= row**2
    return np.sort(chosen)
