"""Race tracks: a closed centre line parameterised by arc length, with left and right half widths.

Conventions. Arc length s lies in [0, length) and wraps modulo the length. The lateral offset of a
point is positive to the LEFT of the direction of travel; the unit normal n(s) is the tangent
t(s) turned by +90 degrees. A point of the track at (s, lateral) is c(s) + lateral * n(s).

Two sources (DESIGN.md section 3):

- a list of straights and circular arcs (signed radius, + turns left), closed by a final straight,
  like the Berkeley LMPC track specification; evaluated analytically (an arc's curvature is 1/r
  exactly);
- an F1TENTH / TUM centre-line CSV (``# x_m, y_m, w_tr_right_m, w_tr_left_m``, loop closed
  implicitly): a periodic interpolating cubic spline through the points in the chord-length
  parameter u, re-parameterised by arc length through a tabulated u(s) (Gauss-Legendre quadrature
  of |c'(u)|, interpolated by a periodic cubic spline); widths interpolated linearly in s.

The hot paths (``point``, ``frame``, ``project`` with a hint; called a few times per control step)
evaluate scalars in plain Python floats; array arguments go through numpy and scipy.
"""

from __future__ import annotations

import bisect
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
from scipy.interpolate import CubicSpline, PPoly
from scipy.spatial import KDTree

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser as the `tomli` package
    import tomli as tomllib

__all__ = [
    "TRACKS_DIR",
    "Frame",
    "HalfPlanes",
    "Projection",
    "Segment",
    "Track",
    "TrackFileError",
    "available_tracks",
]

TRACKS_DIR: Path = Path(__file__).resolve().parents[2] / "tracks"
"""The repository's top-level ``tracks/`` folder, where ``Track.from_name`` looks for names."""

_SUFFIXES = {".toml": "segment list", ".csv": "F1TENTH/TUM centre line"}
_CSV_COLUMNS = ("x_m", "y_m", "w_tr_right_m", "w_tr_left_m")
_CSV_HEADER = "# " + ", ".join(_CSV_COLUMNS)
_MIN_CSV_POINTS = 4
_TABLE_SPACING = 0.05  # m, lookup table for the projection's initial guess
_HINT_WINDOW = 2.0  # m either side of s_hint searched by `project`; > 0.4 m a car moves per step
_SPLINE_SUBDIVISIONS = 16  # sub-intervals per spline knot interval for the arc-length table
_GAUSS_NODES, _GAUSS_WEIGHTS = np.polynomial.legendre.leggauss(5)


class TrackFileError(ValueError):
    """A track file (or segment list) that cannot be read, with where and what was expected.

    The message reads ``<file>:<line>: <field>: <what is wrong>; expected <what>``, leaving out the
    parts that do not apply.
    """

    def __init__(
        self,
        what: str,
        expected: str,
        *,
        file: str | Path | None = None,
        line: int | None = None,
        field: str | None = None,
    ) -> None:
        self.what = what
        """What is wrong."""
        self.expected = expected
        """What was expected instead (and how to fix it)."""
        self.file = None if file is None else str(file)
        """The file, if the error comes from one."""
        self.line = line
        """1-based line number in the file, where one applies."""
        self.field = field
        """The column or TOML field, e.g. ``w_tr_left_m`` or ``segment[3].radius``."""
        location = ":".join(str(x) for x in (self.file, line) if x is not None)
        parts = [p for p in (location, field) if p]
        super().__init__(": ".join([*parts, f"{what}; expected {expected}"]))


@dataclass(frozen=True)
class Segment:
    """One piece of a segment-list track: a straight or a circular arc."""

    length: float
    """Arc length of the piece in metres (> 0)."""
    radius: float | None = None
    """Signed radius in metres: None for a straight, > 0 turns left, < 0 turns right."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.length) and self.length > 0):
            raise ValueError(f"Segment length {self.length!r} m; expected a finite length > 0")
        if self.radius is not None and not (math.isfinite(self.radius) and self.radius != 0):
            raise ValueError(
                f"Segment radius {self.radius!r} m; expected a finite non-zero signed radius "
                "(+ turns left) or None for a straight"
            )

    @property
    def curvature(self) -> float:
        """Signed curvature 1/radius (0 for a straight)."""
        return 0.0 if self.radius is None else 1.0 / self.radius

    @property
    def angle(self) -> float:
        """Signed heading change over the piece in radians: length / radius."""
        return self.length * self.curvature


@dataclass(frozen=True)
class Frame:
    """The centre line's local frame at one arc length (or arrays of them, stacked on axis 0)."""

    point: np.ndarray
    """Centre-line point c(s), shape (2,)."""
    tangent: np.ndarray
    """Unit tangent t(s) in the direction of travel, shape (2,)."""
    normal: np.ndarray
    """Unit left normal n(s) = t(s) turned by +90 degrees, shape (2,)."""
    curvature: float
    """Signed curvature kappa(s) = d(heading)/ds, + when turning left."""
    w_left: float
    """Half width to the left border in metres."""
    w_right: float
    """Half width to the right border in metres."""


@dataclass(frozen=True)
class Projection:
    """Frenet coordinates of a point: the closest centre-line point and the offset from it."""

    s: float
    """Arc length of the closest centre-line point, in [0, length)."""
    lateral: float
    """Signed offset n(s) . (p - c(s)) in metres, + to the left."""


@dataclass(frozen=True)
class HalfPlanes:
    """Track-border constraints, one per horizon step (Liniger 2015): lower <= normal . p <= upper."""

    normal: np.ndarray
    """Left unit normals n_k at the projections of the nominal positions, shape (H, 2)."""
    lower: np.ndarray
    """n_k . c_k - (w_right - margin), shape (H,)."""
    upper: np.ndarray
    """n_k . c_k + (w_left - margin), shape (H,)."""

    def tightened(self, by: np.ndarray) -> "HalfPlanes":
        """Both borders of row k moved inwards by by[k] >= 0, at most to the middle of the row."""
        by = np.minimum(np.asarray(by, dtype=float), 0.5 * (self.upper - self.lower))
        if np.any(~(by >= 0)):
            raise ValueError(f"tightening must be finite and >= 0, got {by}")
        return HalfPlanes(self.normal, self.lower + by, self.upper - by)


# --------------------------------------------------------------------------------------------
# Geometry back ends. Each gives, for s already wrapped into [0, L):
#   eval(s: (M,)) -> points (M, 2), tangents (M, 2), curvature (M,)
#   eval1(s: float) -> (x, y, tx, ty, kappa) in Python floats (the fast scalar path)
#   widths(s: (M,)) -> (w_left, w_right) arrays; widths1(s) -> floats
# --------------------------------------------------------------------------------------------


class _SegmentGeometry:
    """Straights and arcs chained with a continuous heading; exact closed forms."""

    def __init__(self, segments: Sequence[Segment], start: tuple[float, float], heading: float,
                 w_left: float, w_right: float) -> None:
        s0, x0, y0, th0, kap = [], [], [], [], []
        s, x, y, th = 0.0, float(start[0]), float(start[1]), float(heading)
        for seg in segments:
            s0.append(s), x0.append(x), y0.append(y), th0.append(th), kap.append(seg.curvature)
            x, y, th = _advance(x, y, th, seg.curvature, seg.length)
            s += seg.length
        self.length = s
        self.end = (x, y, th)
        self._s0, self._x0, self._y0, self._th0, self._k = s0, x0, y0, th0, kap
        self._arrays = tuple(np.array(a) for a in (s0, x0, y0, th0, kap))
        self.w_left, self.w_right = w_left, w_right

    def eval(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s0, x0, y0, th0, kap = self._arrays
        i = np.clip(np.searchsorted(s0, s, side="right") - 1, 0, len(s0) - 1)
        ds, k = s - s0[i], kap[i]
        half = 0.5 * k * ds
        # chord of the arc: length ds * sin(half)/half, direction th0 + half (np.sinc(x) = sin(pi x)/(pi x))
        chord = ds * np.sinc(half / np.pi)
        mid = th0[i] + half
        points = np.stack([x0[i] + chord * np.cos(mid), y0[i] + chord * np.sin(mid)], axis=-1)
        th = th0[i] + k * ds
        return points, np.stack([np.cos(th), np.sin(th)], axis=-1), k.astype(float)

    def eval1(self, s: float) -> tuple[float, float, float, float, float]:
        i = min(max(bisect.bisect_right(self._s0, s) - 1, 0), len(self._s0) - 1)
        ds, k = s - self._s0[i], self._k[i]
        x, y, th = _advance(self._x0[i], self._y0[i], self._th0[i], k, ds)
        return x, y, math.cos(th), math.sin(th), k

    def widths(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.full(np.shape(s), self.w_left), np.full(np.shape(s), self.w_right)

    def widths1(self, s: float) -> tuple[float, float]:
        return self.w_left, self.w_right


def _advance(x: float, y: float, th: float, k: float, ds: float) -> tuple[float, float, float]:
    """Move ds along a circle of curvature k (k = 0: a straight) from (x, y) at heading th."""
    half = 0.5 * k * ds
    chord = ds * (math.sin(half) / half if half != 0.0 else 1.0)
    return x + chord * math.cos(th + half), y + chord * math.sin(th + half), th + k * ds


class _FastCubic:
    """Scalar evaluation of a scipy cubic ``PPoly`` in Python floats, with two derivatives.

    scipy's ``__call__`` costs several microseconds per scalar call; the projection's Newton steps
    need a few such evaluations each, so the hot path does Horner's rule on the same coefficients.
    The tests check it against scipy.
    """

    def __init__(self, pp: PPoly) -> None:
        assert pp.c.shape[0] == 4, "cubic pieces expected"
        n = pp.c.shape[1]
        self._x = pp.x.tolist()
        self._last = n - 1
        # per interval: the coefficients of t^3, t^2, t, 1 for each output dimension
        self._c = np.moveaxis(pp.c.reshape(4, n, -1), 1, 0).tolist()

    def value(self, x: float) -> float:
        """The first output dimension at x."""
        i = min(max(bisect.bisect_right(self._x, x) - 1, 0), self._last)
        t = x - self._x[i]
        (a,), (b,), (c,), (d,) = self._c[i]
        return ((a * t + b) * t + c) * t + d

    def xy_derivatives(self, x: float) -> tuple[float, float, float, float, float, float]:
        """A 2-D curve at x: (x, y, x', y', x'', y'')."""
        i = min(max(bisect.bisect_right(self._x, x) - 1, 0), self._last)
        t = x - self._x[i]
        (ax, ay), (bx, by), (cx, cy), (dx, dy) = self._c[i]
        return (((ax * t + bx) * t + cx) * t + dx, ((ay * t + by) * t + cy) * t + dy,
                (3 * ax * t + 2 * bx) * t + cx, (3 * ay * t + 2 * by) * t + cy,
                6 * ax * t + 2 * bx, 6 * ay * t + 2 * by)


class _SplineGeometry:
    """Periodic cubic spline c(u) through centre-line points (u = chord length), evaluated at u(s)."""

    def __init__(self, points: np.ndarray, w_left: np.ndarray, w_right: np.ndarray) -> None:
        closed = np.vstack([points, points[:1]])
        u = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
        self._curve = CubicSpline(u, closed, bc_type="periodic")
        self._velocity = self._curve.derivative(1)
        self._accel = self._curve.derivative(2)
        # arc length s(u) on a refined grid: Gauss-Legendre per sub-interval of |c'(u)|
        m = _SPLINE_SUBDIVISIONS
        u_grid = np.concatenate(
            [np.linspace(a, b, m, endpoint=False) for a, b in zip(u[:-1], u[1:])] + [u[-1:]])
        mid, half = 0.5 * (u_grid[1:] + u_grid[:-1]), 0.5 * np.diff(u_grid)
        nodes = mid[:, None] + half[:, None] * _GAUSS_NODES[None, :]
        speed = np.linalg.norm(self._velocity(nodes.ravel()), axis=1).reshape(nodes.shape)
        s_grid = np.concatenate([[0.0], np.cumsum(half * (speed @ _GAUSS_WEIGHTS))])
        self.length = float(s_grid[-1])
        self._u_per_s = float(u[-1]) / self.length
        # u(s) = s U/L + g(s) with g periodic: interpolate g by a periodic cubic spline
        self._u_offset = CubicSpline(s_grid, u_grid - s_grid * self._u_per_s, bc_type="periodic")
        self._fast_offset = _FastCubic(self._u_offset)
        self._fast_curve = _FastCubic(self._curve)
        self.knot_s = s_grid[::m]  # arc length at each input point, plus L at the end
        self._w_left = np.append(w_left, w_left[0])
        self._w_right = np.append(w_right, w_right[0])
        self._wl_list, self._wr_list = self._w_left.tolist(), self._w_right.tolist()
        self._knot_list = self.knot_s.tolist()

    def u_of_s(self, s: np.ndarray | float) -> np.ndarray | float:
        return s * self._u_per_s + self._u_offset(s)

    def eval(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        u = self.u_of_s(s)
        d1, d2 = self._velocity(u), self._accel(u)
        speed = np.linalg.norm(d1, axis=-1)
        curvature = (d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]) / speed**3
        return self._curve(u), d1 / speed[..., None], curvature

    def eval1(self, s: float) -> tuple[float, float, float, float, float]:
        u = s * self._u_per_s + self._fast_offset.value(s)
        x, y, dx, dy, ddx, ddy = self._fast_curve.xy_derivatives(u)
        speed = math.hypot(dx, dy)
        return x, y, dx / speed, dy / speed, (dx * ddy - dy * ddx) / speed**3

    def widths(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.interp(s, self.knot_s, self._w_left), np.interp(s, self.knot_s, self._w_right)

    def widths1(self, s: float) -> tuple[float, float]:
        i = min(max(bisect.bisect_right(self._knot_list, s) - 1, 0), len(self._knot_list) - 2)
        f = (s - self._knot_list[i]) / (self._knot_list[i + 1] - self._knot_list[i])
        wl, wr = self._wl_list, self._wr_list
        return wl[i] + f * (wl[i + 1] - wl[i]), wr[i] + f * (wr[i + 1] - wr[i])


# --------------------------------------------------------------------------------------------
# The track
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Track:
    """A closed race track: centre line c(s), s in [0, length), with half widths w_left(s), w_right(s).

    Build one with a ``from_*`` constructor. Every method accepts an arc length outside [0, length)
    and wraps it modulo the length; scalar arguments give floats / (2,) arrays, arrays of M arc
    lengths give arrays stacked on axis 0.
    """

    name: str
    """Human-readable name (the file stem or the ``name`` field of a segment file)."""
    _geometry: _SegmentGeometry | _SplineGeometry = field(repr=False)
    """Internal: the segment or spline back end (use the ``from_*`` constructors)."""
    length: float = field(init=False)
    """Lap length in metres (arc length of the closed centre line)."""
    # lookup table for the projection's first guess, built once: s_k = k L/n, points c(s_k) as
    # (n, 2) and complex, a k-d tree over them, and the index offsets of the hint window
    _s_table: np.ndarray = field(init=False, repr=False)
    _p_table: np.ndarray = field(init=False, repr=False)
    _z_table: np.ndarray = field(init=False, repr=False)
    _tree: KDTree = field(init=False, repr=False)
    _window: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        length = float(self._geometry.length)
        n = max(256, math.ceil(length / _TABLE_SPACING))
        s_table = np.arange(n) * (length / n)
        p_table = self._geometry.eval(s_table)[0]
        half = min(math.ceil(_HINT_WINDOW / (length / n)), n // 2)
        for name, value in (("length", length), ("_s_table", s_table), ("_p_table", p_table),
                            ("_z_table", p_table @ np.array([1.0, 1.0j])), ("_tree", KDTree(p_table)),
                            ("_window", np.arange(-half, half + 1))):
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            object.__setattr__(self, name, value)

    # ---- constructors ------------------------------------------------------------------------

    @classmethod
    def from_segments(
        cls,
        segments: Iterable[Segment],
        half_width: float | tuple[float, float],
        *,
        name: str = "segments",
        start: tuple[float, float] = (0.0, 0.0),
        heading: float = 0.0,
        close: bool = True,
        close_tol: float = 1e-3,
    ) -> Track:
        """A track from straights and arcs, starting at ``start`` with heading ``heading`` (rad).

        ``half_width`` is one number or ``(w_left, w_right)``. With ``close=True`` a final straight
        from the end back to the start is appended; the end must then lie on the start's line of
        travel, behind it, at the start heading (mod 2 pi), each within ``close_tol`` (m; rad);
        otherwise a ``TrackFileError`` says how far off it is. With ``close=False`` the segments
        are used as given (a gap then shows as a jump at s = 0).
        """
        segments = list(segments)
        if not segments:
            raise TrackFileError("no segments", "at least one Segment")
        for i, seg in enumerate(segments, start=1):
            if not isinstance(seg, Segment):
                raise TypeError(f"segment {i} is {type(seg).__name__}; expected a Segment")
        w_left, w_right = _pair_of_widths(half_width)
        geometry = _SegmentGeometry(segments, start, heading, w_left, w_right)
        if close:
            gap = _closing_gap(geometry.end, start, heading)
            if gap.side > close_tol or gap.heading > close_tol or gap.along < -close_tol:
                raise TrackFileError(
                    f"the segment list does not close: its end {_fmt_xy(geometry.end[:2])} is "
                    f"{gap.side:.4g} m beside the start line, {-min(gap.along, 0.0):.4g} m past "
                    f"the start, and its heading is {math.degrees(gap.heading):.4g} deg off",
                    f"an end on the line through the start {_fmt_xy(start)} at heading "
                    f"{math.degrees(heading):.4g} deg, behind it, within close_tol={close_tol:g}; "
                    "add or adjust a segment, or set close = false",
                    field="close",
                )
            if gap.along > close_tol:
                segments.append(Segment(gap.along))
                geometry = _SegmentGeometry(segments, start, heading, w_left, w_right)
        return cls(name=name, _geometry=geometry)

    @classmethod
    def from_segment_file(cls, path: str | Path) -> Track:
        """A track from a TOML segment list.

        Fields: ``name`` (default: the file stem); ``half_width`` or both ``half_width_left`` and
        ``half_width_right``; ``close`` (default true); ``close_tol`` (default 1e-3); ``start``
        ([x, y], default [0, 0]); ``heading_deg`` (default 0); and ``[[segment]]`` tables with
        ``length`` (m) and, for an arc, ``radius`` (signed, + turns left), where an arc may give
        ``angle_deg`` (> 0) instead of ``length``. Errors name the field as ``segment[i].key``,
        counting segments from 1 in file order, and its line.
        """
        path = Path(path)
        text = path.read_text(encoding="utf-8")
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            match = re.search(r"line (\d+)", str(err))
            raise TrackFileError(f"TOML syntax error: {err}", "valid TOML (https://toml.io)",
                                 file=path, line=int(match.group(1)) if match else None) from None
        return _segments_from_toml(cls, path, text, data)

    @classmethod
    def from_csv(cls, path: str | Path) -> Track:
        """A track from an F1TENTH / TUM centre-line CSV; the loop closes implicitly.

        Rows are ``x_m, y_m, w_tr_right_m, w_tr_left_m`` (comma-separated, metres); a comment line
        naming these columns may reorder them, other ``#`` lines and blank lines are skipped. A
        last row repeating the first is dropped.
        """
        path = Path(path)
        points, w_right, w_left = _read_centreline_csv(path)
        geometry = _SplineGeometry(points, w_left, w_right)
        return cls(name=path.stem, _geometry=geometry)

    @classmethod
    def from_file(cls, path: str | Path) -> Track:
        """A track from a file, by suffix: ``.toml`` = segment list, ``.csv`` = centre line."""
        path = Path(path)
        suffix = path.suffix.lower()
        if suffix == ".toml":
            return cls.from_segment_file(path)
        if suffix == ".csv":
            return cls.from_csv(path)
        known = ", ".join(f"{k} ({v})" for k, v in _SUFFIXES.items())
        raise TrackFileError(f"unknown track file suffix {path.suffix or '(none)'!r}",
                             f"one of {known}", file=path)

    @classmethod
    def from_name(cls, name_or_path: str | Path) -> Track:
        """A shipped track by name (see ``available_tracks()``, e.g. "ucb", "upenn") or a file path."""
        tracks = available_tracks()
        key = str(name_or_path)
        if not isinstance(name_or_path, Path) and key in tracks:
            return cls.from_file(tracks[key])
        path = Path(name_or_path)
        if path.is_file():
            return cls.from_file(path)
        if path.suffix.lower() in _SUFFIXES or len(path.parts) > 1:
            raise FileNotFoundError(f"{path}: no such track file")
        raise TrackFileError(
            f"unknown track {key!r}",
            f"one of {', '.join(sorted(tracks)) or '(none found)'} (files in {TRACKS_DIR}) "
            f"or a path to a {'/'.join(_SUFFIXES)} file",
        )

    # ---- evaluation --------------------------------------------------------------------------

    def _wrap(self, s: Any) -> Any:
        """s mod length, in [0, length) (np.mod can round up to length itself)."""
        if isinstance(s, (float, int)):
            s = float(s) % self.length
            return 0.0 if s >= self.length else s
        s = np.mod(np.asarray(s, dtype=float), self.length)
        return np.where(s >= self.length, 0.0, s)

    def point(self, s: float | np.ndarray) -> np.ndarray:
        """Centre-line point c(s): shape (2,) for a scalar, (M, 2) for M arc lengths."""
        if _is_scalar(s):
            x, y = self._geometry.eval1(self._wrap(float(s)))[:2]
            return np.array([x, y])
        return self._geometry.eval(self._wrap(s))[0]

    def frame(self, s: float | np.ndarray) -> Frame:
        """Point, unit tangent, left normal, curvature and half widths at s."""
        if _is_scalar(s):
            s = self._wrap(float(s))
            x, y, tx, ty, k = self._geometry.eval1(s)
            wl, wr = self._geometry.widths1(s)
            return Frame(np.array([x, y]), np.array([tx, ty]), np.array([-ty, tx]), k, wl, wr)
        s = self._wrap(s)
        p, t, k = self._geometry.eval(s)
        wl, wr = self._geometry.widths(s)
        return Frame(p, t, np.stack([-t[..., 1], t[..., 0]], axis=-1), k, wl, wr)

    def curvature(self, s: float | np.ndarray) -> float | np.ndarray:
        """Signed curvature kappa(s) (1/m, + turning left)."""
        if _is_scalar(s):
            return self._geometry.eval1(self._wrap(float(s)))[4]
        return self._geometry.eval(self._wrap(s))[2]

    def half_widths(self, s: float | np.ndarray) -> tuple[Any, Any]:
        """(w_left(s), w_right(s)) in metres."""
        if _is_scalar(s):
            return self._geometry.widths1(self._wrap(float(s)))
        return self._geometry.widths(self._wrap(s))

    def lift(self, s: float | np.ndarray, lateral: float | np.ndarray) -> np.ndarray:
        """Frenet to Cartesian: c(s) + lateral * n(s)."""
        if _is_scalar(s) and _is_scalar(lateral):
            x, y, tx, ty, _ = self._geometry.eval1(self._wrap(float(s)))
            return np.array([x - lateral * ty, y + lateral * tx])
        s, lateral = np.broadcast_arrays(np.asarray(s, dtype=float), np.asarray(lateral, dtype=float))
        p, t, _ = self._geometry.eval(self._wrap(s))
        return p + lateral[..., None] * np.stack([-t[..., 1], t[..., 0]], axis=-1)

    def project(self, p: np.ndarray, s_hint: float | np.ndarray | None = None) -> Projection:
        """Closest centre-line point to p: its arc length s and the signed lateral offset.

        Without ``s_hint`` the whole lap is searched (k-d tree over a 5 cm table); with it, only
        arc lengths within 2 m of the hint (wrapping over the lap end), which is what a controller
        warm-started from the last step needs. Either way a few safeguarded Newton steps on
        t(s) . (p - c(s)) = 0 refine the table point: s <- s + t.(p - c) / (1 - kappa * lateral).
        p of shape (M, 2) gives arrays.
        """
        p = np.asarray(p, dtype=float)
        if p.shape == (2,):
            px, py = float(p[0]), float(p[1])
            if not (math.isfinite(px) and math.isfinite(py)):
                raise ValueError(f"p = {p}; expected a finite point (x, y) in metres")
            return self._project1(px, py, s_hint)
        if p.ndim != 2 or p.shape[1] != 2:
            raise ValueError(f"p has shape {p.shape}; expected (2,) or (M, 2)")
        if not np.all(np.isfinite(p)):
            raise ValueError("p has non-finite entries; expected finite points (x, y) in metres")
        s = self._initial_s(p, s_hint)
        h = self.length / len(self._s_table)
        for _ in range(12):
            c, t, k = self._geometry.eval(s)
            d = p - c
            along = np.einsum("ij,ij->i", t, d)
            lateral = t[:, 0] * d[:, 1] - t[:, 1] * d[:, 0]
            denom = 1.0 - k * lateral
            step = np.clip(np.where(denom > 0.1, along / np.maximum(denom, 0.1), along), -h, h)
            s = self._wrap(s + step)
            if np.max(np.abs(step)) < 1e-9:
                break
        c, t, _ = self._geometry.eval(s)
        d = p - c
        return Projection(s, t[:, 0] * d[:, 1] - t[:, 1] * d[:, 0])

    def _initial_s(self, p: np.ndarray, s_hint: Any) -> np.ndarray:
        """Arc length of the nearest table point (within the hint window if a hint is given)."""
        if s_hint is None:
            return self._s_table[self._tree.query(p)[1]]
        n = len(self._s_table)
        centre = np.rint(self._wrap(np.broadcast_to(np.asarray(s_hint, dtype=float), (len(p),)))
                         / (self.length / n)).astype(int)
        idx = (centre[:, None] + self._window[None, :]) % n
        d2 = np.sum((self._p_table[idx] - p[:, None, :]) ** 2, axis=-1)
        return self._s_table[idx[np.arange(len(p)), np.argmin(d2, axis=1)]]

    def _project1(self, px: float, py: float, s_hint: float | None) -> Projection:
        """Scalar projection in Python floats (the per-control-step hot path)."""
        n = len(self._s_table)
        h = self.length / n
        if s_hint is None:
            k = int(self._tree.query((px, py))[1])
        else:
            half = len(self._window) // 2
            j = round(self._wrap(float(s_hint)) / h)
            near = self._z_table[j - half:j + half + 1] if half <= j < n - half else np.take(
                self._z_table, range(j - half, j + half + 1), mode="wrap")
            k = (j - half + int(np.argmin(np.abs(near - complex(px, py))))) % n
        s = k * h
        eval1 = self._geometry.eval1
        for _ in range(12):
            x, y, tx, ty, kappa = eval1(s)
            dx, dy = px - x, py - y
            along, lateral = tx * dx + ty * dy, tx * dy - ty * dx
            denom = 1.0 - kappa * lateral
            step = along / denom if denom > 0.1 else along  # past the centre of curvature: descend
            step = min(max(step, -h), h)
            s = self._wrap(s + step)
            if abs(step) < 1e-9:  # quadratic convergence: the error left is ~1e-18 m
                break
        x, y, tx, ty, _ = eval1(s)
        return Projection(s, tx * (py - y) - ty * (px - x))

    # ---- derived quantities ------------------------------------------------------------------

    def borders(self, n: int = 400) -> tuple[np.ndarray, np.ndarray]:
        """(left, right) border polylines, each (n, 2), at n equally spaced arc lengths from 0."""
        s = np.arange(_check_count(n)) * (self.length / n)
        w_left, w_right = self._geometry.widths(s)
        return self.lift(s, w_left), self.lift(s, -w_right)

    def centre_line(self, n: int = 400) -> np.ndarray:
        """Centre-line polyline (n, 2) at n equally spaced arc lengths from 0 (the loop is implicit)."""
        return self.point(np.arange(_check_count(n)) * (self.length / n))

    def reference(self, s0: float, v_ref: float, dt: float, horizon: int) -> np.ndarray:
        """Reference positions r_k = c(s0 + (k+1) v_ref dt), k = 0..horizon-1, shape (horizon, 2)."""
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon {horizon!r}; expected a whole number of steps >= 1")
        if not dt > 0:
            raise ValueError(f"dt {dt!r} s; expected a time step > 0")
        return self.point(s0 + np.arange(1, int(horizon) + 1) * (v_ref * dt))

    def half_planes(self, positions: np.ndarray, margin: float,
                    s_hint: float | None = None) -> HalfPlanes:
        """Border constraints for the horizon (Liniger 2015), linearised at nominal positions.

        Each nominal position p_k (row of ``positions``, shape (H, 2)) is projected to c_k with
        left normal n_k; the constraint on the next iterate is
        -(w_right - margin) <= n_k . (p - c_k) <= w_left - margin. With ``s_hint`` (the car's arc
        length) the rows are taken as a trajectory: row k is searched near the previous row's arc
        length plus its progress t_{k-1} . (p_k - p_{k-1}); without it each row is searched globally.
        """
        positions = np.asarray(positions, dtype=float)
        if positions.ndim != 2 or positions.shape[1] != 2:
            raise ValueError(f"positions has shape {positions.shape}; expected (H, 2)")
        if not (math.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin {margin!r} m; expected a finite margin >= 0 (the car's half width)")
        rows = len(positions)
        normal, centre = np.empty((rows, 2)), np.empty(rows)
        w_left, w_right = np.empty(rows), np.empty(rows)
        hint, previous, tangent = s_hint, None, (0.0, 0.0)
        for k, (px, py) in enumerate(positions.tolist()):
            if hint is not None and previous is not None:
                hint += tangent[0] * (px - previous[0]) + tangent[1] * (py - previous[1])
            s = self._project1(px, py, hint).s
            x, y, tx, ty, _ = self._geometry.eval1(s)
            normal[k] = (-ty, tx)
            centre[k] = tx * y - ty * x
            w_left[k], w_right[k] = self._geometry.widths1(s)
            if hint is not None:
                hint, previous, tangent = s, (px, py), (tx, ty)
        if np.any(w_left + w_right < 2 * margin):
            raise ValueError(f"margin {margin:g} m leaves no room between the borders; expected a "
                             f"margin <= {np.min(w_left + w_right) / 2:g} m (half the track width)")
        return HalfPlanes(normal, centre - (w_right - margin), centre + (w_left - margin))

    def is_outside(self, p: np.ndarray, s_hint: float | None = None) -> bool | np.ndarray:
        """Crash test: the point's lateral offset is beyond the half width on its side."""
        proj = self.project(p, s_hint)
        w_left, w_right = self.half_widths(proj.s)
        outside = (proj.lateral > w_left) | (-proj.lateral > w_right)
        return bool(outside) if np.ndim(outside) == 0 else outside

    def wrap_delta(self, s1: float | np.ndarray, s0: float | np.ndarray) -> float | np.ndarray:
        """Signed progress s1 - s0, wrapped into (-length/2, length/2]."""
        d = np.mod(np.asarray(s1, dtype=float) - np.asarray(s0, dtype=float), self.length)
        d = np.where(d > self.length / 2, d - self.length, d)
        return float(d) if d.ndim == 0 else d


def available_tracks() -> dict[str, Path]:
    """Shipped tracks: name (file stem) -> file in ``TRACKS_DIR`` (a .toml wins over a .csv)."""
    found: dict[str, Path] = {}
    for suffix in _SUFFIXES:
        for path in sorted(TRACKS_DIR.glob(f"*{suffix}")):
            found.setdefault(path.stem, path)
    return dict(sorted(found.items()))


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def _is_scalar(x: Any) -> bool:
    return np.ndim(x) == 0


def _check_count(n: int) -> int:
    if int(n) != n or n < 3:
        raise ValueError(f"n = {n!r}; expected a whole number of points >= 3")
    return int(n)


def _fmt_xy(p: Sequence[float]) -> str:
    return f"({p[0]:.6g}, {p[1]:.6g})"


def _pair_of_widths(half_width: float | tuple[float, float]) -> tuple[float, float]:
    pair = (half_width, half_width) if np.ndim(half_width) == 0 else tuple(half_width)
    if len(pair) != 2 or not all(math.isfinite(w) and w > 0 for w in pair):
        raise ValueError(f"half_width {half_width!r}; expected a number > 0 or a pair "
                         "(w_left, w_right) of numbers > 0, in metres")
    return float(pair[0]), float(pair[1])


@dataclass(frozen=True)
class _Gap:
    along: float
    """Distance from the end forward to the start along the start heading (m)."""
    side: float
    """Distance of the end from the start's line of travel (m)."""
    heading: float
    """|heading error| mod 2 pi (rad)."""


def _closing_gap(end: tuple[float, float, float], start: tuple[float, float], heading: float) -> _Gap:
    x, y, th = end
    gx, gy = start[0] - x, start[1] - y
    c, s = math.cos(heading), math.sin(heading)
    dth = math.remainder(th - heading, 2 * math.pi)
    return _Gap(along=c * gx + s * gy, side=abs(c * gy - s * gx), heading=abs(dth))


def _read_centreline_csv(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (N, 2), w_right (N,), w_left (N,) from an F1TENTH / TUM CSV, with located errors."""
    columns: tuple[str, ...] = _CSV_COLUMNS
    header_line: int | None = None
    rows: list[tuple[int, list[float]]] = []
    with path.open(encoding="utf-8") as f:
        for number, raw in enumerate(f, start=1):
            line = raw.strip()
            if not line:
                continue
            if line.startswith("#"):
                names = tuple(name.strip() for name in line.lstrip("#").split(","))
                if not rows and header_line is None and ("x_m" in names or "y_m" in names):
                    missing = [c for c in _CSV_COLUMNS if c not in names]
                    if missing:
                        raise TrackFileError(f"missing column {', '.join(missing)}",
                                             f"the header {_CSV_HEADER!r}", file=path,
                                             line=number, field="header")
                    columns, header_line = names, number
                continue
            cells = [c.strip() for c in line.split(",")]
            if len(cells) != len(columns):
                raise TrackFileError(f"{len(cells)} columns", f"{len(columns)} columns "
                                     f"({', '.join(columns)}), comma-separated", file=path,
                                     line=number)
            values = []
            for name, cell in zip(columns, cells):
                try:
                    value = float(cell)
                except ValueError:
                    value = math.nan
                if not math.isfinite(value):
                    raise TrackFileError(f"{cell!r} is not a finite number",
                                         "a decimal number in metres", file=path, line=number,
                                         field=name)
                if name.startswith("w_") and value <= 0:
                    raise TrackFileError(f"half width {cell} is not positive",
                                         "a half width > 0 in metres", file=path, line=number,
                                         field=name)
                values.append(value)
            rows.append((number, values))
    if len(rows) >= 2 and rows[-1][1][:2] == rows[0][1][:2]:
        rows.pop()  # an explicitly closed loop: the last row repeats the first
    if len(rows) < _MIN_CSV_POINTS:
        raise TrackFileError(f"{len(rows)} centre-line points",
                             f"at least {_MIN_CSV_POINTS} rows of {', '.join(columns)}", file=path)
    table = np.array([values for _, values in rows])
    index = {name: i for i, name in enumerate(columns)}
    points = table[:, [index["x_m"], index["y_m"]]]
    step = np.linalg.norm(np.diff(points, axis=0, append=points[:1]), axis=1)
    if np.any(step == 0):
        i = int(np.argmax(step == 0))
        raise TrackFileError("the point repeats the previous one" if i + 1 < len(rows) else
                             "the last point repeats the first", "distinct consecutive points",
                             file=path, line=rows[(i + 1) % len(rows)][0])
    return points, table[:, index["w_tr_right_m"]], table[:, index["w_tr_left_m"]]


_TOML_TOP_KEYS = ("name", "half_width", "half_width_left", "half_width_right", "close",
                  "close_tol", "start", "heading_deg", "segment")
_TOML_SEGMENT_KEYS = ("length", "radius", "angle_deg")


def _segments_from_toml(cls: type[Track], path: Path, text: str, data: dict) -> Track:
    lines = text.splitlines()
    headers = [i + 1 for i, line in enumerate(lines) if re.match(r"\s*\[\[\s*segment\s*\]\]", line)]

    def line_of(key: str, segment: int | None = None) -> int | None:
        """Line of `key = ...` at the top level or inside the given [[segment]] (1-based)."""
        if segment is None:
            first, last = 0, headers[0] - 1 if headers else len(lines)
        else:
            if segment > len(headers):
                return None
            first = headers[segment - 1]
            last = headers[segment] - 1 if segment < len(headers) else len(lines)
        for i in range(first, last):
            if re.match(rf"\s*{re.escape(key)}\s*=", lines[i]):
                return i + 1
        return headers[segment - 1] if segment is not None else None

    def error(key: str, what: str, expected: str, segment: int | None = None) -> TrackFileError:
        name = key if segment is None else f"segment[{segment}].{key}"
        return TrackFileError(what, expected, file=path, line=line_of(key, segment), field=name)

    def number(table: dict, key: str, expected: str, segment: int | None = None) -> float:
        value = table[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise error(key, f"{value!r} is not a number", expected, segment)
        return float(value)

    for key in data:
        if key not in _TOML_TOP_KEYS:
            raise error(key, "unknown field", f"one of {', '.join(_TOML_TOP_KEYS)}")

    name = data.get("name", path.stem)
    if not isinstance(name, str):
        raise error("name", f"{name!r} is not a string", "a track name in quotes")
    if "half_width" in data:
        if "half_width_left" in data or "half_width_right" in data:
            raise error("half_width", "given together with half_width_left/right",
                        "either half_width or both half_width_left and half_width_right")
        widths = [("half_width", "half_width")]
    else:
        widths = [("half_width_left", "half_width_left"), ("half_width_right", "half_width_right")]
    half: list[float] = []
    for key, _ in widths:
        if key not in data:
            raise error(key, "missing", "half_width = <metres> (or half_width_left and "
                        "half_width_right)")
        w = number(data, key, "a half width > 0 in metres")
        if w <= 0:
            raise error(key, f"half width {w:g} is not positive", "a half width > 0 in metres")
        half.append(w)
    half_width = (half[0], half[0]) if len(half) == 1 else (half[0], half[1])

    close = data.get("close", True)
    if not isinstance(close, bool):
        raise error("close", f"{close!r} is not a boolean", "close = true or close = false")
    close_tol = number(data, "close_tol", "a tolerance > 0 in metres") if "close_tol" in data else 1e-3
    if close_tol <= 0:
        raise error("close_tol", f"{close_tol:g} is not positive", "a tolerance > 0 in metres")
    start = data.get("start", [0.0, 0.0])
    if (not isinstance(start, list) or len(start) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in start)):
        raise error("start", f"{start!r} is not a point", "start = [x, y] in metres")
    heading = math.radians(number(data, "heading_deg", "a heading in degrees")
                           if "heading_deg" in data else 0.0)

    tables = data.get("segment", [])
    if not isinstance(tables, list) or not tables:
        raise TrackFileError("no segments", "at least one [[segment]] table with a length "
                             "(and a radius for an arc)", file=path, field="segment")
    segments = []
    for i, table in enumerate(tables, start=1):
        for key in table:
            if key not in _TOML_SEGMENT_KEYS:
                raise error(key, "unknown field", f"one of {', '.join(_TOML_SEGMENT_KEYS)}", i)
        radius = None
        if "radius" in table:
            radius = number(table, "radius", "a signed radius in metres (+ turns left)", i)
            if radius == 0:
                raise error("radius", "a zero radius", "a non-zero signed radius in metres "
                            "(+ turns left), or no radius for a straight", i)
        if "length" in table and "angle_deg" in table:
            raise error("angle_deg", "given together with length", "either length or angle_deg", i)
        if "angle_deg" in table:
            if radius is None:
                raise error("angle_deg", "an angle for a straight", "a radius with angle_deg, or "
                            "a length for a straight", i)
            angle = number(table, "angle_deg", "an angle > 0 in degrees", i)
            if angle <= 0:
                raise error("angle_deg", f"angle {angle:g} is not positive", "an angle > 0 in "
                            "degrees (the sign of radius gives the turn direction)", i)
            length = abs(radius) * math.radians(angle)
        elif "length" in table:
            length = number(table, "length", "a length > 0 in metres", i)
            if length <= 0:
                raise error("length", f"length {length:g} is not positive",
                            "a length > 0 in metres", i)
        else:
            raise error("length", "missing", "length = <metres> (or angle_deg for an arc)", i)
        segments.append(Segment(length, radius))
    try:
        return cls.from_segments(segments, half_width, name=name, start=(start[0], start[1]),
                                 heading=heading, close=close, close_tol=close_tol)
    except TrackFileError as err:
        raise TrackFileError(err.what, err.expected, file=path, line=line_of("close"),
                             field=err.field) from None
