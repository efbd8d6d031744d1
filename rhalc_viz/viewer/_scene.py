"""The 3-D scene: handles made once, then updated in place from the latest snapshot.

Layers are frames under the scene root (`/track`, `/trail`, ...): a layer toggle sets the
frame's visibility, and every drawable of that layer is a child node. Only the trail adds
nodes while running (a new chunk every `TRAIL_CHUNK` steps, the oldest dropped after
`TRAIL_CHUNKS`), so the messages per frame stay small however long the app runs.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path

import numpy as np
import viser

from ..car import CarParams
from ..sim.records import StepRecord
from ..sim.snapshot import Snapshot
from . import _geometry as geo

CAR_GLB = Path(resources.files("rhalc_viz.assets") / "car.glb")
"""The car model written by assets/make_car.py."""

LAYERS = {
    "track": "Track",
    "trail": "Trail (by phase)",
    "car": "Car",
    "horizon": "Predicted horizon",
    "uncertainty": "GP uncertainty (2 sigma)",
    "reference": "Reference points",
    "data": "Data points",
    "crashes": "Crashes",
    "constraints": "Half-plane constraints",
}
"""Layer name -> label of its toggle."""
LAYERS_OFF = ("constraints",)
"""Layers hidden until switched on."""


def layer_toggles(gui: viser.GuiApi) -> dict:
    """One checkbox per layer (LAYERS), ticked when the layer starts visible: the live and replay panels'."""
    return {name: gui.add_checkbox(label, name not in LAYERS_OFF) for name, label in LAYERS.items()}


CAR_BOX_HEIGHT = 0.08
"""Height of the box drawn for the car when the mesh is missing (m)."""

TRAIL_CHUNK = 200
TRAIL_CHUNKS = 15
JUMP = 0.8
"""A step that moves the car further than this (m) is a teleport (crash reset, fresh start)."""

Z_TRACK, Z_DATA, Z_TRAIL, Z_PLAN = 0.002, 0.006, 0.01, 0.03
COLOUR_BORDER = (40, 40, 40)
COLOUR_CENTRE = (185, 185, 185)
COLOUR_HORIZON = (0, 120, 255)
COLOUR_SIGMA = (0, 170, 255)
COLOUR_REFERENCE = (220, 30, 30)
COLOUR_CONSTRAINT = (255, 90, 0)
COLOUR_DATA_INITIAL = (60, 190, 230)
COLOUR_DATA_COLLECTED = (240, 40, 150)
COLOUR_CRASH = (200, 0, 0)
COLOUR_CAR = (30, 110, 220)
"""The car's box when the mesh is missing."""
_NOT_DRAWN = object()
"""`SceneLayers._last_plan` before any plan of the run is drawn (a plan may be None)."""


class SceneLayers:
    """All scene nodes of the app, drawn from snapshots only; `update()` runs on the render thread only.

    A second run in the same scene (the replay's comparison) takes a `prefix` for its node names and
    a `colour` for its trail and car (a box of that colour); by default the trail is coloured by
    phase and the car is the mesh.
    """

    def __init__(self, server: viser.ViserServer, car: CarParams = CarParams(), *, prefix: str = "",
                 colour: tuple[int, int, int] | None = None) -> None:
        if prefix and not prefix.startswith("/"):
            raise ValueError(f"prefix must be a scene path like '/b', got {prefix!r}")
        self.server = server
        self.prefix = prefix
        self.colour = colour
        scene = server.scene
        # A flat, top-down scene: no shadows and no environment map, which also keeps software
        # WebGL (headless Chromium, machines without a GPU) at interactive frame rates.
        scene.configure_default_lights(enabled=True, cast_shadow=False)
        scene.configure_environment_map(hdri=None)
        if prefix:
            scene.add_frame(prefix, show_axes=False)
        self.layers = {name: scene.add_frame(f"{prefix}/{name}", show_axes=False, visible=name not in LAYERS_OFF)
                       for name in LAYERS}
        self.grid = scene.add_grid(f"{prefix}/grid", width=40.0, height=40.0, cell_size=0.5, section_size=2.0,
                                   cell_color=(225, 225, 225), section_color=(190, 190, 190),
                                   position=(0.0, 0.0, -0.002), shadow_opacity=0.0)
        self._add_track_and_car(scene, car)
        self._add_plan_and_data(scene)
        self.track_key: str | None = None
        self.track_points = np.zeros((4, 2))
        """Points whose bounding box the camera should show (track borders or free area)."""
        self.on_track_change = None
        """Called with (position, look_at) of a camera over the new track, after it is drawn."""
        self._run: int | None = None
        """`Snapshot.run` of the run drawn."""
        self._trail: list = []
        """Trail chunks (line-segment handles), oldest first; the last one may still grow."""
        self._trail_active = None
        self._trail_pts: list[np.ndarray] = []
        self._trail_cols: list[np.ndarray] = []
        self._trail_prev: StepRecord | None = None
        self._trail_seen = 0
        self._trail_count = 0
        self._row_track: list[str] = []
        """Track of each data row, from the records."""
        self._crash_track: list[str] = []
        """Track of each crash, from the records."""
        self._last_n_data = -1
        self._last_crashes = -1
        self._last_plan = _NOT_DRAWN

    def _add_track_and_car(self, scene: viser.SceneApi, car: CarParams) -> None:
        empty = np.zeros((1, 2, 3), dtype=np.float32)
        p = self.prefix
        self.border_left = scene.add_line_segments(f"{p}/track/left", empty, COLOUR_BORDER, thickness=0.03)
        self.border_right = scene.add_line_segments(f"{p}/track/right", empty, COLOUR_BORDER, thickness=0.03)
        self.centre = scene.add_line_segments(f"{p}/track/centre", empty, COLOUR_CENTRE, thickness=0.015)
        self.start_line = scene.add_line_segments(f"{p}/track/start", empty, (20, 20, 20), thickness=0.04)
        self.car_is_mesh = CAR_GLB.exists() and self.colour is None
        if self.car_is_mesh:
            self.car = scene.add_glb(f"{p}/car/body", CAR_GLB.read_bytes())
        else:  # a copy without the mesh, or a run of its own colour: a plain box of the footprint
            self.car = scene.add_box(f"{p}/car/body", color=self.colour or COLOUR_CAR,
                                     dimensions=(car.length, car.width, CAR_BOX_HEIGHT),
                                     position=(0.0, 0.0, CAR_BOX_HEIGHT / 2))

    def _add_plan_and_data(self, scene: viser.SceneApi) -> None:
        empty = np.zeros((1, 2, 3), dtype=np.float32)
        p = self.prefix
        horizon = self.colour or COLOUR_HORIZON
        self.horizon_line = scene.add_line_segments(f"{p}/horizon/line", empty, horizon, thickness=0.025,
                                                    visible=False)
        self.horizon_points = scene.add_point_cloud(f"{p}/horizon/points", np.zeros((1, 3), np.float32),
                                                    horizon, point_size=0.045, point_shape="circle",
                                                    precision="float32", visible=False)
        self.sigma = scene.add_line_segments(f"{p}/uncertainty/ellipses", empty, COLOUR_SIGMA, thickness=0.012,
                                             visible=False)
        self.reference = scene.add_point_cloud(f"{p}/reference/points", np.zeros((1, 3), np.float32),
                                               COLOUR_REFERENCE, point_size=0.05, point_shape="diamond",
                                               precision="float32", visible=False)
        self.constraints = scene.add_line_segments(f"{p}/constraints/lines", empty, COLOUR_CONSTRAINT,
                                                   thickness=0.015, visible=False)
        self.data = scene.add_point_cloud(f"{p}/data/points", np.zeros((1, 3), np.float32), COLOUR_DATA_INITIAL,
                                          point_size=0.035, point_shape="circle", precision="float32",
                                          visible=False)
        self.crashes = scene.add_point_cloud(f"{p}/crashes/points", np.zeros((1, 3), np.float32), COLOUR_CRASH,
                                             point_size=0.13, point_shape="sparkle", precision="float32",
                                             visible=False)

    # ------------------------------------------------------------------ toggles

    def set_layer_visible(self, name: str, visible: bool) -> None:
        if name not in self.layers:
            raise ValueError(f"unknown layer {name!r}; expected one of {', '.join(LAYERS)}")
        self.layers[name].visible = bool(visible)

    def node_names(self) -> list[str]:
        """Names of the scene nodes these layers hold (for tests and debugging)."""
        handles = [*self.layers.values(), self.grid, self.border_left, self.border_right, self.centre,
                   self.start_line, self.car, self.horizon_line, self.horizon_points, self.sigma, self.reference,
                   self.constraints, self.data, self.crashes, *self._trail]
        return sorted(handle.name for handle in handles)

    # ------------------------------------------------------------------ update

    def update(self, snap: Snapshot) -> None:
        """Bring every layer up to `snap` (call inside server.atomic())."""
        if snap.run != self._run:  # a reset: start the trail and the data map again
            self._run = snap.run
            self._clear_trail()
            self._trail_seen = 0
            self._last_plan = _NOT_DRAWN  # the old run's horizon goes even while the new one has no plan
            self._row_track = []
            self._crash_track = []
            self._last_n_data = -1
            self._last_crashes = -1
        key = snap.track or "free-area"
        if key != self.track_key:
            self._draw_track(snap, key)
        new = snap.records[self._trail_seen:]
        self._map_rows(new)
        self._extend_trail(new)
        self._trail_seen = len(snap.records)
        self._draw_car(snap)
        if snap.plan is not self._last_plan:
            self._draw_plan(snap)
            self._last_plan = snap.plan
        if snap.n_data != self._last_n_data:
            self._draw_data(snap)
            self._last_n_data = snap.n_data
        if len(snap.crashes) != self._last_crashes:
            self._draw_crashes(snap)
            self._last_crashes = len(snap.crashes)

    def _draw_track(self, snap: Snapshot, key: str) -> None:
        self._clear_trail()
        self._last_n_data = -1
        self._last_crashes = -1
        if snap.geometry is None:
            x0, x1, y0, y1 = snap.area
            square = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
            self.border_left.points = geo.polyline_segments(square, Z_TRACK, closed=True)
            self.border_right.visible = self.centre.visible = self.start_line.visible = False
            self.track_points = square
        else:
            track = snap.geometry
            n = int(min(max(track.length / 0.05, 200), 2000))
            left, right = track.borders(n)
            self.border_left.points = geo.polyline_segments(left, Z_TRACK, closed=True)
            self.border_right.points = geo.polyline_segments(right, Z_TRACK, closed=True)
            centre = geo.polyline_segments(track.centre_line(n), Z_TRACK, closed=True)
            self.centre.points = centre[::3]  # dashed
            self.start_line.points = np.array([[[*left[0], Z_TRACK], [*right[0], Z_TRACK]]])
            self.border_right.visible = self.centre.visible = self.start_line.visible = True
            self.track_points = np.vstack([left, right])
        centre_xy = (self.track_points.min(axis=0) + self.track_points.max(axis=0)) / 2
        self.grid.position = (float(centre_xy[0]), float(centre_xy[1]), -0.002)
        self.track_key = key  # last: a reader that sees the new key sees the new track drawn
        if self.on_track_change is not None:
            self.on_track_change(*geo.bounds_camera(self.track_points))

    # ------------------------------------------------------------------ trail

    def _clear_trail(self) -> None:
        for handle in self._trail:
            handle.remove()
        self._trail = []
        self._trail_active = None
        self._trail_pts, self._trail_cols = [], []
        self._trail_count = 0
        self._trail_prev: StepRecord | None = None

    def _extend_trail(self, new: list[StepRecord]) -> None:
        if not new:
            return
        changed = False
        for rec in new:
            prev = self._trail_prev
            self._trail_prev = rec
            if prev is None or rec.track != prev.track or rec.crashed or rec.track != self.track_key:
                continue  # (records of another track come in when a replay jumps ahead)
            if math.hypot(rec.x - prev.x, rec.y - prev.y) > JUMP:
                continue
            colour = geo.phase_colour(rec.phase) if self.colour is None else self.colour
            self._trail_pts.append(np.array([[prev.x, prev.y, Z_TRAIL], [rec.x, rec.y, Z_TRAIL]]))
            self._trail_cols.append(np.array([colour, colour], dtype=np.uint8))
            changed = True
            if len(self._trail_pts) >= TRAIL_CHUNK:
                self._flush_trail()
                self._trail_active = None  # freeze this chunk; the next segment starts a new one
                self._trail_pts, self._trail_cols = [], []
                changed = False
        if changed:
            self._flush_trail()

    def _flush_trail(self) -> None:
        points = np.stack(self._trail_pts).astype(np.float32)
        colours = np.stack(self._trail_cols)
        if self._trail_active is None:
            self._trail_count += 1
            self._trail_active = self.server.scene.add_line_segments(
                f"{self.prefix}/trail/chunk_{self._trail_count:06d}", points, colours, thickness=0.025
            )
            self._trail.append(self._trail_active)
            while len(self._trail) > TRAIL_CHUNKS:
                self._trail.pop(0).remove()
        else:
            self._trail_active.points = points
            self._trail_active.colors = colours

    # ------------------------------------------------------------------ car, plan, data

    def _draw_car(self, snap: Snapshot) -> None:
        x, y, theta, _ = (float(v) for v in snap.state)
        self.car.position = (x, y, 0.0 if self.car_is_mesh else CAR_BOX_HEIGHT / 2)
        self.car.wxyz = geo.yaw_wxyz(theta)

    def _draw_plan(self, snap: Snapshot) -> None:
        plan = snap.plan
        has_plan = plan is not None
        for handle in (self.horizon_line, self.horizon_points, self.sigma):
            handle.visible = has_plan
        if has_plan:
            xy = np.asarray(plan.states)[:, :2]
            self.horizon_line.points = geo.polyline_segments(xy, Z_PLAN).astype(np.float32)
            self.horizon_points.points = geo.lift(xy[1:], Z_PLAN).astype(np.float32)
            if plan.position_cov is not None:  # the controller's first-order propagation (track modes)
                sd = np.sqrt(np.maximum(np.diagonal(plan.position_cov, axis1=1, axis2=2), 0.0))
            else:
                sd = geo.position_std(plan.gp_std)
            self.sigma.points = geo.ellipse_segments(xy[1:], 2.0 * sd, Z_PLAN).astype(np.float32)
        ref = None if plan is None else plan.reference
        self.reference.visible = ref is not None
        if ref is not None:
            self.reference.points = geo.lift(ref, Z_PLAN).astype(np.float32)
        hp = None if plan is None else plan.half_planes
        self.constraints.visible = hp is not None
        if hp is not None:
            # Constraint k bounds the position after k+1 steps.
            positions = np.asarray(plan.states)[1:, :2]
            self.constraints.points = geo.half_plane_segments(
                positions, hp.normal, hp.lower, hp.upper, z=Z_PLAN
            ).astype(np.float32)

    def _map_rows(self, new: list[StepRecord]) -> None:
        """Note the track of each data row and each crash (the steps add them, in order)."""
        for rec in new:
            grow = rec.n_data - len(self._row_track)
            if grow > 0:  # the first record also covers rows loaded from a file (their place is NaN)
                self._row_track.extend([rec.track] * grow)
            if rec.crashed:
                self._crash_track.append(rec.track)

    def _draw_data(self, snap: Snapshot) -> None:
        """The data collected on the track on screen, where it was collected."""
        xy = snap.data_xy
        n = len(xy)
        rows = self._row_track[:n] + [self.track_key] * max(0, n - len(self._row_track))
        keep = np.isfinite(xy).all(axis=1) & (np.array(rows, dtype=object) == self.track_key)
        if not keep.any():
            self.data.visible = False
            return
        colours = np.where(snap.data.collected[keep, None], COLOUR_DATA_COLLECTED, COLOUR_DATA_INITIAL)
        self.data.points = geo.lift(xy[keep], Z_DATA).astype(np.float32)
        self.data.colors = colours.astype(np.uint8)
        self.data.visible = True

    def _draw_crashes(self, snap: Snapshot) -> None:
        n = len(snap.crashes)
        tracks = self._crash_track[:n] + [self.track_key] * max(0, n - len(self._crash_track))
        here = [c for c, t in zip(snap.crashes, tracks) if t == self.track_key]
        if not here:
            self.crashes.visible = False
            return
        self.crashes.points = geo.lift(np.array(here), Z_PLAN).astype(np.float32)
        self.crashes.visible = True
