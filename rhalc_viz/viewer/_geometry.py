"""Pure-numpy drawing helpers of the viewer: polylines, ellipses, half-plane segments, colours.

Nothing here imports viser, so the shapes can be tested on their own.
"""

from __future__ import annotations

import math

import numpy as np

from ..sim.scenarios import PHASE_COLOURS

OTHER_COLOUR = (90, 90, 90)


def phase_colour(phase: str) -> tuple[int, int, int]:
    """The trail colour of a phase (`PHASE_COLOURS`) as 8-bit RGB."""
    hex_colour = PHASE_COLOURS.get(phase)
    return OTHER_COLOUR if hex_colour is None else tuple(int(hex_colour[i:i + 2], 16) for i in (1, 3, 5))


def lift(points_xy: np.ndarray, z: float = 0.0) -> np.ndarray:
    """(N, 2) ground points -> (N, 3) at height z."""
    p = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    return np.column_stack([p, np.full(len(p), z)])


def polyline_segments(points_xy: np.ndarray, z: float = 0.0, closed: bool = False) -> np.ndarray:
    """Consecutive point pairs of a polyline as (M, 2, 3) segments (M = N - 1, or N if closed)."""
    p = lift(points_xy, z)
    if closed and len(p) > 1:
        p = np.vstack([p, p[:1]])
    return np.stack([p[:-1], p[1:]], axis=1)


def yaw_wxyz(theta: float) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation by theta about +z."""
    return np.array([math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)])


def ellipse_segments(centres: np.ndarray, semi_axes: np.ndarray, z: float = 0.0, n: int = 24) -> np.ndarray:
    """Axis-aligned ellipses x = c + (a cos t, b sin t) as (K * n, 2, 3) segments.

    centres (K, 2), semi_axes (K, 2) = (a, b) in metres.
    """
    c = np.asarray(centres, dtype=float).reshape(-1, 2)
    ab = np.asarray(semi_axes, dtype=float).reshape(-1, 2)
    t = np.linspace(0.0, 2 * np.pi, n + 1)
    ring = np.stack([np.cos(t), np.sin(t)], axis=1)  # (n+1, 2)
    pts = c[:, None, :] + ab[:, None, :] * ring[None, :, :]  # (K, n+1, 2)
    seg = np.stack([pts[:, :-1], pts[:, 1:]], axis=2)  # (K, n, 2, 2)
    seg = seg.reshape(-1, 2, 2)
    return np.concatenate([seg, np.full(seg.shape[:2] + (1,), z)], axis=2)


def position_std(gp_std: np.ndarray) -> np.ndarray:
    """(H, 2) std of the predicted position after k+1 steps from the per-step increment stds.

    sigma_{k} = sqrt(sum_{j<=k} sigma_dx,j^2), the same for y: the increments treated as
    independent, which is how far the GP alone would let the position drift (the controller
    propagates only the mean).
    """
    s = np.asarray(gp_std, dtype=float)[:, :2]
    return np.sqrt(np.cumsum(s**2, axis=0))


def half_plane_segments(
    positions: np.ndarray, normal: np.ndarray, lower: np.ndarray, upper: np.ndarray,
    half_length: float = 0.15, z: float = 0.0,
) -> np.ndarray:
    """The border lines n_k . p = lower_k and n_k . p = upper_k near p_k as (2H, 2, 3) segments.

    Each segment is centred on the foot of the perpendicular from the planned position p_k to
    the line and runs +-half_length along the tangent (-n_y, n_x).
    """
    p = np.asarray(positions, dtype=float).reshape(-1, 2)
    n = np.asarray(normal, dtype=float).reshape(-1, 2)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    t = np.column_stack([-n[:, 1], n[:, 0]])
    out = []
    for bound in (np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)):
        foot = p + (bound - np.einsum("kc,kc->k", n, p))[:, None] * n
        out.append(np.stack([foot - half_length * t, foot + half_length * t], axis=1))
    seg = np.concatenate(out, axis=0)
    return np.concatenate([seg, np.full(seg.shape[:2] + (1,), z)], axis=2)


def bounds_camera(points_xy: np.ndarray, fov: float = 75.0 * np.pi / 180, aspect: float = 1.55,
                  pitch_deg: float = 68.0, panel_fraction: float = 0.28) -> tuple[np.ndarray, np.ndarray]:
    """(position, look_at) of a camera that sees the whole box around points_xy from above.

    The camera looks down at pitch_deg below the horizon from the -y side, far enough that the box
    fits the part of a viewport of width/height `aspect` not covered by a control panel on the
    right taking `panel_fraction` of the width; the look-at point moves right by half the
    panel's width so the box is centred in the free part.
    """
    p = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    lo, hi = p.min(axis=0), p.max(axis=0)
    centre = (lo + hi) / 2
    free_aspect = aspect * (1.0 - panel_fraction)
    span = 1.4 * max((hi[0] - lo[0]) / free_aspect, (hi[1] - lo[1]) * math.sin(math.radians(pitch_deg)), 1.0)
    distance = span / (2.0 * math.tan(fov / 2))
    visible_width = 2.0 * distance * math.tan(fov / 2) * aspect
    pitch = math.radians(pitch_deg)
    look_at = np.array([centre[0] + 0.5 * panel_fraction * visible_width, centre[1], 0.0])
    position = look_at + distance * np.array([0.0, -math.cos(pitch), math.sin(pitch)])
    return position, look_at
