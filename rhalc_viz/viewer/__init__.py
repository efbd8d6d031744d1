"""The web app (viser): the car, its plan and its data in 3-D, and a panel to steer the run.

The only part of rhalc_viz that imports viser. It reads snapshots of a `Simulation` and posts
commands to it; it never computes control itself. The replay app (`ReplayApp`, `export_replay`)
draws the snapshots a run recorded (rhalc_viz/sim/replay.py) with the same scene and views.
"""

from ._app import ViewerApp, check_port_free, serve
from ._export import export_replay
from ._replay import ReplayApp, serve_replay

__all__ = ["ReplayApp", "ViewerApp", "check_port_free", "export_replay", "serve", "serve_replay"]
