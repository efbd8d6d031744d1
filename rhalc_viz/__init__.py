"""rhalc_viz: receding-horizon active learning and control with Gaussian processes (Le & Nghiem 2021).

A car learns its own dynamics with three GPs while a receding-horizon controller trades tracking
against the exact joint entropy of the GP predictions. The subpackages, bottom to top (docs/architecture.md):
`car` (the plant), `track`, `models` (GPs, datasets, quality, calibration), `control` (the SCP
controller and its margins), `sim` (the simulation loop and scenarios), `experiments` (headless
runs, reproduction, benchmark) and `viewer` (the web app, which the core never imports).
"""

from .car import DT, CarParams, GPInputs, derivative, feature_speed, features_a, features_p, slip_angle, step
from .car import true_increments
from .control import Controller, ControllerConfig, Plan, SCPParams, position_covariance
from .experiments import run_scenario
from .models import GP, Dataset, DynamicsModels, GPBounds, GPNumericalError, GPParams, model_quality
from .sim import Phase, Scenario, SimConfig, Simulation, Snapshot, make_scenario
from .track import Segment, Track, TrackFileError, available_tracks

__all__ = [
    "DT",
    "CarParams",
    "Controller",
    "ControllerConfig",
    "Dataset",
    "DynamicsModels",
    "GP",
    "GPBounds",
    "GPInputs",
    "GPNumericalError",
    "GPParams",
    "Phase",
    "Plan",
    "SCPParams",
    "Scenario",
    "Segment",
    "SimConfig",
    "Simulation",
    "Snapshot",
    "Track",
    "TrackFileError",
    "available_tracks",
    "derivative",
    "feature_speed",
    "features_a",
    "features_p",
    "make_scenario",
    "model_quality",
    "position_covariance",
    "run_scenario",
    "slip_angle",
    "step",
    "true_increments",
]
