"""Tracks: presets, inside/outside, border distance, pose sampling, JSON files and their errors."""

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qrts_swarm.core.config import RobotConfig, SensorConfig
from qrts_swarm.core.sensors import read_sensors
from qrts_swarm.core.tracks import (TRACK_PRESETS, Track, TrackError, create_track, get_track,
                                    load_track)

ARENA = RobotConfig().arena
MAX_RANGE = SensorConfig().max_range
N_VERTICES = 128
R_INNER, R_OUTER = 0.4, 0.9


def circle(radius, n=N_VERTICES):
    theta = np.linspace(0, 2 * math.pi, n, endpoint=False)
    return np.column_stack([radius * np.cos(theta), radius * np.sin(theta)])


RING = Track("ring", circle(R_INNER), circle(R_OUTER))


def test_contains_known_points():
    points = np.array([[0.0, 0.65, 0.0, 0.0, 1.0, -0.3, 0.95],
                       [0.0, 0.0, -0.5, 0.85, 0.0, 0.0, 0.0]])
    assert RING.contains(points).tolist() == [False, True, True, True, False, False, False]
    ellipse = get_track("ellipse")
    points = np.array([[0.0, 0.95, 0.0, 1.3, 0.0, -0.9], [0.0, 0.0, 0.5, 0.0, 0.9, -0.3]])
    assert ellipse.contains(points).tolist() == [False, True, True, False, False, True]


def test_border_distance_known_points():
    apothem = math.cos(math.pi / N_VERTICES)  # edge midpoints sit at radius * cos(pi / n)
    points = np.array([[0.0, 0.65, 1.2], [0.0, 0.0, 0.0]])
    expected = [R_INNER * apothem,           # centre: an inner edge midpoint is nearest
                (R_OUTER - 0.65) * apothem,  # on the x axis: the outer edges next to (0.9, 0)
                1.2 - R_OUTER]               # outside on the axis: the outer vertex (0.9, 0)
    np.testing.assert_allclose(RING.border_distance(points), expected, rtol=1e-12)


@settings(max_examples=200, deadline=None)
@given(st.floats(-1.5, 1.5), st.floats(-0.95, 0.95), st.floats(-math.pi, math.pi), st.floats(0.0, 0.999))
def test_moving_less_than_the_border_distance_keeps_inside_or_outside(x, y, direction, fraction):
    track = get_track("ellipse")
    point = np.array([[x], [y]])
    step = fraction * track.border_distance(point)[0]
    moved = point + step * np.array([[math.cos(direction)], [math.sin(direction)]])
    assert track.contains(moved)[0] == track.contains(point)[0]


@pytest.mark.parametrize("name", TRACK_PRESETS)
def test_presets_are_valid_and_inside_the_arena_with_room_for_a_robot(name):
    track = create_track(name).check(ARENA)
    x_min, x_max, y_min, y_max = track.bounds()
    margin = RobotConfig().diameter
    assert x_min >= ARENA[0] + margin and x_max <= ARENA[1] - margin
    assert y_min >= ARENA[2] + margin and y_max <= ARENA[3] - margin
    assert track.segments.shape == (len(track.inner) + len(track.outer), 4)
    assert get_track(name) is track  # presets are built once


def test_default_ellipse_is_about_half_a_metre_wide():
    track = get_track("ellipse")
    on_axes = np.array([[0.95, 0.0], [0.0, 0.5]])  # midway between the borders on each axis
    np.testing.assert_allclose(track.border_distance(on_axes), 0.25, atol=1e-3)


def test_far_tracks_are_out_of_each_others_sensor_range():
    a1, a2 = get_track("far_a1"), get_track("far_a2")
    rng = np.random.default_rng(4)
    for near, far in ((a1, a2), (a2, a1)):
        # the region's points nearest to the other track lie on its outer border: include it
        points = np.hstack([near.sample_pose(rng, 2000)[:2], near.outer.T])
        assert far.border_distance(points).min() > MAX_RANGE
        poses = near.sample_pose(rng, 2000)
        assert np.isinf(read_sensors(poses, far, SensorConfig())).all()


def test_shape_b_tracks_overlap_within_sensor_range():
    b1, b2 = get_track("shape_b1"), get_track("shape_b2")
    rng = np.random.default_rng(5)
    for here, new in ((b1, b2), (b2, b1)):
        poses = here.sample_pose(rng, 2000)
        assert new.border_distance(poses[:2]).max() < MAX_RANGE  # the new border is within reach
        seen = np.isfinite(read_sensors(poses, new, SensorConfig())).any(axis=1)
        assert seen.mean() > 0.9  # and nearly every robot, whatever its heading, sees it at once
    assert b2.contains(b1.sample_pose(rng, 500)[:2]).any()  # the two rings share floor


def test_sample_pose_inside_the_track_and_the_arena():
    track = get_track("ellipse")
    poses = track.sample_pose(np.random.default_rng(6), 500)
    assert poses.shape == (3, 500) and track.contains(poses[:2]).all()
    assert np.all((poses[2] > -math.pi) & (poses[2] <= math.pi))
    arena_poses = track.sample_pose(np.random.default_rng(6), 500, where="arena")
    margin = RobotConfig().diameter
    assert np.all(np.abs(arena_poses[0]) <= ARENA[1] - margin)
    assert np.all(np.abs(arena_poses[1]) <= ARENA[3] - margin)
    assert not track.contains(arena_poses[:2]).all()  # "arena" also starts robots off the track
    again = track.sample_pose(np.random.default_rng(6), 500, where="arena")
    assert np.array_equal(arena_poses, again)


def test_sample_pose_spacing_keeps_robots_apart():
    poses = get_track("ellipse").sample_pose(np.random.default_rng(7), 20, spacing=0.3)
    gaps = np.hypot(*(poses[:2, :, None] - poses[:2, None, :]))
    assert gaps[np.triu_indices(20, 1)].min() >= 0.3


def test_json_round_trip(tmp_path):
    track = get_track("rounded_rectangle")
    path = tmp_path / "rr.json"
    path.write_text(json.dumps(track.to_dict()))
    loaded = get_track(str(path))
    assert loaded.name == track.name
    assert np.array_equal(loaded.inner, track.inner) and np.array_equal(loaded.outer, track.outer)
    assert np.array_equal(loaded.segments, track.segments)


SQUARE_IN = [[-0.2, -0.2], [0.2, -0.2], [0.2, 0.2], [-0.2, 0.2]]
SQUARE_OUT = [[-0.8, -0.8], [0.8, -0.8], [0.8, 0.8], [-0.8, 0.8]]


@pytest.mark.parametrize("content, problem", [
    ("{not json", "not JSON"),
    ("[1, 2]", "JSON object"),
    (json.dumps({"outer": SQUARE_OUT}), "missing \"inner\""),
    (json.dumps({"inner": SQUARE_IN}), "missing \"outer\""),
    (json.dumps({"inner": SQUARE_IN[:2], "outer": SQUARE_OUT}), "at least 3"),
    (json.dumps({"inner": [[0, 0], [1, "a"], [0, 1]], "outer": SQUARE_OUT}), "[x, y] number pairs"),
    (json.dumps({"inner": SQUARE_IN, "outer": [[0, 0, 0]] * 3}), "[x, y] number pairs"),
    (json.dumps({"inner": [[0, 0], [float("nan"), 0], [0, 0.1]], "outer": SQUARE_OUT}), "non-finite"),
    (json.dumps({"inner": SQUARE_IN, "outer": [[-0.8, -0.8], [0.8, 0.8], [0.8, -0.8], [-0.8, 0.8]]}),
     "intersects itself"),
    (json.dumps({"inner": SQUARE_OUT, "outer": SQUARE_IN}), "not strictly inside"),
    (json.dumps({"inner": [[0.5, 0.5], [0.9, 0.5], [0.9, 0.9]], "outer": SQUARE_OUT}), "not strictly inside"),
    (json.dumps({"inner": SQUARE_IN, "outer": [[-2.0, -0.8], [0.8, -0.8], [0.8, 0.8]]}), "leaves the arena"),
    (json.dumps({"name": 3, "inner": SQUARE_IN, "outer": SQUARE_OUT}), "\"name\" must be a string"),
])
def test_malformed_track_files_give_one_line_errors(tmp_path, content, problem):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(TrackError) as info:
        load_track(path)
    message = str(info.value)
    assert problem in message and str(path) in message and "\n" not in message


def test_valid_hand_written_track_loads(tmp_path):
    path = tmp_path / "square.json"
    path.write_text(json.dumps({"name": "square", "inner": SQUARE_IN, "outer": SQUARE_OUT}))
    track = load_track(path)
    assert track.contains(np.array([[0.5, 0.0], [0.5, 0.0]])).tolist() == [True, False]


def test_unknown_names_and_missing_files():
    with pytest.raises(TrackError, match="unknown track 'oval'.*ellipse"):
        get_track("oval")
    with pytest.raises(TrackError, match="cannot read"):
        get_track("/nonexistent/track.json")
    assert isinstance(TrackError("x"), ValueError)


def test_border_distance_is_the_nearer_of_the_two_polyline_distances():
    from qrts_swarm.core.geometry import point_polyline_distance
    points = np.random.default_rng(15).uniform(-1.2, 1.2, (2, 300))
    nearer = np.minimum(point_polyline_distance(points, RING.inner), point_polyline_distance(points, RING.outer))
    assert np.array_equal(RING.border_distance(points), nearer)
