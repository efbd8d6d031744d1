"""Fit the three GPs to a dataset and plan one control step on a track.

    python examples/fit_and_plan.py                          # the example run's dataset
    python examples/fit_and_plan.py out/run/dataset.npz      # or one written by `rhalc-viz run`
"""

import math
import sys
from pathlib import Path

import numpy as np

from rhalc_viz import Controller, ControllerConfig, Dataset, DynamicsModels, Track

EXAMPLE = Path(__file__).resolve().parent / "online-al-seed0" / "dataset.npz"
data = Dataset.load(sys.argv[1] if len(sys.argv) > 1 else EXAMPLE)
models = DynamicsModels.fit(data)  # maximum marginal likelihood, within the physical bounds
print(f"{len(data)} rows ({data.input_set} inputs):")
for name, gp in zip(("GP_x", "GP_y", "GP_theta"), models):
    print(f"  {name}: length scales {np.round(gp.params.length_scales, 3)}, noise std {math.sqrt(gp.params.noise_var):.2g}")

track = Track.from_name("ucb")
frame = track.frame(1.0)  # 1 m after the start line, on the centre line, heading along the track
state = np.array([*frame.point, math.atan2(frame.tangent[1], frame.tangent[0]), 0.8])  # x, y, theta, v

plan = Controller().plan(state, models, ControllerConfig(mode="rhalc", gamma=10.0), track=track)
print(f"plan: {plan.status} after {plan.iterations} SCP iterations in {1e3 * plan.time_total:.1f} ms")
print(f"  first input: a = {plan.control[0]:+.2f} m/s^2, steering = {plan.control[1]:+.3f} rad")
print(f"  predicted positions:\n{np.round(plan.states[1:, :2], 3)}")
print(f"  position std along the horizon (m): {np.round(np.sqrt(np.trace(plan.position_cov, axis1=1, axis2=2)), 4)}")
