"""Race tracks: ``Track`` (geometry and Frenet coordinates) and the track files it reads.

``Track.from_name("ucb")`` loads a shipped track, ``Track.from_file(path)`` a TOML segment list or
an F1TENTH / TUM centre-line CSV, ``Track.from_segments`` a list of straights and arcs (``Segment``).
"""

from .formats import Segment, TrackFileError, available_tracks
from .geometry import Frame, HalfPlanes, Projection, Track

__all__ = [
    "Frame",
    "HalfPlanes",
    "Projection",
    "Segment",
    "Track",
    "TrackFileError",
    "available_tracks",
]
