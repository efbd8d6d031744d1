"""Run a scenario of your own from Python and plot its trajectory.

    python examples/custom_scenario.py out/custom.png

Learn on the Berkeley track with a smaller information weight, then race one lap of upenn with
what was learned.
"""

import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from rhalc_viz import Phase, Scenario, SimConfig, Simulation  # noqa: E402
from rhalc_viz.sim import PHASE_COLOURS  # noqa: E402

scenario = Scenario(
    name="learn-ucb-race-upenn",
    description="30 pilot steps and 40 learning steps on ucb (gamma 3), then one lap of upenn",
    phases=(
        Phase("initial", "pilot", "ucb", steps=30, learning=True, fresh_start=True),
        Phase("learning", "controller", "ucb", steps=40, learning=True, mode="rhalc", gamma=3.0),
        Phase("racing", "controller", "upenn", steps=None, learning=False, fresh_start=True),
    ),
    model_type="",
)
sim = Simulation(SimConfig(seed=1), scenario=scenario)
sim.run()
metrics = sim.metrics()
for name, q in metrics.model_quality.items():
    print(f"{name}: RMSE {q.rmse:.4f} on the Table I grid")
for track, race in metrics.races.items():
    print(f"race on {track}: {race.verdict} in {race.steps} steps")

fig, axes = plt.subplots(1, 2, figsize=(11, 5))
for ax, track in zip(axes, ("ucb", "upenn")):
    left, right = sim.track_named(track).borders(400)
    for border in (left, right):
        ax.plot(border[:, 0], border[:, 1], color="black", lw=0.8)
    for phase, colour in PHASE_COLOURS.items():
        xy = [(r.x, r.y) for r in sim.records if r.track == track and r.phase == phase]
        if xy:
            ax.plot(*zip(*xy), ".", ms=3, color=colour, label=phase)
    ax.set_title(track)
    ax.set_aspect("equal")
    ax.legend()
fig.savefig(sys.argv[1] if len(sys.argv) > 1 else "custom.png", dpi=100)
print("figure written")
