"""Algorithm 1 (paper §2.5) on constructed scenes: nearby flags, goals ahead, the certificate on all."""

import numpy as np
import pytest

from qrts_swarm.core.avoidance import CollisionAvoidance, nearby_robots
from qrts_swarm.core.config import AvoidanceConfig, RobotConfig
from qrts_swarm.core.dynamics import clip_wheel_speeds, unicycle_step

ROBOT = RobotConfig()


def test_nearby_robots_flags_pairs_closer_than_the_distance():
    poses = np.array([[0.0, 0.2, 1.0, -1.0, -1.305], [0.0, 0.0, 0.5, 0.0, 0.0], [0.0, 1.0, 2.0, 0.0, 0.0]])
    assert nearby_robots(poses, 0.3).tolist() == [True, True, False, False, False]
    assert nearby_robots(poses, 0.31).tolist() == [True, True, False, True, True]


def test_nearby_robots_matches_a_pairwise_loop():
    rng = np.random.default_rng(4)
    poses = np.vstack((rng.uniform(-1.6, 1.6, 40), rng.uniform(-1, 1, 40), rng.uniform(-np.pi, np.pi, 40)))
    expected = [any(np.hypot(*(poses[:2, i] - poses[:2, j])) < 0.3 for j in range(40) if j != i) for i in range(40)]
    flags = nearby_robots(poses)
    assert flags.dtype == bool and flags.tolist() == expected and 0 < flags.sum() < 40


def separation(poses):
    return float(np.hypot(*(poses[:2, 0] - poses[:2, 1])))


def test_head_on_pair_within_range_moves_apart():
    avoidance = CollisionAvoidance(AvoidanceConfig(), ROBOT)
    poses = np.array([[-0.12, 0.12], [0.0, 0.01], [0.0, np.pi]])  # 0.24 m apart, facing each other
    nominal = np.array([[0.12, 0.12], [0.0, 0.0]])  # the learned action: straight on
    separations = [separation(poses)]
    for _ in range(30):
        nearby = nearby_robots(poses, 0.3)
        velocities, _ = clip_wheel_speeds(avoidance(poses, nominal, nearby), ROBOT)
        poses = unicycle_step(poses, velocities, ROBOT)
        separations.append(separation(poses))
    assert separations[1] > separations[0]  # the very first command already opens the gap
    assert min(separations) == separations[0]  # and it never closes below where it started
    assert avoidance.stats.failed == 0 and avoidance.stats.solved > 0


def test_robots_not_nearby_keep_nominal_velocities_when_no_row_is_active():
    avoidance = CollisionAvoidance(AvoidanceConfig(), ROBOT)
    poses = np.array([[-1.0, 0.0, 1.0, 0.0], [0.0, 0.5, 0.0, -0.5], [0.0, 1.0, 2.0, -2.5]])
    nominal = np.array([[0.12, 0.12, 0.12, 0.12], [-1.2, 1.2, 0.0, 1.2]])
    nearby = nearby_robots(poses)
    assert not nearby.any()
    assert np.array_equal(avoidance(poses, nominal, nearby), nominal)
    assert avoidance.stats.skipped_feasible == 1


def test_far_robot_keeps_its_nominal_velocity_while_a_pair_avoids():
    avoidance = CollisionAvoidance(AvoidanceConfig(), ROBOT)
    poses = np.array([[-0.12, 0.12, 1.0], [0.0, 0.0, 0.6], [0.0, np.pi, 0.5]])
    nominal = np.array([[0.12, 0.12, 0.12], [0.0, 0.0, 1.2]])
    nearby = nearby_robots(poses)
    assert nearby.tolist() == [True, True, False]
    velocities = avoidance(poses, nominal, nearby)
    np.testing.assert_allclose(velocities[:, 2], nominal[:, 2], atol=1e-6)  # its rows are inactive
    assert velocities[0, 0] < 0.12 and velocities[0, 1] < 0.12


@pytest.mark.parametrize("goal_distance", [0.3, 0.1])
def test_without_certificate_nearby_robots_head_for_the_goal_ahead(goal_distance):
    config = AvoidanceConfig(certificate=False, goal_distance=goal_distance)
    avoidance = CollisionAvoidance(config, ROBOT)
    poses = np.array([[0.0, 0.2, 1.0], [0.0, 0.0, 0.6], [0.3, 2.0, 0.5]])
    nominal = np.array([[0.1, 0.1, 0.1], [1.2, -1.2, 1.2]])
    velocities = avoidance(poses, nominal, nearby_robots(poses))
    # goal straight ahead: the si controller's speed min(distance, 0.15), no turn
    expected_speed = min(goal_distance, config.velocity_magnitude_limit)
    np.testing.assert_allclose(velocities[:, :2], [[expected_speed] * 2, [0.0, 0.0]], atol=1e-12)
    assert np.array_equal(velocities[:, 2], nominal[:, 2])
    assert avoidance.stats.calls == 0


def test_scope_avoiding_leaves_every_other_robot_exactly_nominal_even_at_the_arena_edge():
    # robot 2 drives at the wall 0.1 m away: the certificate on all robots would slow it down
    poses = np.array([[-0.12, 0.12, 1.5], [0.0, 0.0, 0.0], [0.0, np.pi, 0.0]])
    nominal = np.array([[0.12, 0.12, 0.12], [0.0, 0.0, 0.0]])
    nearby = nearby_robots(poses)
    everywhere = CollisionAvoidance(AvoidanceConfig(), ROBOT)(poses, nominal, nearby)
    local = CollisionAvoidance(AvoidanceConfig(certificate_scope="avoiding"), ROBOT)(poses, nominal, nearby)
    assert everywhere[0, 2] < 0.12  # the boundary row binds
    assert np.array_equal(local[:, 2], nominal[:, 2])
    assert local[0, 0] < 0.12 and local[0, 1] < 0.12  # the pair still avoids each other


def test_without_the_arena_boundary_a_robot_may_drive_at_the_wall():
    poses = np.array([[1.5], [0.0], [0.0]])
    nominal = np.array([[0.12], [0.0]])
    with_boundary = CollisionAvoidance(AvoidanceConfig(), ROBOT)(poses, nominal, np.array([False]))
    without = CollisionAvoidance(AvoidanceConfig(arena_boundary=False), ROBOT)(poses, nominal, np.array([False]))
    assert with_boundary[0, 0] < 0.12
    assert np.array_equal(without, nominal)
