"""Tracks: a ring between an outer and an inner closed border that the robots learn to follow.

    track = get_track("ellipse")             # a preset (TRACK_PRESETS) ...
    track = get_track("my_track.json")       # ... or a JSON file {"name", "inner", "outer"}
    track.contains(poses[:2])                # (N,) bool, inside the ring
    track.border_distance(poses[:2])         # (N,) m to the nearest border point

Preset dimensions (m, arena x in [-1.6, 1.6], y in [-1, 1]):
- ellipse (default): outer semi-axes 1.2 x 0.75, inner 0.7 x 0.25, centred: 0.5 wide on the axes,
  0.4 m of floor outside it in x and 0.25 m in y for robots that wander out.
- rounded_rectangle: outer 2.5 x 1.5 with corner radius 0.6, inner its 0.5 m inward offset.
- far_a1 / far_a2: elliptical rings (outer 0.45 x 0.8, inner 0.17 x 0.52) centred at x = -1 and
  x = +1; the gap between their outer borders is 1.1 m > SensorConfig.max_range (1.0 m).
- shape_b1 / shape_b2: a circular ring (radius 0.35..0.85) and a wide rounded-rectangle ring
  (outer 2.7 x 1.6), both centred: every point of one lies within 1.0 m of the other's border.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from qrts_swarm.core import geometry, portable
from qrts_swarm.core.config import RobotConfig

ARENA = RobotConfig().arena  # x_min, x_max, y_min, y_max
ROBOT_DIAMETER = RobotConfig().diameter


class TrackError(ValueError):
    """A track is malformed; the one-line message names the problem (and the file) and the fix."""


@dataclass(frozen=True, eq=False)
class Track:
    """A ring-shaped track: inside the `outer` closed polyline and outside the `inner` one.

    inner (K, 2), outer (M, 2): vertices in metres, the first point not repeated.
    segments (K + M, 4): both borders as [x1, y1, x2, y2] rows (inner first), computed once;
    crossing_edges: geometry.crossing_edges(segments), the layout contains tests points against.
    """

    name: str
    inner: np.ndarray
    outer: np.ndarray
    segments: np.ndarray = field(init=False, repr=False)
    crossing_edges: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for side in ("inner", "outer"):
            object.__setattr__(self, side, _as_border(getattr(self, side), side))
        segments = np.ascontiguousarray(
            np.vstack([geometry.polyline_segments(self.inner), geometry.polyline_segments(self.outer)]))
        segments.setflags(write=False)
        object.__setattr__(self, "segments", segments)
        object.__setattr__(self, "crossing_edges", geometry.crossing_edges(segments))

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """(N,) bool: points xy (2, N) inside the outer border and outside the inner one."""
        xy = np.asarray(xy, dtype=float)
        return geometry.points_in_polygon(xy, self.segments, self.crossing_edges)  # even-odd over both borders

    def border_distance(self, xy: np.ndarray) -> np.ndarray:
        """(N,) m from points xy (2, N) to the nearest point of either border."""
        return geometry.point_segment_distances(np.asarray(xy, dtype=float), self.segments)

    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the outer border."""
        return (float(self.outer[:, 0].min()), float(self.outer[:, 0].max()),
                float(self.outer[:, 1].min()), float(self.outer[:, 1].max()))

    def sample_pose(self, rng: np.random.Generator, n: int, where: str = "track",
                    arena: tuple[float, float, float, float] = ARENA,
                    margin: float = ROBOT_DIAMETER, spacing: float = 0.0) -> np.ndarray:
        """n uniform random poses (3, N): x, y in m, heading in (-pi, pi].

        where="track": inside the track (and the arena shrunk by `margin`); where="arena": anywhere
        in the arena shrunk by `margin` (one robot diameter by default). With spacing > 0, every
        two robots are at least `spacing` m apart (candidates drawn in batches, accepted in order).
        """
        if where not in ("track", "arena"):
            raise TrackError(f"sample_pose: where={where!r} is not accepted; use 'track' or 'arena'")
        x_min, x_max, y_min, y_max = arena[0] + margin, arena[1] - margin, arena[2] + margin, arena[3] - margin
        if where == "track":
            bx0, bx1, by0, by1 = self.bounds()
            x_min, x_max, y_min, y_max = max(x_min, bx0), min(x_max, bx1), max(y_min, by0), min(y_max, by1)
        if x_min >= x_max or y_min >= y_max:
            raise TrackError(f"sample_pose: no room in the {where} with margin {margin} m; lower the margin")
        accepted = np.empty((2, 0))
        for _ in range(1000):  # rejection sampling in batches; a ring fills > 10 % of its box
            batch = np.vstack([rng.uniform(x_min, x_max, 4 * n + 16), rng.uniform(y_min, y_max, 4 * n + 16)])
            if where == "track":
                batch = batch[:, self.contains(batch)]
            if spacing > 0:
                accepted = _accept_spaced(accepted, batch, spacing, n)
            else:
                accepted = np.hstack([accepted, batch])[:, :n]
            if accepted.shape[1] == n:
                heading = math.pi - rng.uniform(0.0, 2.0 * math.pi, n)  # (-pi, pi]
                return np.vstack([accepted, heading])
        raise TrackError(f"sample_pose: could not place {n} robots {spacing} m apart in the {where}; "
                         f"use fewer robots or a smaller spacing")

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "inner": self.inner.tolist(), "outer": self.outer.tolist()}

    @classmethod
    def from_dict(cls, data: Any) -> "Track":
        """A Track from {"name": str, "inner": [[x, y], ...], "outer": [[x, y], ...]}."""
        if not isinstance(data, dict):
            raise TrackError(f"expected a JSON object with \"inner\" and \"outer\", got {type(data).__name__}")
        for side in ("inner", "outer"):
            if side not in data:
                raise TrackError(f"missing \"{side}\": add \"{side}\": [[x, y], ...] (at least 3 points)")
        name = data.get("name", "track")
        if not isinstance(name, str):
            raise TrackError(f"\"name\" must be a string, got {name!r}")
        return cls(name, data["inner"], data["outer"])

    def check(self, arena: tuple[float, float, float, float] = ARENA) -> "Track":
        """Raise TrackError unless both borders are simple, inner lies inside outer, all in the arena."""
        for side in ("inner", "outer"):
            if geometry.polyline_self_intersects(getattr(self, side)):
                raise TrackError(f"\"{side}\" border intersects itself; list its points in order around the loop")
        inner_segments = geometry.polyline_segments(self.inner)
        outer_segments = geometry.polyline_segments(self.outer)
        if geometry.segments_intersect(inner_segments, outer_segments).any() \
                or not geometry.points_in_polygon(self.inner.T, outer_segments).all():
            raise TrackError("\"inner\" border is not strictly inside \"outer\"; shrink inner or grow outer")
        x_min, x_max, y_min, y_max = arena
        xy = self.outer
        if (xy[:, 0] < x_min).any() or (xy[:, 0] > x_max).any() or (xy[:, 1] < y_min).any() or (xy[:, 1] > y_max).any():
            raise TrackError(f"\"outer\" border leaves the arena x in [{x_min}, {x_max}], y in [{y_min}, {y_max}]; "
                             f"move or shrink the track")
        return self


def _as_border(points: Any, side: str) -> np.ndarray:
    """A read-only (K, 2) float array, K >= 3, all finite; TrackError otherwise."""
    try:
        array = np.array(points, dtype=float)
    except (TypeError, ValueError):
        raise TrackError(f"\"{side}\" must be a list of [x, y] number pairs") from None
    if array.ndim != 2 or array.shape[1] != 2:
        raise TrackError(f"\"{side}\" must be a list of [x, y] number pairs, got shape {array.shape}")
    if len(array) < 3:
        raise TrackError(f"\"{side}\" has {len(array)} points; a closed border needs at least 3")
    if not np.isfinite(array).all():
        raise TrackError(f"\"{side}\" has non-finite coordinates (nan or inf); give finite metres")
    array.setflags(write=False)
    return array


def _accept_spaced(accepted: np.ndarray, candidates: np.ndarray, spacing: float, n: int) -> np.ndarray:
    """Append candidates (2, C) in order, each only if >= spacing from all accepted so far."""
    kept = [accepted[:, i] for i in range(accepted.shape[1])]
    for point in candidates.T:  # only at episode resets, n <= 50: a loop is clearest here
        if len(kept) == n:
            break
        if not kept or np.min(np.hypot(*(np.array(kept) - point).T)) >= spacing:
            kept.append(point)
    return np.array(kept).T.reshape(2, -1)


def _ellipse(cx: float, cy: float, a: float, b: float, n: int = 64) -> np.ndarray:
    """(n, 2) vertices of an ellipse with semi-axes a (x), b (y), the first at angle 0."""
    theta = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    return np.column_stack([cx + a * portable.cos(theta), cy + b * portable.sin(theta)])


def _rounded_rectangle(cx: float, cy: float, half_w: float, half_h: float, radius: float,
                       per_corner: int = 16) -> np.ndarray:
    """Vertices of a rectangle with corner arcs of `radius` (0: sharp corners), counter-clockwise."""
    if radius <= 0:
        return np.array([[cx + half_w, cy - half_h], [cx + half_w, cy + half_h],
                         [cx - half_w, cy + half_h], [cx - half_w, cy - half_h]])
    corners = [(half_w - radius, -(half_h - radius), -math.pi / 2), (half_w - radius, half_h - radius, 0.0),
               (-(half_w - radius), half_h - radius, math.pi / 2), (-(half_w - radius), -(half_h - radius), math.pi)]
    points = []
    for ox, oy, start in corners:  # 4 corner arcs, each a quarter turn
        angle = start + np.linspace(0.0, math.pi / 2, per_corner)
        points.append(np.column_stack([cx + ox + radius * portable.cos(angle), cy + oy + radius * portable.sin(angle)]))
    return np.vstack(points)


def _ring(cx: float, cy: float, outer_hw: float, outer_hh: float, radius: float, width: float) -> tuple:
    """Outer rounded rectangle and its inward offset by `width` (corner radius shrinks by width)."""
    return (_rounded_rectangle(cx, cy, outer_hw - width, outer_hh - width, max(radius - width, 0.0)),
            _rounded_rectangle(cx, cy, outer_hw, outer_hh, radius))


_PRESETS = {
    "ellipse": lambda: (_ellipse(0, 0, 0.7, 0.25), _ellipse(0, 0, 1.2, 0.75)),
    "rounded_rectangle": lambda: _ring(0, 0, 1.25, 0.75, 0.6, 0.5),
    "far_a1": lambda: (_ellipse(-1.0, 0, 0.17, 0.52), _ellipse(-1.0, 0, 0.45, 0.8)),
    "far_a2": lambda: (_ellipse(1.0, 0, 0.17, 0.52), _ellipse(1.0, 0, 0.45, 0.8)),
    "shape_b1": lambda: (_ellipse(0, 0, 0.35, 0.35), _ellipse(0, 0, 0.85, 0.85)),
    "shape_b2": lambda: _ring(0, 0, 1.35, 0.8, 0.5, 0.45),
}
TRACK_PRESETS: tuple[str, ...] = tuple(_PRESETS)


@functools.lru_cache(maxsize=None)
def create_track(name: str) -> Track:
    """The preset track `name` (one of TRACK_PRESETS); tracks are immutable, so one is shared."""
    if name not in _PRESETS:
        raise TrackError(f"unknown track {name!r}; use one of {', '.join(TRACK_PRESETS)} or a .json file")
    inner, outer = _PRESETS[name]()
    return Track(name, inner, outer)


def load_track(path: str | Path, arena: tuple[float, float, float, float] = ARENA) -> Track:
    """Read and check a JSON track file; TrackError names the file and what is wrong."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise TrackError(f"{path}: cannot read the track file ({err.strerror}); check the path") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise TrackError(f"{path}: not JSON ({err.msg} at line {err.lineno}); "
                         f"write {{\"name\": ..., \"inner\": [[x, y], ...], \"outer\": [[x, y], ...]}}") from None
    try:
        return Track.from_dict(data).check(arena)
    except TrackError as err:
        raise TrackError(f"{path}: {err}") from None


def get_track(name_or_path: str | Path) -> Track:
    """A preset by name, or a track file if the argument ends in .json."""
    if str(name_or_path).endswith(".json"):
        return load_track(name_or_path)
    return create_track(str(name_or_path))
