"""Generate ``tracks/upenn.csv``: our own F1TENTH-style loop, designed as a segment list.

The loop (49.5 m, half width 0.5 m) starts at (0, 0) heading +x with a long easy straight and a
gentle left turn, then turns hard: a left and a right hairpin (apex radius 0.65 m, legs 1.9 m
apart so neighbouring borders stay 0.9 m apart), a chicane, and two medium corners back to the
start. The straight down the west side and the closing straight are solved so the list closes
exactly. The centre line is sampled every ~0.15 m and written in the F1TENTH CSV format, with the
segment list in the header comments. Deterministic: rerunning it reproduces the file byte for byte.

Run from the repository root:  python tracks/make_upenn.py [--out PATH] [--plot PNG]
"""

from __future__ import annotations

import argparse
import cmath
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from rhalc_viz.track import Segment, Track  # noqa: E402

HALF_WIDTH = 0.5  # m, both sides
HAIRPIN_RADIUS = 0.65  # m; |steer| = 0.37 rad at 1 m/s for l_f = l_r = 0.125 m
CLEARANCE = 0.3  # m required between the borders of distinct parts of the track
SPACING = 0.15  # m, target spacing of the CSV points
OUT = Path(__file__).resolve().parent / "upenn.csv"


def arc(radius: float, angle_deg: float) -> Segment:
    """A circular arc turning by |angle_deg| (left for radius > 0, right for radius < 0)."""
    return Segment(abs(radius) * math.radians(angle_deg), radius)


def hairpin(turn: int) -> list[Segment]:
    """A U-turn (turn = +1 left, -1 right) with two apexes of the hairpin radius and a wider
    middle, entered and left through 1.3 m easement arcs (a curvature step makes the CSV's spline
    overshoot, by about 1/6 of the step). Its legs end up 1.9 m apart, borders 0.9 m apart."""
    easement = [arc(turn * 1.3, 20.0)]
    apex = [arc(turn * HAIRPIN_RADIUS, 50.0)]
    return [*easement, *apex, arc(turn * 1.41, 40.0), *apex, *easement]


def design(west_straight: float) -> list[Segment]:
    """The segment list without the closing straight; ``west_straight`` heads exactly -y."""
    return [
        Segment(8.0),                     # start/finish straight, east
        arc(3.0, 90.0),                   # gentle left, now heading north
        Segment(3.0),
        *hairpin(+1),                     # hairpin 1 (left), now heading south
        Segment(2.7),
        *hairpin(-1),                     # hairpin 2 (right), now heading north
        Segment(3.3),
        arc(1.2, 90.0),                   # left, now heading west
        Segment(1.0),
        arc(-0.9, 45.0), arc(0.9, 90.0), arc(-0.9, 45.0),  # chicane: right-left-right
        Segment(4.5),
        arc(1.5, 90.0),                   # left, now heading south
        Segment(west_straight),
        arc(1.5, 90.0),                   # left, now heading east towards the start
    ]


def end_point(segments: list[Segment]) -> complex:
    """End of the chain from 0 at heading 0, in the complex plane.

    A straight adds L e^{i th}; an arc of signed radius r adds -i r e^{i th} (e^{i L/r} - 1)."""
    z, th = 0j, 0.0
    for seg in segments:
        if seg.radius is None:
            z += seg.length * cmath.exp(1j * th)
        else:
            z += -1j * seg.radius * cmath.exp(1j * th) * (cmath.exp(1j * seg.angle) - 1)
            th += seg.angle
    return z


def closed_segments() -> list[Segment]:
    """The design closed exactly: the west straight (heading -y) cancels the end's y offset, and a
    final straight (heading +x) its x offset."""
    y_without_west = end_point(design(1.0)).imag + 1.0
    segments = design(y_without_west)
    closing = -end_point(segments).real
    assert closing > 1.0, f"closing straight {closing:.3f} m; lengthen the top straight"
    return [*segments, Segment(closing)]


def build() -> Track:
    """The segment track (exact arcs); ``from_segments`` checks that it closes to 1e-9."""
    return Track.from_segments(closed_segments(), HALF_WIDTH, name="upenn", close=True, close_tol=1e-9)


def overlaps(points: np.ndarray, clearance: float) -> int:
    """Number of points whose disc of radius `clearance` meets a second piece of the closed polyline."""
    n, mid = len(points), len(points) // 2
    near = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1) < clearance
    bad = 0
    for i in range(n):
        row = np.roll(near[i], mid - i)  # point i in the middle; its own piece is the run around it
        gaps_before, gaps_after = np.flatnonzero(~row[:mid]), np.flatnonzero(~row[mid:])
        lo = gaps_before[-1] + 1 if len(gaps_before) else 0
        hi = mid + gaps_after[0] if len(gaps_after) else n
        bad += bool(row[:lo].any() or row[hi:].any())
    return bad


def write_csv(path: Path) -> Track:
    """Sample the segment track every ~SPACING m from (0, 0) and write the F1TENTH CSV."""
    track = build()
    n = round(track.length / SPACING)
    points = track.point(np.arange(n) * (track.length / n))
    bad = overlaps(points, 2 * HALF_WIDTH + CLEARANCE)
    assert bad == 0, f"{bad} points have another part of the track within {2 * HALF_WIDTH + CLEARANCE} m"
    lines = [
        "# x_m, y_m, w_tr_right_m, w_tr_left_m",
        "# upenn: our own design for rhalc_viz (not a real circuit), written by tracks/make_upenn.py.",
        f"# Sampled every {track.length / n:.4f} m from these segments (length m, signed radius m,",
        f"# + turns left; start (0, 0) heading +x; lap {track.length:.4f} m; half width {HALF_WIDTH} m):",
    ]
    lines += [f"#   {seg.length:.6f}" + ("" if seg.radius is None else f", {seg.radius:+.4f}")
              for seg in closed_segments()]
    lines += [f"{round(x, 6) + 0.0:.6f}, {round(y, 6) + 0.0:.6f}, {HALF_WIDTH:.6f}, {HALF_WIDTH:.6f}"
              for x, y in points]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return track


def plot(track: Track, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    left, right = track.borders(2000)
    centre = track.centre_line(2000)
    fig, ax = plt.subplots(figsize=(9, 7))
    for line, style in ((centre, "k--"), (left, "b-"), (right, "r-")):
        ax.plot(*np.vstack([line, line[:1]]).T, style, lw=1)
    ax.plot(0, 0, "go")
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.3)
    ax.set_title(f"{track.name}: {track.length:.2f} m")
    fig.savefig(png, dpi=110)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=OUT, help="CSV to write")
    parser.add_argument("--plot", type=Path, default=None, help="also render the CSV track to this PNG")
    args = parser.parse_args(argv)
    write_csv(args.out)
    track = Track.from_csv(args.out)
    radius = 1 / np.max(np.abs(track.curvature(np.linspace(0, track.length, 20000))))
    print(f"wrote {args.out}: {track.length:.3f} m, minimum radius {radius:.3f} m")
    if args.plot:
        plot(track, args.plot)


if __name__ == "__main__":
    main()
