"""A replay as a static folder: viser's client build and the run's `.viser` recording.

The scene is drawn once per step into a server nobody connects to, while viser's scene serializer
(`ViserServer.get_scene_serializer`) records the messages with a sleep of DT / speed between steps;
the client plays the file given by its `?playbackPath=` parameter, with no Python behind it.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Sequence

import viser

from ..car import DT
from ..files import atomic_write
from ..sim.replay import Replay
from . import _geometry as geo
from ._replay import build_scenes, check_comparable

RECORDING = "recording.viser"
CLIENT = "client"
PLAYBACK_URL = f"{CLIENT}/?playbackPath=../{RECORDING}"
"""The page that plays the recording, relative to the exported folder."""


def client_build() -> Path:
    """The static build of viser's web client that ships in the viser package."""
    build = Path(viser.__file__).resolve().parent / "client" / "build"
    if not (build / "index.html").exists():
        raise FileNotFoundError(f"{build / 'index.html'}: viser's client build is missing; reinstall viser "
                                "(pip install --force-reinstall viser)")
    return build


def export_replay(replays: Sequence[Replay], out: str | Path, speed: float = 1.0) -> Path:
    """Write `out`/: client/ (viser's client), recording.viser (every step, DT / speed apart),
    index.html (opens the player) and README.md (how to open it). Returns `out`."""
    check_comparable(replays)
    if not speed > 0:
        raise ValueError(f"speed must be > 0, got {speed}")
    out = Path(out)
    build = client_build()
    out.mkdir(parents=True, exist_ok=True)
    server = viser.ViserServer(host="127.0.0.1", port=0, label="RHALC replay", verbose=False)
    try:
        scenes = build_scenes(server, replays)

        def aim(position, look_at) -> None:
            camera = server.initial_camera
            camera.look_at = look_at
            camera.position = position

        scenes[0].on_track_change = lambda *_: aim(*geo.bounds_camera(scenes[0].track_points, panel_fraction=0.0))
        n = max(r.n for r in replays)
        for scene, r in zip(scenes, replays):
            scene.update(r.frame(0, models=False))
        serializer = server.get_scene_serializer()
        for i in range(1, n):
            serializer.insert_sleep(DT / speed)
            with server.atomic():
                for scene, r in zip(scenes, replays):
                    scene.update(r.frame(min(i, r.n - 1), models=False))
        recording = serializer.serialize()
    finally:
        server.stop()
    shutil.copytree(build, out / CLIENT, dirs_exist_ok=True)
    with atomic_write(out / RECORDING, "wb") as f:
        f.write(recording)
    with atomic_write(out / "index.html") as f:
        f.write(f'<!doctype html>\n<meta charset="utf-8">\n<title>RHALC replay</title>\n'
                f'<meta http-equiv="refresh" content="0; url={PLAYBACK_URL}">\n'
                f'<a href="{PLAYBACK_URL}">Play the recording</a>\n')
    names = ", ".join(str(r.folder) for r in replays)
    with atomic_write(out / "README.md") as f:
        f.write(f"# RHALC replay of {names}\n\n"
                f"Serve this folder with any static file server and open it, e.g. `python -m http.server 8000` "
                f"here, then http://localhost:8000/ (which opens `{PLAYBACK_URL}`). Browsers do not load "
                f"the recording from a file:// page.\n\n"
                f"- `{RECORDING}`: the scene at every step ({n} steps, {DT / speed:g} s apart), viser's "
                f"scene serialization\n- `{CLIENT}/`: viser {viser.__version__}'s web client\n")
    for path in (out / RECORDING, out / "index.html", out / "README.md"):
        path.chmod(0o644)  # for any web server, not only this user's
    return out
