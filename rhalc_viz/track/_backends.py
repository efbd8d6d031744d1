"""The centre-line back ends of ``Track``: a chain of straights and arcs, and a periodic spline.

Each gives, for s already wrapped into [0, L):

- ``eval(s: (M,))`` -> points (M, 2), unit tangents (M, 2), curvature (M,);
- ``eval1(s: float)`` -> (x, y, tx, ty, kappa) in Python floats (the fast scalar path);
- ``widths(s: (M,))`` -> (w_left, w_right) arrays; ``widths1(s)`` -> floats.

The spline (docs/modelling.md, "The track") is a periodic interpolating cubic c(u) through the points in the
chord-length parameter u, re-parameterised by arc length through a tabulated u(s) (Gauss-Legendre
quadrature of |c'(u)|, interpolated by a periodic cubic spline); widths are linear in s.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.interpolate import CubicSpline, PPoly

from .formats import Segment

_SPLINE_SUBDIVISIONS = 16  # sub-intervals per spline knot interval for the arc-length table
_GAUSS_NODES, _GAUSS_WEIGHTS = np.polynomial.legendre.leggauss(5)


@dataclass(frozen=True)
class Gap:
    """How far the end of a segment chain is from closing onto its start."""

    along: float
    """Distance from the end forward to the start along the start heading (m)."""
    side: float
    """Distance of the end from the start's line of travel (m)."""
    heading: float
    """|heading error| mod 2 pi (rad)."""


class SegmentGeometry:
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
        self.start, self.heading = (float(start[0]), float(start[1])), float(heading)

    def gap(self) -> Gap:
        """The gap from the end of the chain back to its start (zero for a closed chain)."""
        x, y, th = self.end
        gx, gy = self.start[0] - x, self.start[1] - y
        c, s = math.cos(self.heading), math.sin(self.heading)
        dth = math.remainder(th - self.heading, 2 * math.pi)
        return Gap(along=c * gx + s * gy, side=abs(c * gy - s * gx), heading=abs(dth))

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

    def kernel_arrays(self) -> tuple:
        """The arrays of `TrackArrays` that describe this back end (the spline's empty)."""
        s0, x0, y0, th0, kap = self._arrays
        ends = np.array([0.0, self.length])
        return (0, np.stack([s0, x0, y0, th0, kap]), np.zeros(0), np.zeros((0, 4)), np.zeros(0), np.zeros((0, 4, 2)),
                0.0, ends, np.full(2, float(self.w_left)), np.full(2, float(self.w_right)))


def _advance(x: float, y: float, th: float, k: float, ds: float) -> tuple[float, float, float]:
    """Move ds along a circle of curvature k (k = 0: a straight) from (x, y) at heading th."""
    half = 0.5 * k * ds
    chord = ds * (math.sin(half) / half if half != 0.0 else 1.0)
    return x + chord * math.cos(th + half), y + chord * math.sin(th + half), th + k * ds


class FastCubic:
    """Scalar evaluation of a scipy cubic ``PPoly`` in Python floats, with two derivatives.

    scipy's ``__call__`` costs several microseconds per scalar call; the projection's Newton steps
    need a few such evaluations each, so the hot path does Horner's rule on the same coefficients.
    The tests check it against scipy.
    """

    def __init__(self, pp: PPoly) -> None:
        assert pp.c.shape[0] == 4, "cubic pieces expected"
        n = pp.c.shape[1]
        self.breaks = np.ascontiguousarray(pp.x, dtype=float)
        # per interval: the coefficients of t^3, t^2, t, 1 for each output dimension
        self.coefficients = np.ascontiguousarray(np.moveaxis(pp.c.reshape(4, n, -1), 1, 0), dtype=float)
        """(pieces, 4, dims)."""
        self._x = self.breaks.tolist()
        self._last = n - 1
        self._c = self.coefficients.tolist()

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


class SplineGeometry:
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
        self._fast_offset = FastCubic(self._u_offset)
        self._fast_curve = FastCubic(self._curve)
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

    def kernel_arrays(self) -> tuple:
        """The arrays of `TrackArrays` that describe this back end (the segments' empty)."""
        off, cur = self._fast_offset, self._fast_curve
        return (1, np.zeros((5, 0)), off.breaks, off.coefficients[:, :, 0].copy(), cur.breaks, cur.coefficients,
                self._u_per_s, self.knot_s, self._w_left, self._w_right)
