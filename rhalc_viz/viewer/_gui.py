"""The control panel: inputs that post commands to the simulation, and read-only views of it.

Every input is made once on the server (`server.gui`), so all tabs share it and see each
other's changes. A callback only validates, clamps and `post()`s; the value reaches the
controller at the next step. The render thread calls `sync_from_sim` so inputs follow what the
simulation itself changes (a new phase's gamma, a reset), but only once every value this panel
posted has been applied (`Snapshot.applied` has reached the id `post()` returned), so a slow step
never makes a slider jump back. Everything shown comes from snapshots.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import re
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable, Protocol

import viser

from ..files import jsonable
from ..sim.config import SimConfig
from ..sim.loop import SPEED_RANGE, SPEEDS, SimLoop, speed_label
from ..sim.scenarios import SCENARIO_NAMES
from ..sim.settings import SETTING, Setting
from ..sim.snapshot import Snapshot
from ..track import Track, TrackFileError, available_tracks
from ._camera import Cameras
from ._scene import SceneLayers, layer_toggles
from ._views import LivePlots, ModelPicture, status_table, track_label


class PanelHost(Protocol):
    """What the panel needs of its app (`ViewerApp`): the server it draws on, the loop it paces, the
    scene whose layers it toggles, the snapshots it shows and the commands it posts."""

    server: viser.ViserServer
    loop: SimLoop
    scene: SceneLayers
    cameras: Cameras

    def snapshot(self) -> Snapshot: ...

    def post(self, name: str, value=None) -> int: ...

    def report_error(self, message: str, client: viser.ClientHandle | None = None,
                     count: str | None = "callback_errors") -> None: ...


USER_QUIET = 1.0
"""Seconds after a user's change during which the simulation's value is not shown in that input."""


def round_sig(x: float, digits: int = 3) -> float:
    """x rounded to `digits` significant digits (0 stays 0)."""
    if x == 0 or not math.isfinite(x):
        return x
    return round(x, digits - 1 - int(math.floor(math.log10(abs(x)))))


def save_uploaded_track(name: str, content: bytes, folder: Path) -> Path:
    """Write an uploaded track file into a new subfolder of `folder` and read it as the CLI does
    (`Track.from_file`). Its errors (a `TrackFileError`, or the ValueError the CLI prints) have the
    CLI's text, naming the file as the browser sent it, not where it lies."""
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", Path(name).name).lstrip(".") or "track"
    slot = Path(tempfile.mkdtemp(prefix="upload-", dir=folder))
    path = slot / safe
    path.write_bytes(content)
    shown = name or safe
    try:
        Track.from_file(path)
    except TrackFileError as exc:
        _discard(path)
        raise _renamed(exc, path, shown) from None
    except (ValueError, UnicodeDecodeError) as exc:  # what the CLI would print as its one line
        _discard(path)
        raise ValueError(str(exc).replace(str(path), shown)) from None
    return path


def _discard(path: Path) -> None:
    path.unlink(missing_ok=True)
    path.parent.rmdir()


def _renamed(exc: TrackFileError, path: Path, name: str) -> TrackFileError:
    """The same error, with the uploaded file's own name where it names the file."""
    return TrackFileError(exc.what.replace(str(path), name), exc.expected.replace(str(path), name),
                          file=None if exc.file is None else exc.file.replace(str(path), name),
                          line=exc.line, field=exc.field)


def _same(spec: Setting, shown, value) -> bool:
    """Whether a control showing `shown` shows `value` (numbers to rounding)."""
    if spec.kind is float:
        return math.isclose(shown, value, rel_tol=1e-9, abs_tol=1e-12)
    return shown == value


def clamp(x: float, lo: float, hi: float) -> float:
    x = float(x)
    if math.isnan(x):
        raise ValueError("not a number")
    return min(max(x, lo), hi)


class ControlPanel:
    """Builds the GUI on `app.server` and keeps it in step with the app's snapshots."""

    def __init__(self, app: PanelHost) -> None:
        self.app = app
        server = app.server
        gui = server.gui
        snap = app.snapshot()
        config = snap.config
        self._local = threading.local()
        self._pending: dict[str, int] = {}
        """Input name -> id of the command it posted last, until a snapshot says it was applied."""
        self._pending_lock = threading.Lock()
        self._tmp = tempfile.TemporaryDirectory(prefix="rhalc-viewer-")
        self.track: viser.GuiDropdownHandle | None = None
        self.tracks: dict[str, str] = {name: name for name in available_tracks()}
        """The Track box's labels -> their tracks: a built-in name, or a file (--track FILE, an upload)."""
        if config.track is not None:
            self._add_track(config.track)

        gui.configure_theme(control_width="large", show_share_button=False, brand_color=(20, 110, 200))
        gui.set_panel_label("RHALC: learn and race")
        self._add_run_inputs(gui, config)
        with gui.add_folder("Controller"):
            self._add_controller_inputs(gui, snap)
        with gui.add_folder("Status"):
            self.status = gui.add_markdown("starting ...")
        self._add_tabs(gui)
        self._status_text = ""
        self._connect()

    def _add_run_inputs(self, gui: viser.GuiApi, config: SimConfig) -> None:
        speed = speed_label(self.app.loop.speed)
        self.run_buttons = gui.add_button_group("Run", ("Play", "Pause", "Step", "Reset"))
        self.camera_buttons = self.app.cameras.add_buttons(gui)
        self.speed = gui.add_dropdown("Speed", tuple(SPEEDS) if speed in SPEEDS else (*SPEEDS, speed),
                                      initial_value=speed,
                                      hint="Simulated time per wall-clock time; max = as fast as the controller runs.")
        self.scenario = gui.add_dropdown("Scenario", SCENARIO_NAMES, initial_value=config.scenario,
                                         hint="Changing it restarts the run. race uses the data collected so far.")
        self.track = gui.add_dropdown("Track", tuple(self.tracks), initial_value=self.track_shown(config.track),
                                      hint="The track being driven (the test lap's too). Changing it restarts "
                                           "the run on it.")
        self.track_upload = gui.add_upload_button(
            "Upload a track (.csv / .toml)", icon=viser.Icon.UPLOAD, mime_type=".csv,.toml",
            hint="An F1TENTH / TUM centre-line CSV or a TOML segment list, checked as --track FILE is; "
                 "the run restarts on it.")
        self.track_note = gui.add_markdown("")

    def _add_controller_inputs(self, gui: viser.GuiApi, snap: Snapshot) -> None:
        """One control per live setting (`SETTING`), in the table's order; a setting with presets
        also gets a row of buttons (`self.presets`), and a note says when a value was clamped."""
        self.inputs: dict[str, viser.GuiInputHandle] = {}
        self.presets: dict[str, viser.GuiButtonGroupHandle] = {}
        for name, spec in SETTING.items():
            value = spec.shown(getattr(snap.settings, name))
            if spec.kind is bool:
                handle = gui.add_checkbox(spec.label, value, hint=spec.hint)
            elif spec.kind is str:
                handle = gui.add_dropdown(spec.label, spec.choices, initial_value=value, hint=spec.hint)
            elif spec.presets:
                low, top = spec.range
                handle = gui.add_number(spec.label, round_sig(value), min=low, max=top, step=0.0001, hint=spec.hint)
                self.presets[name] = gui.add_button_group(f"{spec.label} presets", [f"{x:g}" for x in spec.presets],
                                                          hint=f"Set {spec.label} to one of these values.")
            else:
                handle = gui.add_slider(spec.label, *spec.range, spec.step, value, hint=spec.hint)
            self.inputs[name] = handle
        self.setting_note = gui.add_markdown("")
        """Says when the last value typed was clamped into its range."""

    def _add_tabs(self, gui: viser.GuiApi) -> None:
        tabs = gui.add_tab_group()
        with tabs.add_tab("Plots", viser.Icon.CHART_LINE):
            self.plots = LivePlots(gui)
        with tabs.add_tab("GP model", viser.Icon.GRID_DOTS):
            self.model_picture = ModelPicture(gui)
            gui.add_markdown("Redrawn every 2 s. White: initial data; pink: collected while learning.")
        with tabs.add_tab("Layers", viser.Icon.STACK_2):
            self.layers = layer_toggles(gui)
        with tabs.add_tab("Data", viser.Icon.DOWNLOAD):
            self.download_data = gui.add_button("Download dataset (.npz)", icon=viser.Icon.DOWNLOAD)
            self.download_metrics = gui.add_button("Download metrics (.json)", icon=viser.Icon.DOWNLOAD)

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
        with self._pending_lock:  # noted before the render thread can see the command applied
            self._pending[name] = self.app.post(name, value)

    def _connect(self) -> None:
        g = self._guard
        self.run_buttons.on_click(g(self._on_run))
        self.speed.on_update(g(self._on_speed))
        self.scenario.on_update(g(self._on_restart))
        self.track.on_update(g(self._on_restart))
        self.track_upload.on_upload(g(self._on_track_upload))
        for name, handle in self.inputs.items():
            handle.on_update(g(functools.partial(self._on_setting, name)))
        for name, buttons in self.presets.items():
            buttons.on_click(g(functools.partial(self._on_preset, name)))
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
            self._restart(None)  # the same run again
        else:
            raise ValueError(f"unknown run button {choice!r}")

    def _on_speed(self, event: viser.GuiEvent) -> None:
        label = self.speed.value
        if label in SPEEDS:
            self.app.loop.speed = SPEEDS[label]
        elif label.endswith("x"):
            self.app.loop.speed = clamp(float(label[:-1]), *SPEED_RANGE)
        else:
            raise ValueError(f"unknown speed {label!r}")

    def _add_track(self, track: str) -> str:
        """List a track (a file's path) in the Track box under its file name; returns its label."""
        for label, listed in self.tracks.items():
            if listed == track:
                return label
        label, n = track_label(track), 1
        while label in self.tracks:  # another file of the same name
            n += 1
            label = f"{track_label(track)} ({n})"
        self.tracks[label] = track
        if self.track is not None:
            self.track.options = tuple(self.tracks)
        return label

    def track_shown(self, track: str | None) -> str:
        """The Track box's label of `track` (the first track's in the free area)."""
        return next(iter(self.tracks)) if track is None else self._add_track(track)

    def _on_restart(self, event: viser.GuiEvent) -> None:
        """A new scenario restarts on the run's track; a new track restarts the scenario on it."""
        snap = self.app.snapshot()
        scenario, label = self.scenario.value, self.track.value
        try:
            # Only listed names get through: a browser can send any string.
            if scenario not in SCENARIO_NAMES or label not in self.tracks:
                raise ValueError(f"scenario {scenario!r} / track {label!r} is not one of the listed choices")
            track = self.tracks[label] if event.target is self.track else snap.config.track
            config = self.config_for(scenario, track)
        except Exception:
            self._set(self.scenario, snap.config.scenario)
            self._set(self.track, self.track_shown(snap.track))
            raise
        self._restart(config)

    def _on_track_upload(self, event: viser.GuiEvent) -> None:
        """Read the uploaded track as the CLI reads --track FILE; a bad file is one line in the panel."""
        upload = self.track_upload.value
        try:
            path = save_uploaded_track(upload.name, upload.content, Path(self._tmp.name))
        except ValueError as exc:  # TrackFileError too
            self.track_note.content = f"**Not loaded:** `{exc}`"
            print(f"rhalc viewer: track upload: {exc}", file=sys.stderr)
            return
        label = self._add_track(str(path))
        self.track_note.content = f"Loaded **{label}**."
        self._set(self.track, label)
        self._restart(self.config_for(self.scenario.value, str(path)))

    def config_for(self, scenario: str, track: str | None) -> SimConfig:
        """The configuration of a restart from the panel: the current settings, a new scenario and track.

        gamma is left to the scenario (10 for online-al, 0 for online-noal); race drives with
        models fitted on the data collected so far (saved to a server-side temporary file).
        """
        snap = self.app.snapshot()
        base = snap.config
        dataset = None
        if scenario == "race":
            if snap.n_data < 3:
                raise ValueError("the race scenario needs a model: collect some data first (>= 3 points)")
            dataset = Path(self._tmp.name) / f"race-{time.monotonic_ns()}.npz"
            snap.data.save(dataset)
        kept = {name: spec.clamp(name, self.inputs[name].value) for name, spec in SETTING.items() if not spec.override}
        return dataclasses.replace(base, scenario=scenario, track=track, gamma=None, dataset=dataset, **kept)

    def _restart(self, config: SimConfig | None) -> None:
        """Post a reset to `config` (None: the same run again)."""
        self._post("reset", config)
        if self.app.loop.paused:
            self.app.loop.request_step()  # show the new run's first step

    def _on_setting(self, name: str, event: viser.GuiEvent) -> None:
        """Post the control's value, clamped as the command will clamp it (`Setting.clamp`); a
        clamped value is shown in the control and the note says so, a value that cannot be used
        puts the simulation's back."""
        spec, handle = SETTING[name], self.inputs[name]
        typed = handle.value
        try:
            value = spec.clamp(name, typed)
        except ValueError:
            self._set(handle, spec.shown(getattr(self.app.snapshot().settings, name)))
            raise
        shown = spec.shown(value)
        if shown != typed:
            self._set(handle, shown)
            low, high = spec.range
            self.setting_note.content = f"{spec.label}: {typed:g} is outside {low:g}..{high:g}; set to {shown:g}."
        else:
            self.setting_note.content = ""
        self._post(name, value)

    def _on_preset(self, name: str, event: viser.GuiEvent) -> None:
        value = SETTING[name].clamp(name, float(self.presets[name].value))
        self._set(self.inputs[name], value)
        self.setting_note.content = ""
        self._post(name, value)

    def _on_layer(self, name: str, event: viser.GuiEvent) -> None:
        self.app.scene.set_layer_visible(name, bool(self.layers[name].value))

    def _on_download_data(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        path = Path(self._tmp.name) / f"dataset-{time.monotonic_ns()}.npz"
        self.app.snapshot().data.save(path)
        try:
            event.client.send_file_download("dataset.npz", path.read_bytes(), save_immediately=True)
        finally:
            path.unlink(missing_ok=True)

    def _on_download_metrics(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        text = json.dumps(jsonable(self.app.snapshot().metrics().to_dict()), indent=2)
        event.client.send_file_download("metrics.json", text.encode(), save_immediately=True)

    # ------------------------------------------------------------------ render-thread updates

    def sync_from_sim(self, snap: Snapshot) -> None:
        """Show the simulation's values in inputs the user is not changing.

        An input is left alone while a value it posted is not applied yet, and for USER_QUIET
        seconds after its last change (a browser's change sets the value before viser runs the
        callback that posts it).
        """
        with self._pending_lock:
            for name in [n for n, posted in self._pending.items() if posted <= snap.applied]:
                del self._pending[name]
            pending = set(self._pending)
        quiet = time.time() - USER_QUIET

        def idle(name: str, *handles) -> bool:
            return name not in pending and all(h.update_timestamp < quiet for h in handles)

        for name, spec in SETTING.items():
            value = spec.shown(getattr(snap.settings, name))
            if idle(name, self.inputs[name]) and not _same(spec, self.inputs[name].value, value):
                self._set(self.inputs[name], round_sig(value, 6) if spec.presets else value)
        if idle("reset", self.scenario, self.track):
            if self.scenario.value != snap.config.scenario:
                self._set(self.scenario, snap.config.scenario)
            shown = None if snap.track is None else self.track_shown(snap.track)
            if shown is not None and self.track.value != shown:
                self._set(self.track, shown)
        label = speed_label(self.app.loop.speed)
        if label in self.speed.options and self.speed.value != label and self.speed.update_timestamp < quiet:
            self._set(self.speed, label)

    def update_status(self, snap: Snapshot, rate: float | None) -> None:
        text = status_table(snap, self.app.loop.paused, rate, compiling=self.app.compiling)
        if text != self._status_text:
            self.status.content = text
            self._status_text = text

    def update_plots(self, snap: Snapshot) -> None:
        self.plots.update(snap)

    def update_heatmap(self, snap: Snapshot) -> None:
        self.model_picture.update(snap)

    def close(self) -> None:
        self._tmp.cleanup()
