"""Each tab's camera: following the car (the default), or showing the whole track.

A following camera keeps the tab's own orbit and zoom and moves with the car, so the car stays
in the middle of the part of the canvas the control panel leaves free. "Whole track" aims at
the box around the track and stays there.
"""

from __future__ import annotations

import time

import numpy as np
import viser

from . import _geometry as geo

PANEL_PX = 400
"""Width of viser's control panel (control_width="large"), kept clear when aiming the camera."""
FOLLOW_BOX = 4.0
"""Side (m) of the box around the car that a following camera first shows: a 0.4 m car is then
about a twelfth of the canvas's height, its horizon and ellipses readable."""
CAMERA_MODES = ("Follow the car", "Whole track")
AIM_SECONDS = 1.0
"""How long an aim is repeated: a camera report the tab sent before it applied the aim would
otherwise replace it (a following camera would then keep the old pose's zoom)."""


class Cameras:
    """Aims each tab's camera: at the car, then with it (the default), or at the box around
    `points()` (the scene's track) after a click on "Whole track".

    `follow` runs on every tick of the render thread: it aims a new tab once its camera has
    reported, and moves the following ones with the car. The initial camera (viser's, the pose a
    tab starts from and may return to while it loads) is set once, by `start`, to the car's view:
    changing it later would reset every tab's view."""

    def __init__(self, server: viser.ViserServer, points, report_error) -> None:
        self.server = server
        self.points = points
        self.report_error = report_error
        """`ViewerApp.report_error`-like: (message, client=..., count=...)."""
        self.car_xy = np.zeros(2)
        """Where the car was at the last `follow`."""
        self._whole_track: set[int] = set()
        """Ids of the tabs showing the whole track; every other tab follows the car."""
        self._aimed: dict[int, float] = {}
        """Id -> when (time.monotonic) each tab's camera was aimed last; it is aimed again every tick
        for `AIM_SECONDS`."""

    def start(self, car_xy: np.ndarray) -> None:
        """Before any tab connects: the initial camera looks at the car as a following tab does (on
        a canvas of 1280 x 800 until the tab's own size is known)."""
        self.car_xy = np.array(car_xy, dtype=float)
        position, look_at = geo.bounds_camera(self._car_box(), fov=np.radians(75.0), aspect=1.6,
                                              panel_fraction=PANEL_PX / 1280)
        self.server.initial_camera.look_at = look_at
        self.server.initial_camera.position = position

    def _car_box(self) -> np.ndarray:
        return self.car_xy + FOLLOW_BOX / 2 * np.array([[-1.0, -1.0], [1.0, 1.0]])

    def add_buttons(self, gui: viser.GuiApi) -> viser.GuiButtonGroupHandle:
        """The "Camera" buttons: a click aims the clicking tab's camera."""
        buttons = gui.add_button_group("Camera", CAMERA_MODES,
                                       hint="Follow the car (scroll to zoom, drag to orbit), or show the whole track.")

        def on_click(event: viser.GuiEvent) -> None:
            if event.client is None:
                return
            if event.target.value == CAMERA_MODES[0]:
                self._whole_track.discard(event.client.client_id)
            else:
                self._whole_track.add(event.client.client_id)
            self._aimed.pop(event.client.client_id, None)  # aimed afresh at the next `follow`

        buttons.on_click(on_click)
        return buttons

    def on_disconnect(self, client: viser.ClientHandle) -> None:
        self._whole_track.discard(client.client_id)
        self._aimed.pop(client.client_id, None)

    def aim(self, client: viser.ClientHandle) -> None:
        """Aim at the whole track or at the car, as the tab chose; AssertionError before the tab's
        camera has reported."""
        camera = client.camera
        fov, aspect, panel = _canvas(camera)
        points = self.points() if client.client_id in self._whole_track else self._car_box()
        position, look_at = geo.bounds_camera(points, fov=fov, aspect=aspect, panel_fraction=panel)
        with client.atomic():  # the tab applies both before it reports its camera again
            camera.position = position  # moves look_at along with it, so set look_at second
            camera.look_at = look_at

    def follow(self, car_xy: np.ndarray) -> None:
        """Aim new tabs (and again for `AIM_SECONDS`), and every following tab's camera at the car
        again keeping its orbit and zoom.

        The look-at point is set from the car each time, not moved by the car's step: a tab's
        camera state lags our updates by a round trip, and steps added to it would be lost."""
        self.car_xy = np.array(car_xy, dtype=float)
        now = time.monotonic()
        for client in list(self.server.get_clients().values()):
            try:
                aimed = self._aimed.get(client.client_id)
                if aimed is None or now - aimed < AIM_SECONDS:
                    self.aim(client)  # no message when the tab's camera is there already
                    self._aimed.setdefault(client.client_id, now)
                elif client.client_id not in self._whole_track:
                    self._move_with_the_car(client)
            except AssertionError:  # no camera message from this tab yet: aimed at a later tick
                pass
            except Exception as exc:
                self._aimed[client.client_id] = -np.inf  # one report, not one per tick
                self.report_error(f"aiming the camera: {exc}", client=client, count="callback_errors")

    def _move_with_the_car(self, client: viser.ClientHandle) -> None:
        camera = client.camera
        position, look_at = camera.position, camera.look_at
        offset = position - look_at
        target = followed_look_at(self.car_xy, offset, *_canvas(camera))
        if not np.allclose(target, look_at, atol=1e-3):
            with client.atomic():
                camera.position = target + offset  # look_at moves along, onto the target

    def track_changed(self) -> None:
        """A new track is drawn: the tabs showing the whole track are aimed at it."""
        for client_id in self._whole_track:
            self._aimed.pop(client_id, None)


def _canvas(camera: viser.CameraHandle) -> tuple[float, float, float]:
    """(vertical fov, width / height, the panel's share of the width) of a tab's canvas;
    AssertionError before the tab's camera has reported."""
    width, height = camera.image_width, camera.image_height
    return camera.fov, width / max(height, 1), min(0.5, PANEL_PX / max(width, 1))


def followed_look_at(car_xy: np.ndarray, offset: np.ndarray, fov: float, aspect: float,
                     panel_fraction: float) -> np.ndarray:
    """The look-at point that shows the car in the middle of the canvas left of the control panel,
    for a camera at `offset` from its look-at point (as `geo.bounds_camera` centres its box)."""
    distance = float(np.linalg.norm(offset))
    visible_width = 2.0 * distance * np.tan(fov / 2) * aspect
    right = np.array([-offset[1], offset[0], 0.0])  # the view's right, level with the ground
    norm = np.linalg.norm(right)
    right = right / norm if norm > 1e-9 else np.array([1.0, 0.0, 0.0])  # looking straight down
    return np.array([car_xy[0], car_xy[1], 0.0]) + 0.5 * panel_fraction * visible_width * right
