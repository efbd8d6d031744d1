"""rhalc_viz: receding-horizon active learning and control with Gaussian processes (Le & Nghiem 2021).

The numerical core (GP models, car, track, controller, scenarios, simulation loop) never imports
the viewer; `rhalc_viz.viewer` is the web app on top of it.
"""

import os as _os

# One BLAS thread unless the user says otherwise: at these matrix sizes threads only contend
# (DESIGN §7); it must be set before numpy is first imported.
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from .car import CarParams  # noqa: E402
from .control.controller import Controller, ControllerConfig, Plan, SCPParams  # noqa: E402
from .models.gp import GP, GPNumericalError, GPParams  # noqa: E402
from .models.dynamics import Dataset, DynamicsModels  # noqa: E402
from .sim.config import SimConfig  # noqa: E402
from .sim.simulation import Simulation, Snapshot  # noqa: E402
from .track.geometry import Track, TrackFileError, available_tracks  # noqa: E402

__all__ = [
    "CarParams",
    "Controller",
    "ControllerConfig",
    "Dataset",
    "DynamicsModels",
    "GP",
    "GPNumericalError",
    "GPParams",
    "Plan",
    "SCPParams",
    "SimConfig",
    "Simulation",
    "Snapshot",
    "Track",
    "TrackFileError",
    "available_tracks",
]
