"""Each tab's camera: following the car (the default), or showing the whole track.

A following camera keeps the tab's own orbit and zoom and moves with the car, so the car stays
in the middle of the part of the canvas the control panel leaves free. "Whole track" aims at
the box around the track and stays there.
"""

from __future__ import annotations

import threading

import numpy as np
import viser

from . import _geometry as geo

PANEL_PX = 400
"""Width of viser's control panel (control_width="large"), kept clear when aiming the camera."""
FOLLOW_BOX = 4.0
"""Side (m) of the box around the car that a following camera first shows: a 0.4 m car is then
about a twelfth of the canvas's height, its horizon and ellipses readable."""
CAMERA_MODES = ("Follow the car", "Whole track")


class Cameras:
    """Aims each tab's camera: at the car when it connects and then with it (FOLLOW), or at the box
    around `points()` (the scene's track) after a click on "Whole track"."""

    def __init__(self, server: viser.ViserServer, points, report_error) -> None:
        self.server = server
        self.points = points
        self.report_error = report_error
        """`ViewerApp.report_error`-like: (message, client=..., count=...)."""
        self.car_xy = np.zeros(2)
        """Where the car was at the last `follow`."""
        self._whole_track: set[int] = set()
        """Ids of the tabs showing the whole track; every other tab follows the car."""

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
            self._guarded(self.aim, event.client)

        buttons.on_click(on_click)
        return buttons

    def on_connect(self, client: viser.ClientHandle) -> None:
        """Aim a new tab's camera once its canvas size is known."""
        aimed = threading.Event()

        def first_camera_message(camera) -> None:
            if not aimed.is_set():
                aimed.set()
                self._guarded(self.aim, client)

        client.camera.on_update(first_camera_message)

    def on_disconnect(self, client: viser.ClientHandle) -> None:
        self._whole_track.discard(client.client_id)

    def _guarded(self, aim, client: viser.ClientHandle) -> None:
        try:
            aim(client)
        except Exception as exc:
            self.report_error(f"aiming the camera: {exc}", client=client, count="callback_errors")

    def aim(self, client: viser.ClientHandle) -> None:
        """Aim at the whole track or at the car, as the tab chose."""
        if client.client_id in self._whole_track:
            points = self.points()
        else:
            points = self.car_xy + FOLLOW_BOX / 2 * np.array([[-1.0, -1.0], [1.0, 1.0]])
        camera = client.camera
        try:
            width, height, fov = camera.image_width, camera.image_height, camera.fov
        except AssertionError:  # no camera message from this client yet
            width, height, fov = 1400, 900, np.radians(75.0)
        position, look_at = geo.bounds_camera(points, fov=fov, aspect=width / max(height, 1),
                                              panel_fraction=min(0.5, PANEL_PX / max(width, 1)))
        camera.position = position  # moves look_at along with it, so set look_at second
        camera.look_at = look_at

    def follow(self, car_xy: np.ndarray) -> None:
        """Move every following tab's camera by the car's move since the last call (keeping its orbit
        and zoom); call from the render thread."""
        shift = np.zeros(3)
        shift[:2] = np.asarray(car_xy, dtype=float) - self.car_xy
        self.car_xy = np.array(car_xy, dtype=float)
        if not np.any(shift):
            return
        for client in list(self.server.get_clients().values()):
            if client.client_id not in self._whole_track:
                try:
                    client.camera.position = client.camera.position + shift  # look_at moves along
                except AssertionError:  # no camera message from this client yet: `on_connect` aims it
                    pass

    def aim_all(self, position: np.ndarray, look_at: np.ndarray) -> None:
        """Point the initial camera at a newly drawn track, and every connected tab's as it chose."""
        cam = self.server.initial_camera
        cam.look_at = look_at
        cam.position = position
        for client in list(self.server.get_clients().values()):
            self._guarded(self.aim, client)
