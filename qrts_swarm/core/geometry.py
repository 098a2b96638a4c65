"""Vectorised planar segment geometry: point-in-polygon, point-to-polyline distance, segment crossings.

(The sensors' ray casting is a compiled loop in qrts_swarm.core.sensors.)

Segments are rows [x1, y1, x2, y2] of an (S, 4) array; a closed polyline is a (K, 2) array of
vertices whose last vertex joins the first (the first point is not repeated). Points are given
Robotarium-style as (2, N) arrays. Every function works on all points, rays and segments at once
(broadcast (N, S) or (N, K, S) arrays); none loops in Python. Units are metres and radians.
"""

from __future__ import annotations

import numpy as np


def polyline_segments(vertices: np.ndarray) -> np.ndarray:
    """The (K, 4) segments [x1, y1, x2, y2] of the closed polyline `vertices` (K, 2)."""
    vertices = np.asarray(vertices, dtype=float)
    return np.hstack([vertices, np.roll(vertices, -1, axis=0)])


def crossing_edges(edges: np.ndarray) -> np.ndarray:
    """(4, S) layout of edges (S, 4) for points_in_polygon: rows x1, y1, y2 and dx / dy (0 if dy = 0)."""
    x1, y1, x2, y2 = np.asarray(edges, dtype=float).T
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = (x2 - x1) / (y2 - y1)
    slope[y1 == y2] = 0.0  # horizontal edges never straddle; a finite slope keeps inf/nan out of the test
    layout = np.ascontiguousarray(np.vstack([x1, y1, y2, slope]))
    layout.setflags(write=False)
    return layout


def points_in_polygon(points: np.ndarray, edges: np.ndarray, crossing: np.ndarray | None = None) -> np.ndarray:
    """Even-odd rule: (N,) bool, True where points (2, N) are inside the closed loops `edges` (S, 4).

    `edges` may hold several loops (polyline_segments of each, stacked): a ring's two borders
    together give "inside outer and outside inner" in one pass. A horizontal ray to +x crosses an
    edge when the edge straddles the point's y (half-open, so a vertex on the ray counts once) and
    the crossing lies to the right of the point. crossing: crossing_edges(edges), precomputed by
    the caller to save its cost (Track caches it).
    """
    if crossing is None:
        crossing = crossing_edges(edges)
    x1, y1, y2, slope = crossing
    x, y = points[0][:, None], points[1][:, None]  # (N, 1)
    crosses = (y1 > y) != (y2 > y)  # (N, S): the edge straddles the point's y ...
    crosses &= x < x1 + (y - y1) * slope  # ... and the crossing lies right of the point
    # an odd number of crossings; xor over the 0/1 bytes vectorises, logical_xor over bools does not
    return np.bitwise_xor.reduce(crosses.view(np.uint8), axis=1).view(bool)


def point_segment_distances(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Distance (N,) m from each point (2, N) to the nearest point of any segment (S, 4)."""
    x1, y1, x2, y2 = segments.T
    dx, dy = x2 - x1, y2 - y1
    length2 = np.maximum(dx * dx + dy * dy, np.finfo(float).tiny)  # a zero-length segment: t = 0
    px = points[0][:, None] - x1  # (N, S)
    py = points[1][:, None] - y1
    t = np.clip((px * dx + py * dy) / length2, 0.0, 1.0)  # foot of the perpendicular, clamped
    ex = px - t * dx
    ey = py - t * dy
    return np.sqrt((ex * ex + ey * ey).min(axis=1))


def point_polyline_distance(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Distance (N,) m from each point (2, N) to the closed polyline `vertices` (K, 2)."""
    return point_segment_distances(points, polyline_segments(vertices))


def segments_intersect(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(A, B) bool: segment a[i] (A, 4) and segment b[j] (B, 4) share at least one point."""

    def orientation(p, q, r):  # sign of (q - p) x (r - p), broadcast
        return np.sign((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]))

    p1 = (a[:, 0][:, None], a[:, 1][:, None])
    p2 = (a[:, 2][:, None], a[:, 3][:, None])
    q1 = (b[:, 0][None, :], b[:, 1][None, :])
    q2 = (b[:, 2][None, :], b[:, 3][None, :])
    o1, o2 = orientation(p1, p2, q1), orientation(p1, p2, q2)
    o3, o4 = orientation(q1, q2, p1), orientation(q1, q2, p2)
    proper = (o1 * o2 < 0) & (o3 * o4 < 0)

    def on_segment(p, q, r, o):  # r collinear with p-q and within its bounding box
        return (o == 0) & (np.minimum(p[0], q[0]) <= r[0]) & (r[0] <= np.maximum(p[0], q[0])) \
            & (np.minimum(p[1], q[1]) <= r[1]) & (r[1] <= np.maximum(p[1], q[1]))

    touching = on_segment(p1, p2, q1, o1) | on_segment(p1, p2, q2, o2) \
        | on_segment(q1, q2, p1, o3) | on_segment(q1, q2, p2, o4)
    return proper | touching


def polyline_self_intersects(vertices: np.ndarray) -> bool:
    """True if two non-adjacent edges of the closed polyline (K, 2) share a point."""
    segments = polyline_segments(vertices)
    k = len(segments)
    crossing = segments_intersect(segments, segments)
    i, j = np.indices((k, k))
    gap = (j - i) % k
    non_adjacent = (gap > 1) & (gap < k - 1)  # adjacent edges share their common vertex
    return bool(np.any(crossing & non_adjacent))
