"""The GUI's model picture: GP_theta's predictive std over (v, alpha), with the data on it."""

from __future__ import annotations

import numpy as np

from ..car import CarParams

V_RANGE = (CarParams().v_min, CarParams().v_max)
"""Speed axis (m/s): the car's speed range."""
ALPHA_RANGE = (CarParams().steer_min, CarParams().steer_max)
"""Steering axis (rad): the car's steering range."""


def std_grid(gp, n: int = 48) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(v (n,), alpha (n,), std (n, n) indexed [alpha, v]) of the latent predictive std of `gp`."""
    v, alpha = std_grid_axes(n)
    V, A = np.meshgrid(v, alpha)
    var = gp.var(np.column_stack([V.ravel(), A.ravel()]))
    return v, alpha, np.sqrt(np.maximum(var, 0.0)).reshape(n, n)


class Picture:
    """An (H, W, 3) uint8 picture of std(dtheta) over (v, alpha) with the training inputs on it.

    The figure is built once and redrawn with each model's numbers (`draw`), by blitting: the axes,
    ticks, labels and title are drawn once into a background, and each picture restores it and draws
    only the artists that change (`animated`: the std image, the data, the frame over them, the legend
    and the colour bar, whose ticks follow the image's range). A full redraw of the figure was 66 ms,
    two thirds of it the tick labels' text, on the render thread under the GIL that the simulation
    thread then waits for. Drawn with matplotlib's Agg canvas directly (no pyplot), so it is safe off
    the main thread.
    """

    def __init__(self, width_px: int = 420, height_px: int = 300) -> None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        dpi = 100
        self.fig = Figure(figsize=(width_px / dpi, height_px / dpi), dpi=dpi)
        self.canvas = FigureCanvasAgg(self.fig)
        ax = self.fig.add_axes((0.14, 0.16, 0.66, 0.74))
        self.cax = self.fig.add_axes((0.83, 0.16, 0.035, 0.74))
        v, alpha = std_grid_axes()
        dv, da = v[1] - v[0], np.degrees(alpha[1] - alpha[0])
        # cells centred on the grid's points, as pcolormesh's shading="auto" draws them
        extent = (v[0] - dv / 2, v[-1] + dv / 2, np.degrees(alpha[0]) - da / 2, np.degrees(alpha[-1]) + da / 2)
        self.mesh = ax.imshow(np.zeros((len(alpha), len(v))), origin="lower", extent=extent, aspect="auto",
                              interpolation="nearest", cmap="viridis")
        self.fig.colorbar(self.mesh, cax=self.cax).ax.tick_params(labelsize=7)
        self.initial = ax.scatter([], [], s=7, c="white", edgecolors="black", linewidths=0.4, label="initial")
        self.collected = ax.scatter([], [], s=9, c="#ff4fa0", edgecolors="black", linewidths=0.4, label="collected")
        self.legend = ax.legend(loc="upper right", fontsize=6, framealpha=0.7)
        ax.set_xlim(*V_RANGE)
        ax.set_ylim(np.degrees(ALPHA_RANGE[0]), np.degrees(ALPHA_RANGE[1]))
        ax.set_xlabel("v (m/s)", fontsize=8)
        ax.set_ylabel("steering alpha (deg)", fontsize=8)
        ax.tick_params(labelsize=7)
        self.ax = ax
        self.animated = (self.mesh, self.initial, self.collected, *ax.spines.values(), self.legend, self.cax)
        """What each picture draws over the background, in the order a full draw of the figure puts them."""
        for artist in self.animated:
            artist.set_animated(True)
        self._background = None
        self._background_key = None

    def draw(self, gp, data_xa: np.ndarray, collected: np.ndarray) -> np.ndarray:
        """The picture of `gp` (None: no model yet) with the training inputs `data_xa` (N, 2)."""
        if gp is not None:
            std = std_grid(gp)[2]
            self.mesh.set_data(std)
            self.mesh.set_clim(std.min(), std.max())
        xa = np.asarray(data_xa, dtype=float).reshape(-1, 2)
        col = np.asarray(collected, dtype=bool).reshape(-1)
        self.initial.set_offsets(np.column_stack([xa[~col, 0], np.degrees(xa[~col, 1])]))
        self.collected.set_offsets(np.column_stack([xa[col, 0], np.degrees(xa[col, 1])]))
        for artist, visible in ((self.mesh, gp is not None), (self.cax, gp is not None), (self.legend, len(xa) > 0)):
            artist.set_visible(visible)
        if self._background_key != (gp is not None):  # the title: a new background
            self._background_key = gp is not None
            self.ax.set_title("GP_theta predictive std (rad)" if gp is not None else "GP_theta: no model yet",
                              fontsize=9)
            self.canvas.draw()  # everything but `animated`
            self._background = self.canvas.copy_from_bbox(self.fig.bbox)
        self.canvas.restore_region(self._background)
        for artist in self.animated:
            if artist.get_visible():
                self.fig.draw_artist(artist)
        return np.asarray(self.canvas.buffer_rgba())[:, :, :3].copy()


def std_grid_axes(n: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """The (v, alpha) axes of `std_grid`."""
    return np.linspace(*V_RANGE, n), np.linspace(*ALPHA_RANGE, n)
