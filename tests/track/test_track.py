"""Tests for rhalc_viz.track: analytic geometry, Frenet round trips, the shipped tracks, file errors."""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rhalc_viz.track import Segment, Track, TrackFileError, available_tracks
from rhalc_viz.track.formats import shipped_tracks_dir

REPO = Path(__file__).resolve().parents[2]
TRACKS_DIR = shipped_tracks_dir()
OSCHERSLEBEN = Path(__file__).resolve().parents[3] / "shared/reference/tracks/Oschersleben_centerline.csv"
R_UCB = 4.5 / math.pi  # radius of every arc of the Berkeley track
BICYCLE_LR = 0.125  # m, l_f = l_r (docs/modelling.md, "The plant")
HEADER = "# x_m, y_m, w_tr_right_m, w_tr_left_m\n"


@functools.cache
def shipped(name: str) -> Track:
    return Track.from_name(name)


def write_circle_csv(path: Path, radius: float, n: int, w_right: float = 0.3, w_left: float = 0.5) -> Path:
    angles = np.arange(n) * (2 * np.pi / n)
    rows = [f"{radius * math.cos(a)!r}, {radius * math.sin(a)!r}, {w_right}, {w_left}" for a in angles]
    path.write_text(HEADER + "\n".join(rows) + "\n")
    return path


def steering_for(curvature: np.ndarray) -> np.ndarray:
    """Kinematic bicycle (l_f = l_r): path curvature sin(beta)/l_r, tan(alpha) = 2 tan(beta)."""
    beta = np.arcsin(np.clip(np.abs(curvature) * BICYCLE_LR, 0, 1))
    return np.arctan(2 * np.tan(beta))


# ---- analytic geometry ------------------------------------------------------------------------


@pytest.mark.parametrize("radius", [0.5, 2.0, -1.3])
def test_full_circle_of_segments_has_curvature_one_over_r(radius, rng):
    track = Track.from_segments([Segment(2 * math.pi * abs(radius), radius)], 0.2)
    assert track.length == pytest.approx(2 * math.pi * abs(radius), rel=1e-14)  # no closing straight
    s = rng.uniform(0, track.length, 50)
    np.testing.assert_allclose(track.curvature(s), 1 / radius, rtol=1e-12)
    centre = np.array([0.0, radius])  # a left turn from (0, 0) heading +x circles (0, r)
    frame = track.frame(s)
    np.testing.assert_allclose(np.linalg.norm(frame.point - centre, axis=1), abs(radius), rtol=1e-12)
    # the left normal points at the centre for a left turn, away from it for a right turn
    np.testing.assert_allclose(frame.normal, (centre - frame.point) / radius, atol=1e-12)


def test_straights_of_ucb_have_zero_curvature():
    track = shipped("ucb")
    closing = 9 / math.pi - 1
    s = np.concatenate([np.linspace(0.0, 0.999, 20),
                        np.linspace(track.length - closing, track.length - 1e-6, 20)])
    assert np.all(track.curvature(s) == 0.0)
    np.testing.assert_allclose(track.point(s)[:, 1], 0.0, atol=1e-12)  # both on the x axis


def test_csv_circle_spline_curvature_and_length(tmp_path, rng):
    radius = 3.0
    track = Track.from_csv(write_circle_csv(tmp_path / "circle.csv", radius, 120))
    assert track.name == "circle"
    assert track.length == pytest.approx(2 * math.pi * radius, rel=1e-6)
    s = rng.uniform(0, track.length, 500)
    np.testing.assert_allclose(track.curvature(s), 1 / radius, rtol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(track.point(s), axis=1), radius, rtol=1e-6)
    w_left, w_right = track.half_widths(s)  # columns are w_tr_right_m, then w_tr_left_m
    np.testing.assert_allclose(w_left, 0.5)
    np.testing.assert_allclose(w_right, 0.3)


@pytest.mark.parametrize("name", ["ucb", "upenn"])
def test_centre_line_is_parameterised_by_arc_length(name):
    track = shipped(name)
    s = np.linspace(0.0, track.length, 100_001)
    steps = np.linalg.norm(np.diff(track.point(s), axis=0), axis=1)
    polyline = np.concatenate([[0.0], np.cumsum(steps)])  # chords of 0.5 mm: arc length to ~1e-8
    np.testing.assert_allclose(polyline, s, atol=1e-6)
    np.testing.assert_allclose(steps / np.diff(s), 1.0, atol=2e-6)


@pytest.mark.parametrize("name", ["ucb", "upenn"])
def test_scalar_fast_path_matches_array_path(name, rng):
    track = shipped(name)
    s = rng.uniform(-track.length, 2 * track.length, 40)
    frames = track.frame(s)
    for i, si in enumerate(s):
        f = track.frame(float(si))
        np.testing.assert_allclose(f.point, frames.point[i], atol=1e-12)
        np.testing.assert_allclose(f.tangent, frames.tangent[i], atol=1e-12)
        np.testing.assert_allclose(f.normal, frames.normal[i], atol=1e-12)
        assert f.curvature == pytest.approx(frames.curvature[i], abs=1e-9)
        assert (f.w_left, f.w_right) == pytest.approx((frames.w_left[i], frames.w_right[i]), abs=1e-12)
        np.testing.assert_allclose(track.point(si), f.point, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(frames.tangent, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("ij,ij->i", frames.tangent, frames.normal), 0.0, atol=1e-12)


# ---- the Berkeley track -----------------------------------------------------------------------


def test_ucb_length_is_the_sum_of_its_segments_and_the_loop_closes():
    track = shipped("ucb")
    # straight 1, U-turn pi R, quarter turns pi R / 2, straight 2R = 9/pi; the end is at
    # (1 - 2R, 0) heading +x, so the closing straight is 2R - 1 = 9/pi - 1 m.
    segments = [1.0, 4.5, 2.25, 4.5, 9 / math.pi, 2.25]
    assert track.length == pytest.approx(sum(segments) + 9 / math.pi - 1, abs=1e-12)
    assert track.length == pytest.approx(13.5 + 18 / math.pi, abs=1e-12)
    end, start = track.frame(track.length - 1e-9), track.frame(0.0)
    np.testing.assert_allclose(end.point, start.point, atol=1e-8)
    np.testing.assert_allclose(end.tangent, start.tangent, atol=1e-12)  # heading continuous
    np.testing.assert_allclose(start.tangent, [1.0, 0.0])
    # the corners of the L, worked out by hand from the segment list
    for s, point, tangent in [
        (5.5, (1.0, 2 * R_UCB), (-1.0, 0.0)),
        (7.75, (1.0 - R_UCB, 3 * R_UCB), (0.0, 1.0)),
        (12.25, (1.0 - 3 * R_UCB, 3 * R_UCB), (0.0, -1.0)),
        (12.25 + 9 / math.pi, (1.0 - 3 * R_UCB, R_UCB), (0.0, -1.0)),
    ]:
        f = track.frame(s)
        np.testing.assert_allclose(f.point, point, atol=1e-12)
        np.testing.assert_allclose(f.tangent, tangent, atol=1e-12)
    assert track.half_widths(3.0) == (0.4, 0.4)
    np.testing.assert_allclose(track.curvature(np.array([3.0, 6.0, 10.0])),
                               [1 / R_UCB, -1 / R_UCB, 1 / R_UCB], rtol=1e-12)


# ---- Frenet round trips (hypothesis) ------------------------------------------------------------


def lateral_within(track: Track, s: float, fraction: float) -> float:
    """fraction in (-1, 1) of the room on that side: the half width, and 0.9 x the local radius."""
    w_left, w_right = track.half_widths(s)
    kappa = abs(track.curvature(s))
    room = min(w_left if fraction > 0 else w_right, 0.9 / kappa if kappa > 0 else math.inf)
    return fraction * room


@pytest.mark.parametrize("name", ["ucb", "upenn"])
@settings(max_examples=150, deadline=None)
@given(u=st.floats(0.0, 1.0, exclude_max=True), fraction=st.floats(-0.99, 0.99),
       hint_offset=st.floats(-1.0, 1.0))
def test_lift_then_project_recovers_frenet_coordinates(name, u, fraction, hint_offset):
    track = shipped(name)
    s = u * track.length
    lateral = lateral_within(track, s, fraction)
    p = track.lift(s, lateral)
    for hint in (None, s + hint_offset):
        proj = track.project(p, s_hint=hint)
        assert 0.0 <= proj.s < track.length
        assert track.wrap_delta(proj.s, s) == pytest.approx(0.0, abs=1e-7)
        assert proj.lateral == pytest.approx(lateral, abs=1e-7)
        np.testing.assert_allclose(track.lift(proj.s, proj.lateral), p, atol=1e-9)  # project then lift


@pytest.mark.parametrize("name", ["ucb", "upenn"])
@settings(max_examples=100, deadline=None)
@given(before=st.floats(-0.3, 0.3), fraction=st.floats(-0.95, 0.95), hint=st.floats(-0.5, 0.5))
def test_projection_across_the_lap_wrap(name, before, fraction, hint):
    track = shipped(name)
    s = before % track.length  # near the start/finish line, on either side of it
    lateral = lateral_within(track, s, fraction)
    proj = track.project(track.lift(s, lateral), s_hint=hint % track.length)
    assert track.wrap_delta(proj.s, s) == pytest.approx(0.0, abs=1e-7)
    assert proj.lateral == pytest.approx(lateral, abs=1e-7)


def test_project_accepts_arrays_and_matches_scalar_calls(rng):
    track = shipped("upenn")
    s = rng.uniform(0, track.length, 30)
    lateral = rng.uniform(-0.4, 0.4, 30)
    p = track.lift(s, lateral)
    for hint in (None, s + 0.3):
        proj = track.project(p, s_hint=hint)
        np.testing.assert_allclose(track.wrap_delta(proj.s, s), 0.0, atol=1e-7)
        np.testing.assert_allclose(proj.lateral, lateral, atol=1e-7)
        one = track.project(p[7], None if hint is None else hint[7])
        assert (one.s, one.lateral) == pytest.approx((proj.s[7], proj.lateral[7]), abs=1e-9)


def test_wrap_delta_range():
    track = shipped("ucb")
    length = track.length
    assert track.wrap_delta(0.1, length - 0.1) == pytest.approx(0.2)
    assert track.wrap_delta(length - 0.1, 0.1) == pytest.approx(-0.2)
    assert track.wrap_delta(length / 2, 0.0) == pytest.approx(length / 2)  # (-L/2, L/2]
    assert track.wrap_delta(0.0, length / 2) == pytest.approx(length / 2)
    assert track.wrap_delta(3.0 + 2 * length, 3.0) == pytest.approx(0.0)


# ---- constraints, reference, crash ------------------------------------------------------------------


@pytest.mark.parametrize("name", ["ucb", "upenn"])
def test_half_planes_slack_on_the_centre_line_and_violation_beyond_the_border(name, rng):
    track = shipped(name)
    margin = 0.1
    s = np.sort(rng.uniform(0, track.length, 8))
    planes = track.half_planes(track.point(s), margin)
    w_left, w_right = track.half_widths(s)
    on_line = np.einsum("ij,ij->i", planes.normal, track.point(s))
    np.testing.assert_allclose(on_line - planes.lower, w_right - margin, atol=1e-9)
    np.testing.assert_allclose(planes.upper - on_line, w_left - margin, atol=1e-9)
    np.testing.assert_allclose(planes.normal, track.frame(s).normal, atol=1e-9)
    for lateral, inside in [(w_left - margin - 0.01, True), (w_left - margin + 0.01, False),
                            (-(w_right - margin) + 0.01, True), (-(w_right - margin) - 0.01, False),
                            (w_left + 0.05, False)]:
        value = np.einsum("ij,ij->i", planes.normal, track.lift(s, lateral))
        assert np.all(((planes.lower <= value) & (value <= planes.upper)) == inside)


def test_half_planes_warm_started_across_the_wrap():
    track = shipped("ucb")
    s = np.array([track.length - 0.2, track.length - 0.05, 0.1, 0.3, 0.5])
    positions = track.lift(s, 0.15)
    planes = track.half_planes(positions, 0.1, s_hint=track.length - 0.3)
    value = np.einsum("ij,ij->i", planes.normal, positions)
    np.testing.assert_allclose(value - planes.lower, 0.15 + 0.4 - 0.1, atol=1e-9)  # n.(p - c) = lateral
    with pytest.raises(ValueError, match="margin"):
        track.half_planes(positions, 0.5)


@pytest.mark.parametrize("name", ["ucb", "upenn"])
@pytest.mark.parametrize("at_lap_end", [False, True])
def test_reference_points_are_spaced_v_dt_along_the_centre_line(name, at_lap_end):
    track = shipped(name)
    s0 = track.length - 0.7 if at_lap_end else 2.0
    v_ref, dt, horizon = 1.3, 0.2, 8
    ref = track.reference(s0, v_ref, dt, horizon)
    assert ref.shape == (horizon, 2)
    progress = [track.wrap_delta(track.project(r).s, s0) for r in ref]
    np.testing.assert_allclose(progress, v_ref * dt * np.arange(1, horizon + 1), atol=1e-7)
    # independent check: the polyline length between consecutive references is v_ref dt
    for k in range(horizon - 1):
        fine = track.point(s0 + v_ref * dt * (k + 1 + np.linspace(0, 1, 2001)))
        np.testing.assert_allclose(fine[[0, -1]], ref[k:k + 2], atol=1e-12)
        assert np.sum(np.linalg.norm(np.diff(fine, axis=0), axis=1)) == pytest.approx(v_ref * dt, abs=1e-6)


@pytest.mark.parametrize("name", ["ucb", "upenn"])
def test_is_outside_agrees_with_the_half_width(name, rng):
    track = shipped(name)
    for s in rng.uniform(0, track.length, 40):
        w_left, w_right = track.half_widths(s)
        for lateral in (w_left - 0.03, w_left + 0.03, -w_right + 0.03, -w_right - 0.03, 0.0):
            p = track.lift(s, lateral)
            expected = lateral > w_left or -lateral > w_right
            assert track.is_outside(p) is expected
            assert track.is_outside(p, s_hint=s - 0.2) is expected


# ---- the upenn track and its generator ---------------------------------------------------------


def pieces_too_close(points: np.ndarray, clearance: float) -> list[int]:
    """Indices i whose disc of radius `clearance` holds points of the closed polyline that are not
    joined to i through points inside the disc (another part of the track comes that close)."""
    n = len(points)
    near = np.linalg.norm(points[:, None] - points[None, :], axis=-1) < clearance
    bad = []
    for i in range(n):
        reached = {i}
        for direction in (1, -1):
            j = (i + direction) % n
            while near[i, j] and j not in reached:
                reached.add(j)
                j = (j + direction) % n
        if set(np.flatnonzero(near[i]).tolist()) - reached:
            bad.append(i)
    return bad


def test_upenn_is_a_hard_non_overlapping_loop():
    track = shipped("upenn")
    assert 30.0 <= track.length <= 60.0
    s = np.linspace(0.0, track.length, 20_000, endpoint=False)
    kappa = track.curvature(s)
    w_left, w_right = track.half_widths(s)
    assert np.all((0.5 <= w_left) & (w_left <= 0.6) & (0.5 <= w_right) & (w_right <= 0.6))
    assert 1 / np.max(np.abs(kappa)) <= 0.7  # hairpins
    assert np.max(steering_for(kappa)) >= 0.35  # rad at 1 m/s, l_f = l_r = 0.125 m
    assert np.all(np.abs(kappa) * np.maximum(w_left, w_right) < 1)  # the inner border never folds
    start = track.frame(0.0)
    np.testing.assert_allclose(start.point, [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(start.tangent, [1.0, 0.0], atol=1e-6)
    easy = (s > 0.5) & (s < 7.5)
    assert np.max(np.abs(kappa[easy])) < 0.01  # an easy straight first
    clearance = 2 * max(np.max(w_left), np.max(w_right)) + 0.3  # 0.3 m between the borders
    assert pieces_too_close(track.centre_line(800), clearance) == []
    # both ways round the loop: the right and left turns each add up to a hairpin or more
    assert np.min(kappa) < -1.4 and np.max(kappa) > 1.4


def test_overlap_check_finds_parallel_legs_of_a_tight_hairpin():
    legs = 1.3  # centre lines 1.3 m apart: borders of a 0.6 m half width track 0.1 m apart
    track = Track.from_segments([Segment(4.0), Segment(math.pi * legs / 2, legs / 2), Segment(4.0),
                                 Segment(math.pi * 2.5, 2.5)], 0.6, close=False)
    assert pieces_too_close(track.centre_line(400), 1.5) != []
    assert pieces_too_close(track.centre_line(400), 1.2) == []


def load_generator():
    spec = importlib.util.spec_from_file_location("make_upenn", REPO / "tracks" / "make_upenn.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["make_upenn"] = module
    spec.loader.exec_module(module)
    return module


def test_generator_reproduces_upenn_csv_and_the_csv_follows_the_segments(tmp_path):
    generator = load_generator()
    out = tmp_path / "upenn.csv"
    generator.main(["--out", str(out)])
    assert out.read_bytes() == (REPO / "tracks" / "upenn.csv").read_bytes()
    segments, csv = generator.build(), shipped("upenn")
    assert csv.length == pytest.approx(segments.length, rel=1e-4)
    lateral = segments.project(csv.centre_line(2000)).lateral  # the spline between the samples
    assert np.max(np.abs(lateral)) < 2e-3


# ---- loading: real file, names, formats --------------------------------------------------------


def test_oschersleben_loads_as_a_closed_loop():
    if not OSCHERSLEBEN.is_file():
        pytest.skip(f"reference track missing: {OSCHERSLEBEN}")
    track = Track.from_file(OSCHERSLEBEN)
    assert track.length == pytest.approx(260.7, rel=0.005)
    s = np.linspace(0, track.length, 3000)
    w_left, w_right = track.half_widths(s)
    np.testing.assert_allclose(w_left, 1.1)
    np.testing.assert_allclose(w_right, 1.1)
    np.testing.assert_allclose(track.point(0.0), [0.0, 0.0], atol=1e-12)
    end, start = track.frame(track.length - 1e-9), track.frame(0.0)
    np.testing.assert_allclose(end.point, start.point, atol=1e-8)
    np.testing.assert_allclose(end.tangent, start.tangent, atol=1e-6)
    # every input point lies on the spline, in file order
    rows = np.loadtxt(OSCHERSLEBEN, delimiter=",")
    proj = track.project(rows[:, :2])
    np.testing.assert_allclose(proj.lateral, 0.0, atol=1e-9)
    assert np.all(np.diff(proj.s[1:]) > 0)


def test_available_tracks_and_from_name(tmp_path):
    names = available_tracks()
    assert {"ucb", "upenn"} <= set(names)
    assert all(path.parent == TRACKS_DIR for path in names.values())
    assert Track.from_name("ucb").name == "ucb"
    assert Track.from_name(TRACKS_DIR / "upenn.csv").length == shipped("upenn").length
    assert Track.from_name(str(TRACKS_DIR / "ucb.toml")).length == shipped("ucb").length
    with pytest.raises(TrackFileError, match="unknown track 'nowhere'.*ucb.*upenn"):
        Track.from_name("nowhere")
    with pytest.raises(FileNotFoundError, match="missing.csv"):
        Track.from_name(tmp_path / "missing.csv")


def test_from_name_finds_the_shipped_tracks_from_any_working_directory(tmp_path):
    code = ("from rhalc_viz.track import Track\n"
            "print(repr(Track.from_name('ucb').length), repr(Track.from_name('upenn').length))")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # the installed package only
    run = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert [float(x) for x in run.stdout.split()] == [shipped("ucb").length, shipped("upenn").length]


def test_segment_file_options(tmp_path):
    path = tmp_path / "square.toml"
    path.write_text('half_width_left = 0.5\nhalf_width_right = 0.3\n'
                    + '[[segment]]\nlength = 2.0\n[[segment]]\nradius = 1.0\nangle_deg = 90\n' * 4)
    track = Track.from_segment_file(path)
    assert track.name == "square"
    assert track.length == pytest.approx(4 * (2.0 + math.pi / 2), abs=1e-12)
    assert track.half_widths(1.0) == (0.5, 0.3)
    np.testing.assert_allclose(track.curvature(np.array([1.0, 3.0])), [0.0, 1.0])


def test_track_is_immutable():
    track = shipped("ucb")
    with pytest.raises(dataclasses.FrozenInstanceError):
        track.length = 1.0
    with pytest.raises(ValueError):
        track._p_table[0, 0] = 1.0


# ---- malformed files ----------------------------------------------------------------------------

GOOD_ROWS = "0, 0, 1, 1\n4, 0, 1, 1\n4, 3, 1, 1\n0, 3, 1, 1\n"


def assert_track_error(path, text, fragments):
    """Loading `text` from `path` fails with a message that starts with the file and holds every fragment."""
    path.write_text(text)
    with pytest.raises(TrackFileError) as info:
        Track.from_file(path)
    message = str(info.value)
    assert message.startswith(str(path))
    for fragment in fragments:
        assert fragment in message


@pytest.mark.parametrize(
    "text, fragments",
    [
        pytest.param("# x_m, y_m, w_tr_right_m\n0, 0, 1\n4, 0, 1\n4, 3, 1\n0, 3, 1\n",
                     [":1:", "missing column w_tr_left_m", "expected the header"], id="missing column"),
        pytest.param(HEADER + GOOD_ROWS + "1, 2, 1\n", [":6:", "3 columns", "expected 4 columns"],
                     id="column count"),
        pytest.param(HEADER + "0, 0, 1, 1\n1, abc, 1, 1\n" + GOOD_ROWS[11:],
                     [":3:", "y_m", "'abc' is not a finite number", "expected a decimal number"],
                     id="non-numeric"),
        pytest.param(HEADER + "0, 0, 1, 1\n1, 0, 1, 1\n1, 1, 1, 1\n",
                     ["3 centre-line points", "expected at least 4"], id="too few points"),
        pytest.param(HEADER + GOOD_ROWS[:22] + "4, 3, 1, 0\n0, 3, 1, 1\n",
                     [":4:", "w_tr_left_m", "not positive", "expected a half width > 0"], id="width"),
        pytest.param(HEADER + GOOD_ROWS + "0, 3, 1, 1\n", [":6:", "repeats the previous", "distinct"],
                     id="repeated point"),
    ],
)
def test_malformed_csv_says_where_and_what(tmp_path, text, fragments):
    assert_track_error(tmp_path / "broken_track.csv", text, fragments)


SEGMENTS_OK = "[[segment]]\nlength = 1.0\n[[segment]]\nlength = 3.14159\nradius = 1.0\n"


@pytest.mark.parametrize(
    "text, fragments",
    [
        pytest.param('name = "x"\nhalf_width = 0.4\n[[segment]\nlength = 1.0\n',
                     [":3:", "TOML syntax error", "expected valid TOML"], id="syntax"),
        pytest.param("half_width = 0.4\n" + SEGMENTS_OK + "[[segment]]\nlength = 2\nradius = 0\n",
                     [":9:", "segment[3].radius", "zero radius", "expected a non-zero signed radius"],
                     id="zero radius"),
        pytest.param("half_width = 0.4\n[[segment]]\nlength = 1.0\nradius = 'big'\n",
                     [":4:", "segment[1].radius", "'big' is not a number"], id="radius type"),
        pytest.param("half_width = 0.4\n" + SEGMENTS_OK + "[[segment]]\nlength = -2\n",
                     [":8:", "segment[3].length", "not positive", "expected a length > 0"], id="length"),
        pytest.param("half_width = 0.4\n[[segment]]\nlenght = 1.0\n",
                     [":3:", "segment[1].lenght", "unknown field", "one of length, radius, angle_deg"],
                     id="typo"),
        pytest.param("half_width = 0.0\n" + SEGMENTS_OK, [":1:", "half_width", "expected a half width > 0"],
                     id="width"),
        pytest.param("half_width = 0.4\n", ["segment", "no segments", "expected at least one [[segment]]"],
                     id="no segments"),
        pytest.param("half_width = 0.4\nclose = true\n[[segment]]\nlength = 2.0\n"
                     "[[segment]]\nlength = 1.5708\nradius = 1.0\n",
                     [":2:", "close", "does not close", "1 m beside the start line", "90 deg off",
                      "add or adjust a segment, or set close = false"], id="does not close"),
    ],
)
def test_malformed_segment_file_says_where_and_what(tmp_path, text, fragments):
    assert_track_error(tmp_path / "broken_track.toml", text, fragments)


def test_unknown_suffix_lists_the_known_ones(tmp_path):
    path = tmp_path / "track.json"
    path.write_text("{}")
    with pytest.raises(TrackFileError, match=r"track.json.*'.json'.*\.toml.*\.csv"):
        Track.from_file(path)


def test_from_segments_validates_its_arguments():
    with pytest.raises(ValueError, match="length"):
        Segment(-1.0)
    with pytest.raises(ValueError, match="radius"):
        Segment(1.0, 0.0)
    with pytest.raises(ValueError, match="half_width"):
        Track.from_segments([Segment(2 * math.pi, 1.0)], -0.1)
    with pytest.raises(TrackFileError, match="does not close"):
        Track.from_segments([Segment(1.0), Segment(math.pi, 1.0)], 0.3)
    open_strip = Track.from_segments([Segment(1.0), Segment(math.pi, 1.0)], 0.3, close=False)
    assert open_strip.length == pytest.approx(1.0 + math.pi)
