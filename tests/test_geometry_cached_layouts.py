"""The per-track cached layout (Track.crossing_edges) gives the same answers as
computing from the raw segments, and points_in_polygon agrees with a plain even-odd reference."""

import numpy as np

from qrts_swarm.core import geometry
from qrts_swarm.core.tracks import TRACK_PRESETS, Track, get_track

SQUARE = Track("square", np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]),
               np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]))  # horizontal edges


def even_odd(x, y, edges):
    """Reference: count the edges a ray to +x crosses, one point and one edge at a time."""
    inside = False
    for x1, y1, x2, y2 in edges:
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * ((x2 - x1) / (y2 - y1)):
            inside = not inside
    return inside


def test_crossing_edges_is_a_finite_read_only_layout():
    for track in [get_track(name) for name in TRACK_PRESETS] + [SQUARE]:
        layout = track.crossing_edges
        assert layout.shape == (4, len(track.segments)) and not layout.flags.writeable
        assert np.isfinite(layout).all()  # horizontal edges get slope 0, not inf
        assert np.array_equal(layout, geometry.crossing_edges(track.segments))


def test_points_in_polygon_matches_the_reference_with_and_without_the_cached_layout():
    rng = np.random.default_rng(5)
    for track in [get_track(name) for name in TRACK_PRESETS] + [SQUARE]:
        vertices = np.vstack([track.inner, track.outer])
        points = np.hstack([rng.uniform(-2.0, 2.0, (2, 200)),
                            vertices[rng.integers(0, len(vertices), 50)].T,  # on vertices: on a vertex row
                            np.array([[0.0, 0.75, -0.75, 1.0], [-1.0, 0.5, 0.0, 0.0]])])
        expected = [even_odd(x, y, track.segments) for x, y in points.T]
        raw = geometry.points_in_polygon(points, track.segments)
        cached = track.contains(points)
        assert raw.dtype == cached.dtype == bool
        assert raw.tolist() == cached.tolist() == expected, track.name


def test_no_points_and_one_point():
    track = get_track("ellipse")
    assert track.contains(np.zeros((2, 0))).shape == (0,)
    assert track.contains(np.array([[0.95], [0.0]])).tolist() == [True]
