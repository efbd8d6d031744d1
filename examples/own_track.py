"""Load a track file of your own: a TOML segment list (or an F1TENTH / TUM centre-line CSV).

    python examples/own_track.py my_track.toml      # without an argument: writes and loads an oval
"""

import sys
import tempfile
from pathlib import Path

import numpy as np

from rhalc_viz import Track, TrackFileError

OVAL = """\
name = "oval"
half_width = 0.5
close = true

[[segment]]
length = 4.0

[[segment]]
length = 4.71238898
radius = 1.5

[[segment]]
length = 4.0

[[segment]]
length = 4.71238898
radius = 1.5
"""

if len(sys.argv) > 1:
    path = Path(sys.argv[1])
else:
    path = Path(tempfile.mkdtemp()) / "oval.toml"
    path.write_text(OVAL)
try:
    track = Track.from_file(path)
except TrackFileError as exc:  # names the file, the line or field, and what was expected
    sys.exit(f"cannot load the track: {exc}")

print(f"{track.name}: {track.length:.2f} m, half widths at the start {track.half_widths(0.0)}")
point = np.array([2.0, 0.3])
p = track.project(point)
print(f"the point {point} is at s = {p.s:.3f} m, {p.lateral:+.3f} m left of the centre line")
print(f"and back again: {np.round(track.lift(p.s, p.lateral), 6)}")
left, right = track.borders(200)
print(f"borders: {len(left)} points each, spanning x {left[:, 0].min():.2f} .. {left[:, 0].max():.2f} m")
