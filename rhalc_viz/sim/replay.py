"""Replays: what a run writes down for the web app to look back at it, and its snapshots read back.

`ReplayRecorder.add(snap)` after every step keeps what the app shows of that step, and `save()`
writes it as one `replay.npz`. Its layout comes from the dataclasses it records (`_columns.Table`):
a column per field of the snapshot (`snap.*`: the car, the status, the live settings and the plan
with its covariances and tightened half-planes) and of its newest step record (`record.*`), each
with the dtype of its type. Written by hand are only what a snapshot holds beyond values: the data,
as a log of every row the run ever held (float64, so the models come back exactly) plus, per step,
which of those rows were the dataset; the hyperparameters, once per change (a refit or a new
variance scale); the faults; the variance scale and pruned rows of the counts; the config.

`Replay.load(folder)` reads the file back, and `Replay.frame(i)` is the `Snapshot` the app showed
after step i + 1: the same type the live app draws, so the viewer draws a replay with its live
code. Its models are the recorded hyperparameters conditioned on the data of that step (cached);
nothing recorded is recomputed. A replayed frame's `tallies` hold only the variance scale and the
pruned rows: the run's final counts are in metrics.json (`Replay.metrics`). A file of an older
format is read through `_upgrade_v1`; a live setting the file does not have shows the run's
starting value.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import types
import zipfile
from pathlib import Path
from typing import Literal, get_args

import numpy as np

from ..car import CarParams
from ..control import Plan, SCPParams
from ..files import atomic_write, jsonable
from ..models.dynamics import GP_NAMES, Dataset, DynamicsModels
from ..models.gp import GPParams
from ..track import HalfPlanes, Track
from ._columns import Strings, Table
from .config import SimConfig
from .metrics import RunMetrics
from .records import RecordTail, StepRecord
from .settings import SETTING, Settings
from .snapshot import Snapshot, Tallies

REPLAY_FILE = "replay.npz"
"""The replay's file in a run folder (beside metrics.json, dataset.npz, trajectory.csv/png)."""
FORMAT = 2
"""Version of the replay file's layout: 2 (the columns of `_columns.Table`); 1 is read through
`_upgrade_v1`; a reader refuses others."""
MODEL_CACHE = 32
"""Conditioned models a `Replay` keeps (least recently used dropped)."""
Jump = Literal["crash", "phase", "lap"]
"""What `Replay.next_event` looks for."""
JUMPS: tuple[str, ...] = get_args(Jump)

_BY_HAND = ("geometry", "faults", "data", "data_xy", "models", "records", "tallies", "config", "scenario", "car",
            "run", "applied")
"""Snapshot fields outside its table: written by hand (the data, the models, the faults, the counts,
the config), derived (geometry, car, scenario) or the reader's own (run, applied)."""
_HAND_WRITTEN = ("format", "strings", "config", "faults", "fault_kinds", "variance_scale", "pruned_rows", "log",
                 "epoch_ids", "epoch_sizes", "epoch_start", "input_set", "gp_dims", "model_params", "epoch", "rows",
                 "model", "model_rows")


def _tables() -> tuple[Table, Table]:
    """(the snapshot's table, the step record's table)."""
    return Table(Snapshot, "snap", skip=_BY_HAND), Table(StepRecord, "record")


def _rerun(folder: Path) -> str:
    return f"record one with `python app.py run --out {folder}`"


def _params_vector(models: DynamicsModels) -> np.ndarray:
    """The three GPs' hyperparameters as one vector: per GP its length scales, sf2, sn2."""
    return np.concatenate([np.r_[p.length_scales, p.signal_var, p.noise_var] for p in models.params().values()])


def _params_from_vector(vector: np.ndarray, dims: dict[str, int]) -> dict[str, GPParams]:
    out, i = {}, 0
    for name in GP_NAMES:
        d = dims[name]
        out[name] = GPParams(vector[i:i + d].copy(), float(vector[i + d]), float(vector[i + d + 1]))
        i += d + 2
    return out


class ReplayRecorder:
    """Collects one run's replay from its snapshots, one `add` per step; `save` writes replay.npz."""

    def __init__(self, first: Snapshot) -> None:
        """`first`: the snapshot before the first step (the run's initial data)."""
        self.config = first.config
        self.input_set = first.data.input_set
        self.strings = Strings()
        self.snaps, self.records = _tables()
        self.steps: dict[str, list] = collections.defaultdict(list)
        """The hand-written columns, per step."""
        self.fault_kinds: dict[str, int] = {}
        # The data: every row the run held, in the order it first held it, and per step which.
        self._rows: list[np.ndarray] = []
        self._rows_n = 0
        self._data: Dataset = Dataset.empty(self.input_set)
        self._ids = np.zeros(0, dtype=np.int64)
        self._epochs: list[tuple[np.ndarray, int]] = []
        """(ids of the rows at its start, log size at its start) of each stretch of appends."""
        self._models = None
        self._model_events: list[np.ndarray] = []
        self._dims = {name: getattr(first.models, name).dim for name in GP_NAMES} if first.models else None
        self._track_data(first)

    # ------------------------------------------------------------------ per step

    def add(self, snap: Snapshot) -> None:
        """Record the step that made `snap` (call once after every step)."""
        self.snaps.add(snap)
        self.records.add(snap.records[-1])
        s = self.steps
        s["faults"].append({self.fault_kinds.setdefault(k, len(self.fault_kinds)): v for k, v in snap.faults.items()})
        s["variance_scale"].append(snap.tallies.variance_scale)
        s["pruned_rows"].append(snap.tallies.pruned_rows)
        self._track_data(snap)
        s["epoch"].append(len(self._epochs) - 1)
        s["rows"].append(self._rows_n)
        self._track_models(snap)

    def _track_data(self, snap: Snapshot) -> None:
        """Follow the dataset: appended rows extend the log; any other change (pruning) starts a
        new epoch whose rows are found in the log by their values (new ones are logged)."""
        new, old = snap.data, self._data
        if new is old and self._epochs:
            return
        n_old = len(old)
        if self._epochs and len(new) >= n_old and np.array_equal(new.xp[:n_old], old.xp) and \
                np.array_equal(new.dtheta[:n_old], old.dtheta):
            added = self._log(new, snap.data_xy, np.arange(n_old, len(new)))
            self._ids = np.concatenate([self._ids, added])
        else:
            known = {self._key(old, i): int(j) for i, j in enumerate(self._ids)}
            ids = np.array([known.get(self._key(new, i), -1) for i in range(len(new))], dtype=np.int64)
            fresh = np.flatnonzero(ids < 0)
            ids[fresh] = self._log(new, snap.data_xy, fresh)
            self._ids = ids
            self._epochs.append((ids.copy(), self._rows_n))
        self._data = new

    @staticmethod
    def _key(data: Dataset, i: int) -> bytes:
        return data.xp[i].tobytes() + np.array([data.dx[i], data.dy[i], data.dtheta[i]]).tobytes()

    def _log(self, data: Dataset, xy: np.ndarray, index: np.ndarray) -> np.ndarray:
        """Append rows `index` of `data` to the log; their log ids."""
        if len(index):
            self._rows.append(np.column_stack([data.xp[index], data.dx[index], data.dy[index], data.dtheta[index],
                                               data.collected[index], xy[index]]))
        ids = np.arange(self._rows_n, self._rows_n + len(index))
        self._rows_n += len(index)
        return ids

    def _track_models(self, snap: Snapshot) -> None:
        models = snap.models
        if models is None:
            self.steps["model"].append(-1)
            self.steps["model_rows"].append(0)
            return
        if models is not self._models:
            self._models = models
            if self._dims is None:
                self._dims = {name: getattr(models, name).dim for name in GP_NAMES}
            vector = _params_vector(models)
            if not self._model_events or not np.array_equal(vector, self._model_events[-1]):
                self._model_events.append(vector)
        self.steps["model"].append(len(self._model_events) - 1)
        self.steps["model_rows"].append(models.n_data)

    # ------------------------------------------------------------------ writing

    def arrays(self) -> dict[str, np.ndarray]:
        """Everything `save` writes, by array name."""
        s = self.steps
        n = len(s["epoch"])
        out: dict[str, np.ndarray] = {"format": np.array(FORMAT)}
        out.update(self.snaps.arrays(self.strings))
        out.update(self.records.arrays(self.strings))
        out["variance_scale"] = np.asarray(s["variance_scale"], dtype=np.float32).reshape(n, 3)
        for name in ("pruned_rows", "epoch", "rows", "model", "model_rows"):
            out[name] = np.asarray(s[name], dtype=np.int32).reshape(n)
        faults = np.zeros((n, max(len(self.fault_kinds), 1)), dtype=np.int32)
        for i, counts in enumerate(s["faults"]):
            for k, v in counts.items():
                faults[i, k] = v
        out["faults"] = faults
        out["fault_kinds"] = np.array(list(self.fault_kinds) or [""], dtype=str)
        # the data log and index
        rows = np.concatenate(self._rows) if self._rows else np.zeros((0, 10))
        out["log"] = rows.astype(np.float64)
        out["epoch_ids"] = np.concatenate([ids for ids, _ in self._epochs]).astype(np.int32)
        out["epoch_sizes"] = np.array([len(ids) for ids, _ in self._epochs], dtype=np.int32)
        out["epoch_start"] = np.array([start for _, start in self._epochs], dtype=np.int32)
        out["input_set"] = np.array(self.input_set)
        dims = self._dims or {name: 0 for name in GP_NAMES}
        out["gp_dims"] = np.array([dims[name] for name in GP_NAMES], dtype=np.int32)
        out["model_params"] = (np.array(self._model_events, dtype=np.float64) if self._model_events
                               else np.zeros((0, 0)))
        out["strings"] = self.strings.array()
        out["config"] = np.array(json.dumps(jsonable(dataclasses.asdict(self.config))))
        return out

    def save(self, path: str | Path) -> None:
        """Write replay.npz (compressed, atomically)."""
        with atomic_write(path, "wb") as f:
            np.savez_compressed(f, **self.arrays())


# ---------------------------------------------------------------------------- reading


def config_from_json(values: dict) -> SimConfig:
    """The SimConfig of a run's recorded `config`: fields this version does not know are left out,
    and SCP parameters it no longer takes are left at their defaults (a replay runs no controller)."""
    known = {f.name for f in dataclasses.fields(SimConfig)}
    fields = {k: v for k, v in values.items() if k in known}
    scp = fields.pop("scp", None) or {}
    scp_known = {f.name for f in dataclasses.fields(SCPParams)}
    try:
        fields["scp"] = SCPParams(**{k: v for k, v in scp.items() if k in scp_known})
    except (ValueError, TypeError):
        fields["scp"] = SCPParams()
    if fields.get("dataset") is not None:
        fields["dataset"] = Path(fields["dataset"])
    return SimConfig(**fields)


class Replay:
    """A finished run read back from its folder: `frame(i)` is the snapshot after step i + 1."""

    def __init__(self, folder: Path, arrays: dict[str, np.ndarray], metrics: RunMetrics) -> None:
        self.folder = folder
        self.a = arrays
        self.metrics = metrics
        """The run's metrics.json."""
        path = folder / REPLAY_FILE
        try:
            self.config = config_from_json(json.loads(str(arrays["config"])))
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{path}: its recorded config does not load ({exc}); {_rerun(folder)}") from None
        self.strings = [str(s) for s in arrays["strings"]]
        self.n = len(arrays["snap.step"])
        """Steps recorded."""
        if self.n == 0:
            raise ValueError(f"{path}: the run recorded no step; {_rerun(folder)}")
        self.car = CarParams()
        self.scenario = self.config.make_scenario()
        start = Settings.from_config(self.config)
        for name in SETTING:  # a setting added after the file was written: the run's starting value
            arrays.setdefault(f"snap.settings.{name}", _column_of(getattr(start, name), self.n, self.strings))
        snaps, records = _tables()
        self._snapshot = snaps.reader(arrays, self.strings)
        read_record = records.reader(arrays, self.strings)
        self.records = [read_record(i) for i in range(self.n)]
        """The step records, as the simulation made them."""
        epoch_sizes = arrays["epoch_sizes"]
        self._epoch_offsets = np.concatenate([[0], np.cumsum(epoch_sizes)])
        self.dims = dict(zip(GP_NAMES, (int(d) for d in arrays["gp_dims"])))
        self.fault_kinds = [str(k) for k in arrays["fault_kinds"]]
        self._tracks: dict[str, Track] = {}
        self._data: collections.OrderedDict = collections.OrderedDict()
        self._models: collections.OrderedDict = collections.OrderedDict()
        self.tracks = tuple(dict.fromkeys(r.track for r in self.records))
        """The tracks the run drove on, in order ("free-area" for the free area)."""
        for name in self.tracks:
            if name != "free-area":
                self.track_named(name)

    # ------------------------------------------------------------------ loading

    @classmethod
    def load(cls, folder: str | Path) -> "Replay":
        """Read a run folder written by `python app.py run`; every error is one line naming the file."""
        folder = Path(folder)
        if not folder.is_dir():
            raise ValueError(f"{folder}: no such run folder; {_rerun(folder)}")
        metrics_path = folder / "metrics.json"
        if not metrics_path.exists():
            raise ValueError(f"{metrics_path}: missing, so the run did not finish; {_rerun(folder)}")
        try:
            metrics = RunMetrics.from_dict(json.loads(metrics_path.read_text()))
        except (ValueError, OSError) as exc:
            raise ValueError(f"{metrics_path}: not readable JSON ({exc}); {_rerun(folder)}") from None
        except (TypeError, AttributeError) as exc:
            raise ValueError(f"{metrics_path}: not a run's metrics ({exc}); {_rerun(folder)}") from None
        path = folder / REPLAY_FILE
        if not path.exists():
            raise ValueError(f"{path}: missing (the run was made with --no-record, or before runs recorded "
                             f"replays); {_rerun(folder)}")
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
            raise ValueError(f"{path}: not a readable replay ({type(exc).__name__}: {exc}); {_rerun(folder)}") from None
        version = int(arrays["format"]) if "format" in arrays else FORMAT
        if version not in (1, FORMAT):
            raise ValueError(f"{path}: replay format {version}, this version reads 1 and {FORMAT}; {_rerun(folder)}")
        missing = [k for k in (_V1_REQUIRED if version == 1 else _required()) if k not in arrays]
        if missing:
            raise ValueError(f"{path}: missing array(s) {', '.join(missing)}; {_rerun(folder)}")
        return cls(folder, _upgrade_v1(arrays) if version == 1 else arrays, metrics)

    def track_named(self, name: str) -> Track:
        if name not in self._tracks:
            self._tracks[name] = Track.from_name(name)  # a TrackFileError names a track file that moved
        return self._tracks[name]

    # ------------------------------------------------------------------ frames

    def data_at(self, i: int) -> tuple[Dataset, np.ndarray]:
        """(the dataset, where each row was collected) after step i + 1 (cached)."""
        a = self.a
        key = (int(a["epoch"][i]), int(a["rows"][i]))
        if key in self._data:
            self._data.move_to_end(key)
            return self._data[key]
        epoch, rows = key
        base = a["epoch_ids"][self._epoch_offsets[epoch]:self._epoch_offsets[epoch + 1]]
        ids = np.concatenate([base, np.arange(int(a["epoch_start"][epoch]), rows)]).astype(int)
        log = a["log"][ids]
        data = Dataset(log[:, :4], log[:, 4], log[:, 5], log[:, 6], log[:, 7].astype(bool), str(a["input_set"]))
        self._data[key] = (data, log[:, 8:10])
        if len(self._data) > MODEL_CACHE:
            self._data.popitem(last=False)
        return data, log[:, 8:10]

    def models_at(self, i: int) -> DynamicsModels | None:
        """The models after step i + 1: the hyperparameters of that step on its data (cached)."""
        a = self.a
        event = int(a["model"][i])
        if event < 0:
            return None
        key = (event, int(a["epoch"][i]), int(a["rows"][i]), int(a["model_rows"][i]))
        if key in self._models:
            self._models.move_to_end(key)
            return self._models[key]
        data, _ = self.data_at(i)
        rows = key[3]
        if rows < len(data):  # models kept over a failed update hold the first rows only
            data = data.subset(np.arange(rows))
        models = DynamicsModels.with_params(data, _params_from_vector(a["model_params"][event], self.dims))
        self._models[key] = models
        if len(self._models) > MODEL_CACHE:
            self._models.popitem(last=False)
        return models

    def frame(self, i: int, run: int = 0, models: bool = True) -> Snapshot:
        """The snapshot after step i + 1 (0 <= i < n); `run` is its `Snapshot.run` (a viewer changes it
        to start its trail and plots again, e.g. after going back). `models=False` leaves
        `Snapshot.models` None, for a reader that does not look at them (the scene, the status):
        conditioning them costs a Cholesky factorisation per GP on a step not cached."""
        if not 0 <= i < self.n:
            raise IndexError(f"step index {i} is outside the {self.n} recorded steps")
        a = self.a
        track = self.strings[a["snap.track"][i]] if a["snap.track"][i] >= 0 else None
        data, data_xy = self.data_at(i)
        return self._snapshot(
            i,
            geometry=None if track is None else self.track_named(track),
            faults={k: int(v) for k, v in zip(self.fault_kinds, a["faults"][i]) if k},
            data=data,
            data_xy=data_xy,
            models=self.models_at(i) if models else None,
            records=RecordTail(self.records, 0, i + 1),
            tallies=Tallies({}, {}, {}, {}, a["variance_scale"][i].astype(np.float64), int(a["pruned_rows"][i])),
            config=self.config,
            scenario=self.scenario,
            car=self.car,
            run=run,
            applied=0,
        )

    # ------------------------------------------------------------------ events

    def events(self, kind: Jump) -> np.ndarray:
        """Step indices (0-based) where a `kind` happens: a crash, a new phase (or track), a lap done."""
        a = self.a
        if kind == "crash":
            return np.flatnonzero(a["record.crashed"])
        if kind == "phase":
            key = a["snap.phase"].astype(np.int64) * 100003 + a["snap.track"]
            return np.flatnonzero(np.diff(key) != 0) + 1
        if kind == "lap":
            return np.flatnonzero(np.diff(a["snap.lap"]) > 0) + 1
        raise ValueError(f"unknown event {kind!r}; expected one of {', '.join(JUMPS)}")

    def next_event(self, i: int, kind: Jump) -> int | None:
        """The first step index after i where a `kind` happens (None if there is none)."""
        later = self.events(kind)
        later = later[later > i]
        return int(later[0]) if len(later) else None


def _required() -> list[str]:
    """The arrays of a file of this format (a live setting aside: it may be newer than the file)."""
    snaps, records = _tables()
    return [k for k in (*snaps.columns(), *records.columns(), *_HAND_WRITTEN) if not k.startswith("snap.settings.")]


def _column_of(value, n: int, strings: list[str]) -> np.ndarray:
    """A settings column holding `value` at every step, as `_columns.Table` writes it."""
    if isinstance(value, str):
        strings.append(value)
        return np.full(n, len(strings) - 1, dtype=np.int32)
    return np.full(n, np.nan if value is None else value)


# ---------------------------------------------------------------------------- format 1

_V1_STEP_FLOATS = ("time", "x", "y", "theta", "v", "a", "alpha", "s", "lateral", "scp_ms", "entropy", "model_rmse")
_V1_SETTINGS = ("gamma", "learning", "objective", "kappa", "v_ref", "horizon", "max_iterations")
_V1_REQUIRED = ("format", "time", "state", "control", "phase", "track", "record_phase", "record_track", "strings",
                "config", "max_iterations", "log", "epoch_ids", "epoch_sizes", "epoch_start", "rows", "epoch", "model",
                "model_params", "gp_dims", "has_plan", "plan_states")


def _upgrade_v1(a: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A format-1 file's arrays in this format: its steps read as format 1 laid them out (a column per
    value, the plans only on the steps that had one, names by index, None as "" or 0), written again
    through the tables."""
    strings = [str(t) for t in a["strings"]]
    n = len(a["time"])
    plan_index = np.cumsum(a["has_plan"]) - 1

    def text(key: str, i: int) -> str:
        return strings[int(a[key][i])]

    def plan(i: int) -> Plan | None:
        if not a["has_plan"][i]:
            return None
        j = int(plan_index[i])
        h = int(a["plan_horizon"][j])

        def get(name: str, rows: int = h):
            v = a[f"plan_{name}"][j][:rows].astype(np.float64)
            return None if np.all(np.isnan(v)) else v

        normal = get("normal")
        return Plan(
            inputs=get("inputs"), states=get("states", h + 1), gp_mean=get("gp_mean"), gp_std=get("gp_std"),
            entropy=a["plan_entropy"][j].astype(np.float64),
            **{k: float(a[f"plan_{k}"][j]) for k in ("info", "merit", "trust_radius", "time_gp", "time_qp", "time_other")},
            **{k: int(a[f"plan_{k}"][j]) for k in ("iterations", "accepted", "rejected")},
            status=strings[int(a["plan_status"][j])], reason=strings[int(a["plan_reason"][j])],
            reference=get("reference"), half_planes=None if normal is None else HalfPlanes(normal, get("lower"), get("upper")),
            position_cov=get("position_cov"), tightening=get("tightening"),
        )

    def settings(i: int) -> Settings:
        values = {name: a[name][i] for name in _V1_SETTINGS}
        return Settings(gamma=float(values["gamma"]), learning=bool(values["learning"]),
                        objective=strings[int(values["objective"])], kappa=float(values["kappa"]),
                        v_ref=float(values["v_ref"]), horizon=int(values["horizon"]),
                        max_iterations=int(values["max_iterations"]) or None)

    snaps, records = _tables()
    for i in range(n):
        area = a["area"][i]
        snaps.add(_V1Step(
            step=i + 1, time=float(a["time"][i]), phase=text("phase", i), track=text("track", i) or None,
            area=None if np.isnan(area).any() else tuple(area.tolist()), state=a["state"][i], control=a["control"][i],
            s=float(a["snap_s"][i]), lateral=float(a["snap_lateral"][i]), lap=int(a["lap"][i]), plan=plan(i),
            n_data=int(a["n_data"][i]), settings=settings(i), done=bool(a["done"][i]),
            crashes=tuple(map(tuple, a["crash_xy"][: int(a["crashes"][i])].tolist())), message=text("message", i),
            refit_due=None))
        records.add(StepRecord(
            step=i + 1, **{k: float(a[k][i]) for k in _V1_STEP_FLOATS}, phase=text("record_phase", i),
            track=text("record_track", i), crashed=bool(a["crashed"][i]), iterations=int(a["iterations"][i]),
            status=text("record_status", i), n_data=int(a["n_data"][i])))
    table_strings = Strings()
    out = {k: a[k] for k in _HAND_WRITTEN if k in a}
    out.update(snaps.arrays(table_strings))
    out.update(records.arrays(table_strings))
    out["strings"] = table_strings.array()
    out["format"] = np.array(FORMAT)
    return out


class _V1Step(types.SimpleNamespace):
    """The snapshot fields of one step of a format-1 file (those the snapshot's table lays out)."""

