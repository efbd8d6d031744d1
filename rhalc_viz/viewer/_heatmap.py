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
    v = np.linspace(*V_RANGE, n)
    alpha = np.linspace(*ALPHA_RANGE, n)
    V, A = np.meshgrid(v, alpha)
    var = gp.var(np.column_stack([V.ravel(), A.ravel()]))
    return v, alpha, np.sqrt(np.maximum(var, 0.0)).reshape(n, n)


def render(gp, data_xa: np.ndarray, collected: np.ndarray, width_px: int = 420,
           height_px: int = 300) -> np.ndarray:
    """An (H, W, 3) uint8 picture of std(dtheta) over (v, alpha) with the training inputs on it.

    Drawn with matplotlib's Agg canvas directly (no pyplot), so it is safe off the main thread.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    dpi = 100
    fig = Figure(figsize=(width_px / dpi, height_px / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.14, 0.16, 0.66, 0.74))
    cax = fig.add_axes((0.83, 0.16, 0.035, 0.74))
    if gp is not None:
        v, alpha, std = std_grid(gp)
        mesh = ax.pcolormesh(v, np.degrees(alpha), std, shading="auto", cmap="viridis")
        fig.colorbar(mesh, cax=cax).ax.tick_params(labelsize=7)
        ax.set_title("GP_theta predictive std (rad)", fontsize=9)
    else:
        cax.set_axis_off()
        ax.set_title("GP_theta: no model yet", fontsize=9)
    xa = np.asarray(data_xa, dtype=float).reshape(-1, 2)
    col = np.asarray(collected, dtype=bool).reshape(-1)
    if len(xa):
        ax.scatter(xa[~col, 0], np.degrees(xa[~col, 1]), s=7, c="white", edgecolors="black",
                   linewidths=0.4, label="initial")
        ax.scatter(xa[col, 0], np.degrees(xa[col, 1]), s=9, c="#ff4fa0", edgecolors="black",
                   linewidths=0.4, label="collected")
        ax.legend(loc="upper right", fontsize=6, framealpha=0.7)
    ax.set_xlim(*V_RANGE)
    ax.set_ylim(np.degrees(ALPHA_RANGE[0]), np.degrees(ALPHA_RANGE[1]))
    ax.set_xlabel("v (m/s)", fontsize=8)
    ax.set_ylabel("steering alpha (deg)", fontsize=8)
    ax.tick_params(labelsize=7)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[:, :, :3].copy()
