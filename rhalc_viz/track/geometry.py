"""Race tracks: a closed centre line parameterised by arc length, with left and right half widths.

Conventions. Arc length s lies in [0, length) and wraps modulo the length. The lateral offset of a
point is positive to the LEFT of the direction of travel; the unit normal n(s) is the tangent
t(s) turned by +90 degrees. A point of the track at (s, lateral) is c(s) + lateral * n(s).

Two sources (docs/modelling.md, "The track"), read by ``formats``:

- a list of straights and circular arcs (signed radius, + turns left), closed by a final straight,
  like the Berkeley LMPC track specification; evaluated analytically (an arc's curvature is 1/r
  exactly);
- an F1TENTH / TUM centre-line CSV (``# x_m, y_m, w_tr_right_m, w_tr_left_m``, loop closed
  implicitly): a periodic cubic spline re-parameterised by arc length (``_backends``).

The hot paths (``point``, ``frame``, ``project`` with a hint; called a few times per control step)
evaluate scalars in plain Python floats; array arguments go through numpy and scipy. The compiled
controller asks the same of ``kernel_arrays`` (rhalc_viz/control/_kernels.py).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, NamedTuple, Sequence

import numpy as np
from scipy.spatial import KDTree

from . import formats
from ._backends import SegmentGeometry, SplineGeometry
from .formats import Segment, TrackFileError

__all__ = ["Frame", "HalfPlanes", "Projection", "Track", "TrackArrays"]

_TABLE_SPACING = 0.05  # m, lookup table for the projection's initial guess
_HINT_WINDOW = 2.0  # m either side of s_hint searched by `project`; > 0.4 m a car moves per step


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

    @classmethod
    def at(cls, normal: np.ndarray, centre: np.ndarray, w_left: np.ndarray, w_right: np.ndarray,
           margin: float) -> "HalfPlanes":
        """The rows of projections with left normals `normal`, n_k . c_k = `centre` and half widths
        `w_left`, `w_right`, each border moved in by `margin`."""
        if not (math.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin {margin!r} m; expected a finite margin >= 0 (the car's half width)")
        if np.any(w_left + w_right < 2 * margin):
            raise ValueError(f"margin {margin:g} m leaves no room between the borders; expected a "
                             f"margin <= {np.min(w_left + w_right) / 2:g} m (half the track width)")
        return cls(normal, centre - (w_right - margin), centre + (w_left - margin))

    def tightened(self, by: np.ndarray) -> "HalfPlanes":
        """Both borders of row k moved inwards by by[k] >= 0, at most to the middle of the row."""
        by = np.minimum(np.asarray(by, dtype=float), 0.5 * (self.upper - self.lower))
        if np.any(~(by >= 0)):
            raise ValueError(f"tightening must be finite and >= 0, got {by}")
        return HalfPlanes(self.normal, self.lower + by, self.upper - by)


class TrackArrays(NamedTuple):
    """A track as arrays for compiled code (`Track.kernel_arrays`; the controller's starts in
    rhalc_viz/control/_kernels.py evaluate, project and bound by them as `Track` does)."""

    kind: int
    """0: straights and arcs (`segments`), 1: the spline (the `offset_*`, `curve_*` arrays); the
    other back end's arrays are empty."""
    segments: np.ndarray
    """(5, n) each segment's start arc length, x, y, heading and curvature."""
    offset_breaks: np.ndarray
    """The spline: breakpoints of u(s) - s U / L, a periodic cubic in s ..."""
    offset_coefficients: np.ndarray
    """... (pieces, 4): the coefficients of t^3, t^2, t, 1 on each piece;"""
    curve_breaks: np.ndarray
    """breakpoints of the centre line c(u) ..."""
    curve_coefficients: np.ndarray
    """... (pieces, 4, 2);"""
    u_per_s: float
    """U / L."""
    width_knots: np.ndarray
    """Arc lengths at which the half widths are given (linear between them) ..."""
    w_left: np.ndarray
    w_right: np.ndarray
    length: float
    s_table: np.ndarray
    """(n,) the projection's table of arc lengths k L / n ..."""
    p_table: np.ndarray
    """... (n, 2) and their points;"""
    half_window: int
    """table entries searched either side of a hint."""


@dataclass(frozen=True, eq=False)
class Track:
    """A closed race track: centre line c(s), s in [0, length), with half widths w_left(s), w_right(s).

    Build one with a ``from_*`` constructor. Every method accepts an arc length outside [0, length)
    and wraps it modulo the length; scalar arguments give floats / (2,) arrays, arrays of M arc
    lengths give arrays stacked on axis 0.
    """

    name: str
    """Human-readable name (the file stem or the ``name`` field of a segment file)."""
    _geometry: SegmentGeometry | SplineGeometry = field(repr=False)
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
        geometry = SegmentGeometry(segments, start, heading, w_left, w_right)
        if close:
            gap = geometry.gap()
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
                geometry = SegmentGeometry(segments, start, heading, w_left, w_right)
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
        spec = formats.read_segment_file(path)
        try:
            return cls.from_segments(spec.segments, spec.half_width, name=spec.name, start=spec.start,
                                     heading=spec.heading, close=spec.close, close_tol=spec.close_tol)
        except TrackFileError as err:
            raise TrackFileError(err.what, err.expected, file=path, line=spec.close_line,
                                 field=err.field) from None

    @classmethod
    def from_csv(cls, path: str | Path) -> Track:
        """A track from an F1TENTH / TUM centre-line CSV; the loop closes implicitly.

        Rows are ``x_m, y_m, w_tr_right_m, w_tr_left_m`` (comma-separated, metres); a comment line
        naming these columns may reorder them, other ``#`` lines and blank lines are skipped. A
        last row repeating the first is dropped.
        """
        path = Path(path)
        line = formats.read_centreline_csv(path)
        return cls(name=path.stem, _geometry=SplineGeometry(line.points, line.w_left, line.w_right))

    @classmethod
    def from_file(cls, path: str | Path) -> Track:
        """A track from a file, by suffix: ``.toml`` = segment list, ``.csv`` = centre line."""
        path = Path(path)
        if formats.check_suffix(path) == ".toml":
            return cls.from_segment_file(path)
        return cls.from_csv(path)

    @classmethod
    def from_name(cls, name_or_path: str | Path) -> Track:
        """A shipped track by name (see ``available_tracks()``, e.g. "ucb", "upenn") or a file path."""
        return cls.from_file(formats.resolve_track(name_or_path))

    @functools.cached_property
    def kernel_arrays(self) -> TrackArrays:
        """The track as arrays for compiled code (`TrackArrays`)."""
        kind, *arrays = self._geometry.kernel_arrays()
        arrays += [self.length, self._s_table, self._p_table]
        return TrackArrays(kind, *(np.ascontiguousarray(a, dtype=float) if isinstance(a, np.ndarray) else a
                                   for a in arrays), len(self._window) // 2)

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
        return HalfPlanes.at(normal, centre, w_left, w_right, margin)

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
