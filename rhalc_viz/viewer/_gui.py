"""The control panel: inputs that post commands to the simulation, and read-only views of it.

Every input is made once on the server (`server.gui`), so all tabs share it and see each
other's changes. A callback only validates, clamps and `post()`s; the value reaches the
controller at the next step. The render thread calls `sync_from_sim` so inputs follow what the
simulation itself changes (a new phase's gamma, a reset), but only once every value this panel
posted has been applied, so a slow step never makes a slider jump back.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import json
import math
import tempfile
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np
import viser

from ..car import CarParams
from ..sim.scenarios import SCENARIO_NAMES
from ..sim.config import GAMMA_RANGE, HORIZON_RANGE, KAPPA_RANGE, V_REF_RANGE, SimConfig
from ..sim.simulation import Snapshot, StepRecord
from ..track.geometry import available_tracks
from . import _heatmap
from ..sim.loop import SPEEDS, speed_label
from ._scene import LAYERS, LAYERS_OFF

if TYPE_CHECKING:
    from ._app import ViewerApp

GAMMA_MAX = GAMMA_RANGE[1]
"""Upper end of the gamma input (the paper uses 0 and 10)."""
_GAMMA_DECADES = 4.0
OBJECTIVES = ("logdet", "marginal", "variance", "none")
PLOT_POINTS = 500
"""Points kept per live plot."""
USER_QUIET = 1.0
"""Seconds after a user's change during which the simulation's value is not shown in that input."""


def gamma_from_scale(u: float) -> float:
    """gamma = G (10^u - 1) / (10^D - 1) for the slider position u in [0, D]: steps near 0 are fine.

    G = 100 and D = 4 decades: u = 1, 2, 3, 4 give gamma ~ 0.09, 0.99, 10, 100.
    """
    u = min(max(float(u), 0.0), _GAMMA_DECADES)
    return GAMMA_MAX * (10.0**u - 1.0) / (10.0**_GAMMA_DECADES - 1.0)


def scale_from_gamma(gamma: float) -> float:
    """The inverse of `gamma_from_scale`."""
    g = min(max(float(gamma), 0.0), GAMMA_MAX)
    return math.log10(1.0 + g * (10.0**_GAMMA_DECADES - 1.0) / GAMMA_MAX)


def round_sig(x: float, digits: int = 3) -> float:
    """x rounded to `digits` significant digits (0 stays 0)."""
    if x == 0 or not math.isfinite(x):
        return x
    return round(x, digits - 1 - int(math.floor(math.log10(abs(x)))))


def clamp(x: float, lo: float, hi: float) -> float:
    x = float(x)
    if math.isnan(x):
        raise ValueError("not a number")
    return min(max(x, lo), hi)


def _json_safe(obj: Any) -> Any:
    """NaN and inf -> None, numpy scalars -> Python numbers, so json.dumps writes strict JSON."""
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


@dataclasses.dataclass
class _Pending:
    """A value this panel posted: the records list and the step it was posted at."""

    records: object
    step: int

    def applied(self, records: object, step: int) -> bool:
        # Posted at snapshot step k, applied at the start of step k + 1 or k + 2 (if a step was
        # already under way); after a reset, by step 2 of the new run at the latest.
        return step >= self.step + 2 if records is self.records else step >= 3


class _Series:
    """The last PLOT_POINTS (x, y) points of one live plot."""

    def __init__(self) -> None:
        self.x: collections.deque = collections.deque(maxlen=PLOT_POINTS)
        self.y: collections.deque = collections.deque(maxlen=PLOT_POINTS)

    def add(self, x: float, y: float) -> None:
        if math.isfinite(y):
            self.x.append(x)
            self.y.append(y)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.x:
            return np.zeros(1), np.full(1, np.nan)
        return np.array(self.x, dtype=float), np.array(self.y, dtype=float)


PLOTS = {
    "scp_ms": ("SCP time per step (ms)", "#1f77b4"),
    "lateral": ("tracking error |lateral| (m)", "#d62728"),
    "entropy": ("entropy sum of log det terms", "#9467bd"),
    "model_rmse": ("model RMSE (mean of the 3 GPs)", "#2ca02c"),
}


class ControlPanel:
    """Builds the GUI on `app.server` and keeps it in step with `app.sim`."""

    def __init__(self, app: "ViewerApp") -> None:
        self.app = app
        server = app.server
        gui = server.gui
        sim = app.sim
        snap = sim.snapshot()
        self._local = threading.local()
        self._pending: dict[str, _Pending] = {}
        self._pending_lock = threading.Lock()
        self._tmp = tempfile.TemporaryDirectory(prefix="rhalc-viewer-")
        tracks = list(available_tracks())
        if sim.config.track is not None and sim.config.track not in tracks:
            tracks.append(sim.config.track)  # a track file given on the command line
        self.track_options = tuple(tracks)

        gui.configure_theme(control_width="large", show_share_button=False, brand_color=(20, 110, 200))
        gui.set_panel_label("RHALC: learn and race")
        self.run_buttons = gui.add_button_group("Run", ("Play", "Pause", "Step", "Reset"))
        self.speed = gui.add_dropdown("Speed", tuple(SPEEDS) if speed_label(app.loop.speed) in SPEEDS
                                      else (*SPEEDS, speed_label(app.loop.speed)),
                                      initial_value=speed_label(app.loop.speed),
                                      hint="Simulated time per wall-clock time; max = as fast as the controller runs.")
        self.scenario = gui.add_dropdown("Scenario", SCENARIO_NAMES, initial_value=sim.config.scenario,
                                         hint="Changing it restarts the run. race uses the data collected so far.")
        self.track = gui.add_dropdown("Track", self.track_options,
                                      initial_value=sim.config.track or self.track_options[0],
                                      hint="Changing it restarts the run.")
        with gui.add_folder("Controller"):
            self.gamma = gui.add_number("gamma", round_sig(snap.gamma), min=0.0, max=GAMMA_MAX, step=0.0001,
                                        hint="Information weight (0 = tracking only). Applies at the next step.")
            self.gamma_scale = gui.add_slider(
                "gamma (log)", 0.0, _GAMMA_DECADES, 0.01, scale_from_gamma(snap.gamma),
                marks=tuple((scale_from_gamma(g), f"{g:g}") for g in (0, 0.1, 1, 10, 100)),
                hint="Logarithmic gamma scale: fine steps near 0.",
            )
            self.learning = gui.add_checkbox("learning", snap.learning,
                                             hint="Add each step's observation to the GP data.")
            self.objective = gui.add_dropdown("objective", OBJECTIVES, initial_value=snap.objective,
                                              hint="Information term of the controller.")
            self.kappa = gui.add_slider(
                "kappa", *KAPPA_RANGE, 0.05, float(snap.kappa),
                hint="Uncertainty-aware track margins: the borders move inwards by kappa times the predicted "
                     "position std along the track normal (0 = the paper's formulation).",
            )
            self.v_ref = gui.add_slider("v_ref (m/s)", *V_REF_RANGE, 0.05, float(snap.v_ref))
            self.horizon = gui.add_slider("horizon H", HORIZON_RANGE[0], HORIZON_RANGE[1], 1,
                                          int(min(max(snap.horizon, HORIZON_RANGE[0]), HORIZON_RANGE[1])))
        with gui.add_folder("Status"):
            self.status = gui.add_markdown("starting ...")
        tabs = gui.add_tab_group()
        with tabs.add_tab("Plots", viser.Icon.CHART_LINE):
            self.plots = {}
            for key, (title, colour) in PLOTS.items():
                self.plots[key] = gui.add_uplot(
                    data=(np.zeros(1), np.full(1, np.nan)),
                    series=({"label": "t (s)"}, {"label": title.split(" (")[0], "stroke": colour, "width": 1.5}),
                    title=title,
                    scales={"x": {"time": False, "auto": True}, "y": {"auto": True}},
                    legend={"show": False},
                    height=130,
                )
        with tabs.add_tab("GP model", viser.Icon.GRID_DOTS):
            self.heatmap = gui.add_image(_heatmap.render(None, np.zeros((0, 2)), np.zeros(0, bool)),
                                         label="std of dtheta over (v, alpha)", format="png")
            gui.add_markdown("Redrawn every 2 s. White: initial data; pink: collected while learning.")
        with tabs.add_tab("Layers", viser.Icon.STACK_2):
            self.layers = {name: gui.add_checkbox(label, name not in LAYERS_OFF) for name, label in LAYERS.items()}
        with tabs.add_tab("Data", viser.Icon.DOWNLOAD):
            self.download_data = gui.add_button("Download dataset (.npz)", icon=viser.Icon.DOWNLOAD)
            self.download_metrics = gui.add_button("Download metrics (.json)", icon=viser.Icon.DOWNLOAD)

        self._series = {key: _Series() for key in PLOTS}
        self._plot_records: object = None
        self._plot_seen = 0
        self._heat_key: tuple | None = None
        self._status_text = ""
        self._connect()

    # ------------------------------------------------------------------ callbacks

    def _guard(self, fn: Callable[[viser.GuiEvent], None]) -> Callable[[viser.GuiEvent], None]:
        """Run fn; an exception is counted, printed and shown, never raised into viser."""

        @functools.wraps(fn)
        def wrapped(event: viser.GuiEvent) -> None:
            if getattr(self._local, "syncing", False):
                return  # the panel is showing the simulation's value, not a user change
            try:
                fn(event)
            except Exception as exc:
                self.app.report_error(f"{fn.__name__}: {type(exc).__name__}: {exc}",
                                      client=event.client, count="callback_errors")

        return wrapped

    def _set(self, handle, value) -> None:
        """Show a value without treating it as user input."""
        self._local.syncing = True
        try:
            handle.value = value
        finally:
            self._local.syncing = False

    def _post(self, name: str, value) -> None:
        sim = self.app.sim
        with self._pending_lock:
            self._pending[name] = _Pending(sim.records, sim.snapshot().step)
        sim.post(name, value)

    def _connect(self) -> None:
        g = self._guard
        self.run_buttons.on_click(g(self._on_run))
        self.speed.on_update(g(self._on_speed))
        self.scenario.on_update(g(self._on_restart))
        self.track.on_update(g(self._on_restart))
        self.gamma.on_update(g(self._on_gamma))
        self.gamma_scale.on_update(g(self._on_gamma_scale))
        self.learning.on_update(g(self._on_learning))
        self.objective.on_update(g(self._on_objective))
        self.kappa.on_update(g(self._on_kappa))
        self.v_ref.on_update(g(self._on_v_ref))
        self.horizon.on_update(g(self._on_horizon))
        for name, box in self.layers.items():
            box.on_update(g(functools.partial(self._on_layer, name)))
        self.download_data.on_click(g(self._on_download_data))
        self.download_metrics.on_click(g(self._on_download_metrics))

    def _on_run(self, event: viser.GuiEvent) -> None:
        choice = event.target.value
        loop = self.app.loop
        if choice == "Play":
            loop.play()
        elif choice == "Pause":
            loop.pause()
        elif choice == "Step":
            loop.pause()
            loop.request_step()
        elif choice == "Reset":
            self._restart(self.app.sim.config)
        else:
            raise ValueError(f"unknown run button {choice!r}")

    def _on_speed(self, event: viser.GuiEvent) -> None:
        label = self.speed.value
        if label in SPEEDS:
            self.app.loop.speed = SPEEDS[label]
        elif label.endswith("x"):
            self.app.loop.speed = clamp(float(label[:-1]), 0.01, 1000.0)
        else:
            raise ValueError(f"unknown speed {label!r}")

    def _on_restart(self, event: viser.GuiEvent) -> None:
        scenario, track = self.scenario.value, self.track.value
        try:
            # Only listed names get through: a browser can send any string.
            if scenario not in SCENARIO_NAMES or track not in self.track_options:
                raise ValueError(f"scenario {scenario!r} / track {track!r} is not one of the listed choices")
            config = self.config_for(scenario, track)
        except Exception:
            self._set(self.scenario, self.app.sim.config.scenario)
            self._set(self.track, self.app.sim.config.track or self.track_options[0])
            raise
        self._restart(config)

    def config_for(self, scenario: str, track: str) -> SimConfig:
        """The configuration of a restart from the panel: the current settings, a new scenario and track.

        gamma is left to the scenario (10 for online-al, 0 for online-noal); race drives with
        models fitted on the data collected so far (saved to a server-side temporary file).
        """
        sim = self.app.sim
        base = sim.config
        dataset = None
        if scenario == "race":
            if len(sim.data) < 3:
                raise ValueError("the race scenario needs a model: collect some data first (>= 3 points)")
            dataset = Path(self._tmp.name) / f"race-{time.monotonic_ns()}.npz"
            sim.data.save(dataset)
        return dataclasses.replace(
            base, scenario=scenario, track=track, gamma=None, dataset=dataset,
            objective=self.objective.value if self.objective.value in OBJECTIVES else base.objective,
            v_ref=float(clamp(self.v_ref.value, *V_REF_RANGE)),
            kappa=float(clamp(self.kappa.value, *KAPPA_RANGE)),
            horizon=int(clamp(self.horizon.value, *HORIZON_RANGE)),
        )

    def _restart(self, config: SimConfig) -> None:
        with self._pending_lock:
            self._pending.clear()
        self._post("reset", config)
        if self.app.loop.paused:
            self.app.loop.request_step()  # show the new run's first step

    def _on_gamma(self, event: viser.GuiEvent) -> None:
        raw = float(self.gamma.value)
        gamma = clamp(raw, *GAMMA_RANGE)
        if gamma != raw:
            self._set(self.gamma, gamma)
        self._set(self.gamma_scale, scale_from_gamma(gamma))
        self._post("gamma", gamma)

    def _on_gamma_scale(self, event: viser.GuiEvent) -> None:
        gamma = round_sig(gamma_from_scale(clamp(self.gamma_scale.value, 0.0, _GAMMA_DECADES)))
        self._set(self.gamma, gamma)
        self._post("gamma", gamma)

    def _on_learning(self, event: viser.GuiEvent) -> None:
        self._post("learning", bool(self.learning.value))

    def _on_objective(self, event: viser.GuiEvent) -> None:
        value = self.objective.value
        if value not in OBJECTIVES:
            self._set(self.objective, self.app.sim.snapshot().objective)
            raise ValueError(f"objective {value!r} is not one of {', '.join(OBJECTIVES)}")
        self._post("objective", value)

    def _on_kappa(self, event: viser.GuiEvent) -> None:
        kappa = clamp(self.kappa.value, *KAPPA_RANGE)
        if kappa != self.kappa.value:
            self._set(self.kappa, kappa)
        self._post("kappa", kappa)

    def _on_v_ref(self, event: viser.GuiEvent) -> None:
        v = clamp(self.v_ref.value, *V_REF_RANGE)
        if v != self.v_ref.value:
            self._set(self.v_ref, v)
        self._post("v_ref", v)

    def _on_horizon(self, event: viser.GuiEvent) -> None:
        h = int(round(clamp(self.horizon.value, *HORIZON_RANGE)))
        if h != self.horizon.value:
            self._set(self.horizon, h)
        self._post("horizon", h)

    def _on_layer(self, name: str, event: viser.GuiEvent) -> None:
        self.app.scene.set_layer_visible(name, bool(self.layers[name].value))

    def _on_download_data(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        path = Path(self._tmp.name) / f"dataset-{time.monotonic_ns()}.npz"
        self.app.sim.data.save(path)
        try:
            event.client.send_file_download("dataset.npz", path.read_bytes(), save_immediately=True)
        finally:
            path.unlink(missing_ok=True)

    def _on_download_metrics(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        for attempt in range(3):  # the loop thread may add a phase while we read
            try:
                metrics = self.app.sim.metrics()
                break
            except RuntimeError:
                if attempt == 2:
                    raise
        text = json.dumps(_json_safe(metrics), indent=2)
        event.client.send_file_download("metrics.json", text.encode(), save_immediately=True)

    # ------------------------------------------------------------------ render-thread updates

    def sync_from_sim(self, snap: Snapshot) -> None:
        """Show the simulation's values in inputs the user is not changing.

        An input is left alone while a value it posted is not applied yet, and for USER_QUIET
        seconds after its last change (a browser's change sets the value before viser runs the
        callback that posts it).
        """
        records = self.app.sim.records
        with self._pending_lock:
            for name in [n for n, p in self._pending.items() if p.applied(records, snap.step)]:
                del self._pending[name]
            pending = set(self._pending)
        quiet = time.time() - USER_QUIET

        def idle(name: str, *handles) -> bool:
            return name not in pending and all(h.update_timestamp < quiet for h in handles)

        if idle("gamma", self.gamma, self.gamma_scale) and not math.isclose(
                self.gamma.value, snap.gamma, rel_tol=1e-9, abs_tol=1e-12):
            self._set(self.gamma, round_sig(snap.gamma, 6))
            self._set(self.gamma_scale, scale_from_gamma(snap.gamma))
        if idle("learning", self.learning) and self.learning.value != snap.learning:
            self._set(self.learning, snap.learning)
        if idle("objective", self.objective) and self.objective.value != snap.objective:
            self._set(self.objective, snap.objective)
        if idle("kappa", self.kappa) and not math.isclose(self.kappa.value, snap.kappa):
            self._set(self.kappa, float(snap.kappa))
        if idle("v_ref", self.v_ref) and not math.isclose(self.v_ref.value, snap.v_ref):
            self._set(self.v_ref, float(snap.v_ref))
        if idle("horizon", self.horizon) and self.horizon.value != snap.horizon:
            self._set(self.horizon, int(min(max(snap.horizon, HORIZON_RANGE[0]), HORIZON_RANGE[1])))
        config = self.app.sim.config
        if idle("reset", self.scenario, self.track):
            if self.scenario.value != config.scenario:
                self._set(self.scenario, config.scenario)
            track = config.track or self.track_options[0]
            if track in self.track_options and self.track.value != track:
                self._set(self.track, track)
        label = speed_label(self.app.loop.speed)
        if label in self.speed.options and self.speed.value != label and self.speed.update_timestamp < quiet:
            self._set(self.speed, label)

    def update_status(self, snap: Snapshot, rate: float | None) -> None:
        plan = snap.plan
        where = snap.track or "free area"
        rows = [
            ("step", f"{snap.step} (t = {snap.time:.1f} s)" + ("  **paused**" if self.app.loop.paused else "")),
            ("phase", f"{snap.phase} on {where}, lap {snap.lap}" + ("  (done)" if snap.done else "")),
            ("gamma / learning", f"{snap.gamma:g} / {'on' if snap.learning else 'off'} ({snap.objective})"),
            ("kappa", f"{snap.kappa:g}" + ("" if plan is None or plan.tightening is None or not np.any(plan.tightening)
                                           else f" (borders in by up to {np.max(plan.tightening) * 100:.0f} cm)")),
            ("N data", f"{snap.n_data} ({int(np.sum(snap.data_collected))} collected)"),
        ]
        if plan is not None:
            e = plan.entropy
            rows.append(("last SCP", f"{plan.time_total * 1e3:.0f} ms, {plan.iterations} it, {plan.status}"))
            rows.append(("entropy x / y / theta", f"{e[0]:.1f} / {e[1]:.1f} / {e[2]:.1f}"))
        else:
            rows.append(("last SCP", "(pilot or random inputs)"))
        rows.append(("crashes", str(len(snap.crashes))))
        faults = ", ".join(f"{k} {v}" for k, v in snap.faults.items() if v) or "none"
        rows.append(("faults", faults))
        if rate is not None:
            rows.append(("speed", f"{rate:.1f} steps/s = {rate * 0.2:.1f}x real time"))
        text = "| | |\n|:--|:--|\n" + "\n".join(f"| {k} | {v} |" for k, v in rows)
        if snap.message:
            text += f"\n\n_{snap.message}_"
        if text != self._status_text:
            self.status.content = text
            self._status_text = text

    def update_plots(self) -> None:
        records = self.app.sim.records
        if records is not self._plot_records:
            self._plot_records = records
            self._plot_seen = 0
            for s in self._series.values():
                s.x.clear()
                s.y.clear()
        n = len(records)
        # After a long gap only the tail matters: model_rmse comes every quality_every steps, so
        # 20 x PLOT_POINTS records hold enough of it.
        new: list[StepRecord] = records[max(self._plot_seen, n - 20 * PLOT_POINTS):n]
        if not new and self._plot_seen:
            return
        for rec in new:
            self._series["scp_ms"].add(rec.time, rec.scp_ms)
            if rec.track != "free-area":
                self._series["lateral"].add(rec.time, abs(rec.lateral))
            self._series["entropy"].add(rec.time, rec.entropy)
            self._series["model_rmse"].add(rec.time, rec.model_rmse)
        self._plot_seen = n
        for key, handle in self.plots.items():
            handle.data = self._series[key].arrays()

    def update_heatmap(self, snap: Snapshot) -> None:
        models = self.app.sim.models
        key = (id(models), snap.n_data)
        if key == self._heat_key:
            return
        self._heat_key = key
        gp = None if models is None else models.gp_theta
        self.heatmap.image = _heatmap.render(gp, snap.data_xa, snap.data_collected)

    def close(self) -> None:
        self._tmp.cleanup()
