"""Ultrasonic range sensors against analytic ray-circle distances, Table 1 states, noise and dropout."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qrts_swarm.core.config import SensorConfig
from qrts_swarm.core.sensors import read_sensors
from qrts_swarm.core.state import sensor_states
from qrts_swarm.core.tracks import Track, get_track

N_VERTICES = 128
R_INNER, R_OUTER = 0.4, 0.9
# The polygon of n vertices on a circle of radius r lies between the circles of radius r*cos(pi/n)
# (its edge midpoints) and r (its vertices): a ray's polygon crossing is bracketed by its crossings
# of those two circles.
SHRINK = math.cos(math.pi / N_VERTICES)
UNLIMITED = SensorConfig(max_range=100.0)
MOUNTING = np.deg2rad(SensorConfig().angles_deg)


def circle(radius, n=N_VERTICES):
    theta = np.linspace(0, 2 * math.pi, n, endpoint=False)
    return np.column_stack([radius * np.cos(theta), radius * np.sin(theta)])


RING = Track("ring", circle(R_INNER), circle(R_OUTER))


def circle_crossing(origin, angle, radius):
    """First t >= 0 with |origin + t (cos, sin)| = radius, inf if the ray misses the circle."""
    d = np.array([math.cos(angle), math.sin(angle)])
    b = origin @ d
    c = origin @ origin - radius ** 2
    disc = b * b - c
    if disc < 0:
        return math.inf
    roots = [t for t in (-b - math.sqrt(disc), -b + math.sqrt(disc)) if t >= 0]
    return min(roots, default=math.inf)


def bracket(origin, angle):
    """(lower, upper) bounds on the reading from the two circles around each polygon border."""
    lower, upper = math.inf, math.inf
    for radius in (R_INNER, R_OUTER):
        vertex_circle = circle_crossing(origin, angle, radius)
        midpoint_circle = circle_crossing(origin, angle, radius * SHRINK)
        inside = np.hypot(*origin) < radius * SHRINK  # exits: the smaller circle first
        low, high = (midpoint_circle, vertex_circle) if inside else (vertex_circle, midpoint_circle)
        lower, upper = min(lower, low), min(upper, high)
    return lower, upper


def test_known_poses_on_the_axis_hit_vertices_exactly():
    # (0.65, 0) heading 0: front ray meets the outer vertex (0.9, 0), back ray the inner (0.4, 0)
    poses = np.array([[0.65, 1.3, 0.0], [0.0, 0.0, 0.0], [0.0, math.pi, 0.0]])
    readings = read_sensors(poses, RING, UNLIMITED)
    np.testing.assert_allclose(readings[0, [1, 3]], [0.25, 0.25], rtol=1e-12)
    # (1.3, 0) heading pi, outside the ring: front meets (0.9, 0) at 0.4, back sees nothing
    assert readings[1, 1] == pytest.approx(0.4, rel=1e-12) and readings[1, 3] == math.inf
    # the centre, inside the hole: every ray meets the inner border within its chord band
    assert np.all((readings[2] >= R_INNER * SHRINK - 1e-12) & (readings[2] <= R_INNER + 1e-12))


def test_readings_match_analytic_ray_circle_distances_inside_and_outside():
    rng = np.random.default_rng(8)
    radius = np.concatenate([rng.uniform(0.0, R_INNER * SHRINK, 40),        # in the hole
                             rng.uniform(R_INNER, R_OUTER * SHRINK, 80),     # on the track
                             rng.uniform(R_OUTER, 1.6, 80)])                 # outside it
    bearing = rng.uniform(-math.pi, math.pi, radius.size)
    poses = np.vstack([radius * np.cos(bearing), radius * np.sin(bearing),
                       rng.uniform(-math.pi, math.pi, radius.size)])
    readings = read_sensors(poses, RING, UNLIMITED)
    finite = 0
    for i in range(poses.shape[1]):
        for k, mount in enumerate(MOUNTING):
            lower, upper = bracket(poses[:2, i], poses[2, i] + mount)
            assert lower - 1e-12 <= readings[i, k] <= upper + 1e-12, (i, k, lower, readings[i, k], upper)
            finite += math.isfinite(readings[i, k])
    assert 0 < finite < readings.size  # both echoes and misses were checked


def test_max_range_turns_far_readings_into_inf():
    poses = get_track("ellipse").sample_pose(np.random.default_rng(9), 300, where="arena")
    short = SensorConfig(max_range=0.3)
    full, limited = read_sensors(poses, get_track("ellipse"), UNLIMITED), read_sensors(poses, get_track("ellipse"), short)
    near = full <= 0.3
    assert np.array_equal(limited[near], full[near]) and np.isinf(limited[~near]).all()
    assert near.any() and (~near).any()


@settings(max_examples=200, deadline=None)
@given(st.floats(-1.55, 1.55), st.floats(-0.95, 0.95), st.floats(-math.pi, math.pi))
def test_a_reading_is_never_shorter_than_the_border_distance(x, y, heading):
    track = get_track("ellipse")
    poses = np.array([[x], [y], [heading]])
    readings = read_sensors(poses, track, UNLIMITED)[0]
    border = track.border_distance(poses[:2])[0]
    assert np.all(readings >= border - 1e-12)
    if track.contains(poses[:2])[0]:  # inside a closed ring every ray meets a border
        assert np.isfinite(readings).all()


def test_table_1_states():
    sensors = SensorConfig()
    d = np.array([[0.0, 0.2, np.nextafter(0.2, 1), 0.5],
                  [np.nextafter(0.5, 1), 0.99, np.inf, 0.35]])
    states = sensor_states(d, sensors)
    assert states.dtype == np.int8
    assert states.tolist() == [[1, 1, 2, 2], [3, 3, 3, 2]]


def test_noise_free_sensors_never_touch_the_rng():
    rng = np.random.default_rng(10)
    before = rng.bit_generator.state
    poses = get_track("ellipse").sample_pose(np.random.default_rng(0), 8)
    with_rng = read_sensors(poses, get_track("ellipse"), SensorConfig(), rng)
    assert rng.bit_generator.state == before
    assert np.array_equal(with_rng, read_sensors(poses, get_track("ellipse"), SensorConfig()))


def test_noise_and_dropout_statistics_and_determinism():
    track = get_track("ellipse")
    poses = track.sample_pose(np.random.default_rng(11), 4000)  # inside: every ray has an echo
    clean = read_sensors(poses, track, UNLIMITED)
    noise_std = 0.01
    noisy_cfg = SensorConfig(max_range=100.0, noise_std=noise_std)
    noisy = read_sensors(poses, track, noisy_cfg, np.random.default_rng(12))
    assert np.array_equal(noisy, read_sensors(poses, track, noisy_cfg, np.random.default_rng(12)))
    error = (noisy - clean)[clean > 5 * noise_std]  # away from the clip at 0
    tolerance = 5 / math.sqrt(2 * error.size)  # 5 standard errors of a sample standard deviation
    assert abs(error.std() / noise_std - 1) < tolerance
    assert abs(error.mean()) < 5 * noise_std / math.sqrt(error.size)
    assert (noisy >= 0).all()

    dropped = read_sensors(poses, track, SensorConfig(max_range=100.0, dropout=0.3), np.random.default_rng(13))
    lost = np.isinf(dropped).mean()
    assert abs(lost - 0.3) < 5 * math.sqrt(0.3 * 0.7 / dropped.size)
    kept = np.isfinite(dropped)
    assert np.array_equal(dropped[kept], clean[kept])
    assert np.isinf(read_sensors(poses, track, SensorConfig(dropout=1.0), np.random.default_rng(14))).all()


def test_noise_without_rng_is_an_error():
    poses = np.zeros((3, 1))
    with pytest.raises(ValueError, match="no rng"):
        read_sensors(poses, get_track("ellipse"), SensorConfig(noise_std=0.01))


def test_shapes_for_zero_one_and_many_robots():
    track = get_track("ellipse")
    for n in (0, 1, 20):
        poses = track.sample_pose(np.random.default_rng(n), n, where="arena") if n else np.zeros((3, 0))
        readings = read_sensors(poses, track, SensorConfig())
        assert readings.shape == (n, 4) and sensor_states(readings, SensorConfig()).shape == (n, 4)


def test_a_ray_through_a_vertex_counts_and_a_ray_along_a_segment_does_not():
    from qrts_swarm.core.sensors import cast_rays
    square = np.array([[1.0, -1.0, 1.0, 1.0], [1.0, 1.0, -1.0, 1.0],  # x = 1 and y = 1 sides, meeting at (1, 1)
                       [2.0, 0.0, 3.0, 0.0]])  # lies on the ray along +x from the origin
    poses = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, np.pi / 4]])  # heading +x; heading at the corner
    d = cast_rays(poses, np.array([0.0]), square, 10.0)
    assert d[0, 0] == 1.0  # the x = 1 side, not the collinear segment at 2..3
    assert np.isclose(d[1, 0], np.sqrt(2.0))  # through the shared vertex (1, 1)
    assert cast_rays(poses, np.array([np.pi]), square, 10.0).tolist() == [[np.inf], [np.inf]]  # nothing behind
    assert cast_rays(poses, np.array([0.0]), square, 0.5).tolist() == [[np.inf], [np.inf]]  # beyond max_range
