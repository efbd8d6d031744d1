"""The web app (viser): the car, its plan and its data in 3-D, and a panel to steer the run.

The only part of rhalc_viz that imports viser. It reads snapshots of a `Simulation` and posts
commands to it; it never computes control itself.
"""

from ._app import ViewerApp, serve

__all__ = ["ViewerApp", "serve"]
