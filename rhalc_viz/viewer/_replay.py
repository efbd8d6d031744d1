"""The replay app: finished runs (`Replay`, rhalc_viz/sim/replay.py) in the live app's scene, on a time slider.

Each run's `Replay.frame(i)` is the `Snapshot` the live app showed after step i + 1, so the scene
(`SceneLayers`), the status table, the GP picture and the layer toggles are the live app's own.
One render thread draws the frame at the cursor when it moves; the slider, the buttons and the
playback (speed x real time) only move the cursor. Going back starts the trail and the data map
again (a new `Snapshot.run`). Two runs share the scene and the slider, each in a colour of its own.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from typing import Sequence

import numpy as np
import viser

from ..car import DT
from ..models.dynamics import GP_NAMES
from ..sim.loop import SPEEDS
from ..sim.replay import JUMPS, Replay
from ..sim.snapshot import Snapshot
from ._app import ServedApp, serve_until_interrupted, show_error
from ._camera import Cameras
from ._scene import SceneLayers, layer_toggles
from ._views import ModelPicture, ReplayPlots, status_table

RUN_COLOURS = ((30, 100, 230), (240, 130, 0))
"""Trail and car colour of run A and run B when two runs are compared."""
RENDER_HZ = 30.0
PLOT_PERIOD = 0.25
HEATMAP_PERIOD = 0.5
MAX_SPEED_STEPS = 60.0
"""Steps per second at the speed "max" (one per frame and then some)."""


def check_comparable(replays: Sequence[Replay]) -> None:
    """Runs compared in one scene must drive the same tracks, in the same order."""
    if len(replays) > 2:
        raise ValueError(f"replay shows one run or compares two; got {len(replays)} folders")
    if len(replays) == 2 and replays[0].tracks != replays[1].tracks:
        a, b = replays
        raise ValueError(f"{a.folder} ran on {', '.join(a.tracks)} but {b.folder} on {', '.join(b.tracks)}: "
                         "compare runs on the same tracks (e.g. the same --scenario and --track)")


def _hex(colour: tuple[int, int, int]) -> str:
    return "#" + "".join(f"{c:02x}" for c in colour)


def metrics_table(replays: Sequence[Replay]) -> str:
    """The runs' metrics.json side by side, as markdown."""
    ms = [r.metrics for r in replays]
    rows: list[tuple[str, list[str]]] = [
        ("scenario, seed", [f"{m.scenario} seed {m.seed}" for m in ms]),
        ("data points", [str(m.n_data) for m in ms]),
    ]
    for gp in GP_NAMES:
        rows.append((f"RMSE {gp}", [f"{m.model_quality[gp].rmse:.4f}" if gp in m.model_quality else "-" for m in ms]))
    rows.append(("crashes while learning", [str(m.learning_crashes) for m in ms]))
    for track in dict.fromkeys(t for m in ms for t in m.races):
        rows.append((f"race {track}", [
            "-" if r is None else f"{r.verdict}, {r.steps} steps, RMSE {r.tracking_rmse:.3f} m"
            for r in (m.races.get(track) for m in ms)]))
    for phase in dict.fromkeys(p for m in ms for p in m.scp):
        rows.append((f"SCP {phase} (median)", [f"{m.scp[phase].step_ms_median:.1f} ms" if phase in m.scp else "-"
                                               for m in ms]))
    names = [r.folder.name or str(r.folder) for r in replays]
    header = "| | " + " | ".join(names) + " |\n|:--|" + ":--|" * len(ms) + "\n"
    return header + "\n".join(f"| {k} | " + " | ".join(v) + " |" for k, v in rows)


class ReplayApp(ServedApp):
    """One finished run (or two, compared) served at http://host:port; port 0 picks a free port."""

    def __init__(self, replays: Sequence[Replay], host: str = "127.0.0.1", port: int = 8080,
                 speed: float = 1.0) -> None:
        replays = list(replays)
        if not replays:
            raise ValueError("replay needs a run folder")
        check_comparable(replays)
        self._check_port(host, port)
        self.replays = replays
        self.n = max(r.n for r in replays)
        """Steps on the slider (the longer run's)."""
        self.speed = speed
        """Simulated seconds per wall-clock second while playing (inf = MAX_SPEED_STEPS steps/s)."""
        self.cursor = 0
        """Index of the step shown (0 = after the first step)."""
        self.generation = 0
        """`Snapshot.run` of the frames drawn; a step back starts a new one (the trail is redrawn)."""
        self.playing = False
        self.server: viser.ViserServer | None = None
        self.scenes: list[SceneLayers] = []
        self.panel: ReplayPanel | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._heat_thread: threading.Thread | None = None
        self.frames = 0
        """Cursor positions drawn so far."""
        self.drawn = -1
        """The step index the scene shows (-1 before the first frame)."""
        self.car_xy = np.zeros(2)
        """Where the (first run's) car is at the step drawn, for the cameras."""
        self.draw_seconds: list[float] = []
        """Wall-clock seconds of each scene update (for the per-move timing)."""

    # ------------------------------------------------------------------ the cursor (any thread)

    def seek(self, i: int) -> int:
        """Show step index i (clamped to the run); returns the index."""
        i = int(min(max(int(i), 0), self.n - 1))
        with self._lock:
            if i < self.cursor:
                self.generation += 1
            self.cursor = i
        self._wake.set()
        return i

    def step_by(self, k: int) -> int:
        return self.seek(self.cursor + k)

    def jump(self, kind: str) -> int | None:
        """Go to the next step where `kind` (crash, phase, lap) happens in any run; None if none does."""
        if kind not in JUMPS:
            raise ValueError(f"unknown jump {kind!r}; expected one of {', '.join(JUMPS)}")
        found = [j for r in self.replays if (j := r.next_event(self.cursor, kind)) is not None]
        if not found:
            return None
        return self.seek(min(found))

    def frames_at(self, i: int, models: bool = False) -> list[Snapshot]:
        """Each run's frame at step index i (its last for a shorter run); the models only if asked:
        the scene and the status do not read them, the GP pictures do (on their own thread)."""
        return [r.frame(min(i, r.n - 1), run=self.generation, models=models) for r in self.replays]

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> "ReplayApp":
        if self.server is not None:
            raise RuntimeError("ReplayApp.start() called twice")
        self.server = self._open_server("RHALC replay", "watch the replay")
        try:
            self.scenes = build_scenes(self.server, self.replays)
            self.cameras = Cameras(self.server, lambda: self.scenes[0].track_points, self.report_error)
            self.cameras.start(self.frames_at(0)[0].state[:2])
            self.scenes[0].on_track_change = lambda position, look_at: self.cameras.track_changed()
            self.panel = ReplayPanel(self)
            self.server.on_client_disconnect(self.cameras.on_disconnect)
            self._draw(0)
            self._thread = threading.Thread(target=self._render_loop, name="rhalc-replay", daemon=True)
            self._thread.start()
            self._heat_thread = threading.Thread(target=self._heat_loop, name="rhalc-replay-gp", daemon=True)
            self._heat_thread.start()
        except BaseException:
            self.server.stop()
            raise
        return self

    def stop(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        self._wake.set()
        for thread in (self._thread, self._heat_thread):
            if thread is not None:
                thread.join(10.0)
        if self.server is not None:
            self.server.stop()

    def report_error(self, message: str, client: viser.ClientHandle | None = None, count: str | None = None) -> None:
        """Print an error and show it to `client` (or every client); a replay has no faults to count."""
        print(f"rhalc replay: {message}", file=sys.stderr)
        show_error(self.server, message, client)

    # ------------------------------------------------------------------ drawing

    def _draw(self, i: int) -> None:
        t0 = time.perf_counter()
        frames = self.frames_at(i)
        with self.server.atomic():
            for scene, frame in zip(self.scenes, frames):
                scene.update(frame)
        self.panel.show(i, frames, not self.playing)
        self.car_xy = frames[0].state[:2]
        self.drawn = i
        self.frames += 1
        self.draw_seconds.append(time.perf_counter() - t0)

    def _render_loop(self) -> None:
        period = 1.0 / RENDER_HZ
        drawn = (self.cursor, self.generation)
        was_playing = self.playing
        last = time.perf_counter()
        carry = 0.0
        next_plots = 0.0
        plots_at = -1
        while not self._stop.is_set():
            self._wake.wait(period)
            self._wake.clear()
            try:
                now = time.perf_counter()
                if self.playing:
                    rate = MAX_SPEED_STEPS if math.isinf(self.speed) else self.speed / DT
                    carry += (now - last) * rate
                    if carry >= 1.0:
                        k = int(carry)
                        carry -= k
                        if self.step_by(k) >= self.n - 1:
                            self.playing = False
                else:
                    carry = 0.0
                last = now
                state = (self.cursor, self.generation)
                if state != drawn or self.playing != was_playing:
                    self._draw(state[0])
                    drawn, was_playing = state, self.playing
                if self.drawn >= 0:
                    self.cameras.follow(self.car_xy)  # also aims a new tab while paused
                if self.drawn != plots_at and now >= next_plots:
                    next_plots = now + PLOT_PERIOD
                    plots_at = self.drawn
                    self.panel.plots.update(plots_at)
            except Exception as exc:  # a drawing bug must not take the app down
                self.report_error(f"render: {type(exc).__name__}: {exc}")
                time.sleep(0.5)

    def _heat_loop(self) -> None:
        """The GP pictures of the frames drawn, on a thread of their own: a picture takes matplotlib
        ~0.1 s, which the slider should not wait for."""
        shown = None
        while not self._stop.wait(HEATMAP_PERIOD):
            try:
                i = self.drawn
                if i < 0 or i == shown:
                    continue
                shown = i
                for picture, frame in zip(self.panel.pictures, self.frames_at(i, models=True)):
                    picture.update(frame)
            except Exception as exc:
                self.report_error(f"GP picture: {type(exc).__name__}: {exc}")


def build_scenes(server: viser.ViserServer, replays: Sequence[Replay]) -> list[SceneLayers]:
    """The scene of each run: the live app's layers; with two runs, each in its colour (B under /b)."""
    server.scene.set_up_direction("+z")
    if len(replays) == 1:
        return [SceneLayers(server, replays[0].car)]
    return [SceneLayers(server, r.car, prefix="" if k == 0 else "/b", colour=RUN_COLOURS[k])
            for k, r in enumerate(replays)]


class ReplayPanel:
    """The replay's controls (slider, play, speed, steps, jumps) and the live app's views."""

    def __init__(self, app: ReplayApp) -> None:
        self.app = app
        gui = app.server.gui
        replays = app.replays
        gui.configure_theme(control_width="large", show_share_button=False, brand_color=(20, 110, 200))
        gui.set_panel_label("RHALC: replay")
        self.names = [r.folder.name or str(r.folder) for r in replays]
        if len(replays) == 1:
            gui.add_markdown(f"Run **{self.names[0]}** ({replays[0].n} steps)")
        else:
            gui.add_markdown("  \n".join(
                f"<span style='color:{_hex(c)}'>&#9632;</span> **{'AB'[k]}**: {name} ({r.n} steps)"
                for k, (name, r, c) in enumerate(zip(self.names, replays, RUN_COLOURS))))
        with gui.add_folder("Replay"):
            self.slider = gui.add_slider("step", 1, max(app.n, 2), 1, 1, hint="Drag to any recorded step.")
            self.play_buttons = gui.add_button_group("Play", ("Play", "Pause", "Back", "Step"))
            speed = "max" if math.isinf(app.speed) else next((k for k, v in SPEEDS.items() if v == app.speed),
                                                              f"{app.speed:g}x")
            self.speed = gui.add_dropdown("Speed", tuple(SPEEDS) if speed in SPEEDS else (*SPEEDS, speed),
                                          initial_value=speed, hint="Simulated time per wall-clock time.")
            self.jumps = gui.add_button_group("Next", JUMPS)
            self.jump_note = gui.add_markdown("")
            self.camera_buttons = app.cameras.add_buttons(gui)
        with gui.add_folder("Status"):
            self.status = [gui.add_markdown("") for _ in replays]
        tabs = gui.add_tab_group()
        with tabs.add_tab("Plots", viser.Icon.CHART_LINE):
            self.plots = ReplayPlots(gui, [r.records for r in replays], self.names,
                                     [_hex(c) for c in RUN_COLOURS])
        with tabs.add_tab("GP model", viser.Icon.GRID_DOTS):
            self.pictures = []
            for name in self.names:
                if len(replays) > 1:
                    gui.add_markdown(f"**{name}**")
                self.pictures.append(ModelPicture(gui, drawn_later=True))
            gui.add_markdown("The recorded hyperparameters on the data of the step. White: initial data; "
                             "pink: collected while learning.")
        with tabs.add_tab("Layers", viser.Icon.STACK_2):
            self.layers = layer_toggles(gui)
        with tabs.add_tab("Metrics", viser.Icon.TABLE):
            self.metrics = gui.add_markdown(metrics_table(replays))
        self._texts = [""] * len(replays)
        self._connect()

    def _guard(self, fn):
        def wrapped(event: viser.GuiEvent) -> None:
            if event.client is None:
                return  # the app showing its own value (a server-side change runs the callbacks too)
            try:
                fn(event)
            except Exception as exc:
                self.app.report_error(f"{fn.__name__}: {type(exc).__name__}: {exc}", client=event.client)

        wrapped.__name__ = fn.__name__
        return wrapped

    def _connect(self) -> None:
        g = self._guard
        self.slider.on_update(g(self._on_slider))
        self.play_buttons.on_click(g(self._on_play))
        self.speed.on_update(g(self._on_speed))
        self.jumps.on_click(g(self._on_jump))
        for name, box in self.layers.items():
            box.on_update(g(lambda event, name=name: self._on_layer(name)))

    def _on_slider(self, event: viser.GuiEvent) -> None:
        self.app.seek(int(round(float(self.slider.value))) - 1)

    def _on_play(self, event: viser.GuiEvent) -> None:
        choice = event.target.value
        app = self.app
        if choice == "Play":
            if app.cursor >= app.n - 1:
                app.seek(0)
            app.playing = True
        elif choice == "Pause":
            app.playing = False
        elif choice in ("Back", "Step"):
            app.playing = False
            app.step_by(-1 if choice == "Back" else 1)
        else:
            raise ValueError(f"unknown button {choice!r}")

    def _on_speed(self, event: viser.GuiEvent) -> None:
        label = self.speed.value
        if label in SPEEDS:
            self.app.speed = SPEEDS[label]
        elif label.endswith("x"):
            self.app.speed = min(max(float(label[:-1]), 0.01), 1000.0)
        else:
            raise ValueError(f"unknown speed {label!r}")

    def _on_jump(self, event: viser.GuiEvent) -> None:
        kind = event.target.value
        if kind not in JUMPS:
            raise ValueError(f"unknown jump {kind!r}")
        self.app.playing = False
        found = self.app.jump(kind)
        self.jump_note.content = "" if found is not None else f"_no {kind} after step {self.app.cursor + 1}_"

    def _on_layer(self, name: str) -> None:
        for scene in self.app.scenes:
            scene.set_layer_visible(name, bool(self.layers[name].value))

    # ------------------------------------------------------------------ render-thread updates

    def show(self, i: int, frames: list[Snapshot], paused: bool) -> None:
        """The slider and the status tables at step index i."""
        if int(self.slider.value) != i + 1:
            self.slider.value = i + 1  # runs the callback with client None: ignored
        for k, (handle, frame) in enumerate(zip(self.status, frames)):
            text = status_table(frame, paused, None)
            if len(frames) > 1:
                text = f"**{'AB'[k]}: {self.names[k]}**\n\n" + text
            if text != self._texts[k]:
                handle.content = text
                self._texts[k] = text


def serve_replay(replays: Sequence[Replay], host: str = "127.0.0.1", port: int = 8080, speed: float = 1.0) -> None:
    """Serve the replay until Ctrl-C."""
    t0 = time.perf_counter()
    app = ReplayApp(replays, host=host, port=port, speed=speed).start()
    print(f"RHALC replay of {', '.join(str(r.folder) for r in replays)} at {app.url} "
          f"(ready in {time.perf_counter() - t0:.1f} s; Ctrl-C to stop)", flush=True)
    serve_until_interrupted(app)
