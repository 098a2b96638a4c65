"""Unicycle dynamics, wheel clipping and violation counts against rps (the Robotarium simulator)."""

import math

import matplotlib

matplotlib.use("Agg")  # rps imports pyplot; never open a window

import numpy as np
import pytest
from rps.robotarium import Robotarium

from qrts_swarm.core.config import RobotConfig
from qrts_swarm.core.dynamics import Violations, clip_wheel_speeds, count_violations, unicycle_step

ROBOT = RobotConfig()
# rps 0.0.0 as installed from PyPI: centres <= robot diameter apart, no forward offset
PYPI_RPS_ROBOT = RobotConfig(collision_distance=0.11, collision_offset=0.0)


def make_rps(poses):
    return Robotarium(number_of_robots=poses.shape[1], show_figure=False, sim_in_real_time=False,
                      initial_conditions=poses.copy())


# ---- wheel clipping -------------------------------------------------------------------------

def test_full_speed_straight_is_exactly_at_the_limit_and_not_clipped():
    # phi_L = phi_R = 2 * 0.2 / (2 * 0.016) = 12.5 rad/s: at the limit, not over it
    velocities = np.array([[0.2], [0.0]])
    clipped, violation = clip_wheel_speeds(velocities, ROBOT)
    np.testing.assert_allclose(clipped, velocities, rtol=0, atol=1e-15)
    assert not violation[0]


def test_fast_turn_clips_the_outer_wheel():
    # v = 0.2, w = 2: phi_L = (0.4 - 0.21) / 0.032 = 5.9375, phi_R = (0.4 + 0.21) / 0.032 = 19.0625
    # phi_R -> 12.5; v = 0.016 / 2 * (5.9375 + 12.5) = 0.1475; w = 0.016 / 0.105 * (12.5 - 5.9375) = 1.0
    clipped, violation = clip_wheel_speeds(np.array([[0.2], [2.0]]), ROBOT)
    np.testing.assert_allclose(clipped[:, 0], [0.1475, 1.0], rtol=1e-12)
    assert violation[0]


def test_spin_in_place_and_reverse_clip_both_wheels():
    # spin w = 5: phi = -/+ 0.105 * 5 / 0.032 = -/+16.40625 -> -/+12.5; v = 0; w = 0.016 * 25 / 0.105
    # reverse v = -0.3: phi = -0.6 / 0.032 = -18.75 on both -> -12.5; v = -0.2, w = 0
    clipped, violation = clip_wheel_speeds(np.array([[0.0, -0.3, 0.1], [5.0, 0.0, 0.5]]), ROBOT)
    np.testing.assert_allclose(clipped[:, 0], [0.0, 0.4 / 0.105], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(clipped[:, 1], [-0.2, 0.0], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(clipped[:, 2], [0.1, 0.5], rtol=1e-12)  # 7.07 and 5.43 rad/s: untouched
    assert violation.tolist() == [True, True, False]


def test_actuator_flags_agree_with_rps_validate_on_random_commands():
    rng = np.random.default_rng(1)
    velocities = np.vstack([rng.uniform(-0.25, 0.25, 200), rng.uniform(-4, 4, 200)])
    _, violation = clip_wheel_speeds(velocities, ROBOT)
    sim = make_rps(np.zeros((3, 1)))
    for i in range(velocities.shape[1]):
        sim.velocities = velocities[:, i:i + 1]
        assert ("actuator" in sim._validate(errors={})) == violation[i]
    assert 0 < violation.sum() < violation.size  # both kinds occurred


# ---- dynamics -------------------------------------------------------------------------------

def test_unicycle_step_is_bit_identical_to_rps_step_over_many_steps_where_numpy_takes_the_c_librarys_arctan2():
    """rps wraps headings with numpy's arctan2, which on AVX-512 is numpy's own kernel, not the C library's that
    our step takes on every CPU (core/portable.py): so rps is compared with those kernels off, in a subprocess."""
    import os
    import subprocess
    import sys

    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    wide = [f for f in __cpu_dispatch__ if (f.startswith("AVX512") or f == "X86_V4") and __cpu_features__.get(f)]
    if wide and os.environ.get("NPY_DISABLE_CPU_FEATURES") is None:
        done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                               f"{__file__}::test_unicycle_step_is_bit_identical_to_rps_step_over_many_steps_where_numpy_takes_the_c_librarys_arctan2"],
                              env={**os.environ, "NPY_DISABLE_CPU_FEATURES": " ".join(wide)}, capture_output=True,
                              text=True, timeout=300)
        assert done.returncode == 0, done.stdout[-3000:]
        return
    rng = np.random.default_rng(2)
    n = 12
    poses = np.vstack([rng.uniform(-1.5, 1.5, n), rng.uniform(-0.9, 0.9, n),
                       np.r_[rng.uniform(-math.pi, math.pi, n - 2), math.pi - 1e-3, -math.pi + 1e-3]])
    sim = make_rps(poses)
    ours = poses.copy()
    for _ in range(50):
        velocities, _ = clip_wheel_speeds(np.vstack([rng.uniform(-0.2, 0.2, n), rng.uniform(-3.6, 3.6, n)]), ROBOT)
        sim.get_poses()
        sim.velocities = velocities.copy()
        sim.step()
        ours = unicycle_step(ours, velocities, ROBOT)
        assert np.array_equal(ours, sim.poses)
    assert np.all(np.abs(ours[2]) <= math.pi)


def test_heading_wraps_across_pi():
    poses = np.array([[0.0], [0.0], [math.pi - 0.01]])
    stepped = unicycle_step(poses, np.array([[0.0], [1.0]]), ROBOT)  # turns by +0.033 rad
    assert stepped[2, 0] == pytest.approx(-math.pi + 0.023, abs=1e-12)
    assert poses[2, 0] == math.pi - 0.01  # the input is not modified


# ---- violations -----------------------------------------------------------------------------

def upstream_rps_collisions(poses, robot):
    """rps on GitHub (robotarium_abc._validate): the double loop, counting each colliding pair once."""
    count = 0
    for j in range(poses.shape[1] - 1):
        for k in range(j + 1, poses.shape[1]):
            first = poses[:2, j] + robot.collision_offset * np.array([np.cos(poses[2, j]), np.sin(poses[2, j])])
            second = poses[:2, k] + robot.collision_offset * np.array([np.cos(poses[2, k]), np.sin(poses[2, k])])
            count += np.linalg.norm(first - second) <= robot.collision_distance
    return count


def test_two_robots_013_apart_collide_with_the_offset_rule():
    side_by_side = np.array([[0.0, 0.13], [0.0, 0.0], [math.pi / 2, math.pi / 2]])  # offsets parallel
    assert count_violations(side_by_side, ROBOT).collision == 1
    back_to_back = np.array([[0.0, 0.13], [0.0, 0.0], [math.pi, 0.0]])  # offset centres 0.18 apart
    assert count_violations(back_to_back, ROBOT).collision == 0
    assert count_violations(side_by_side, PYPI_RPS_ROBOT).collision == 0  # 0.13 > 0.11


def test_robot_outside_the_arena_is_a_boundary_violation():
    poses = np.array([[1.7, 1.6, 0.0, -1.6001], [0.0, 0.0, -1.0, 0.5], [0.0, 0.0, 0.0, 0.0]])
    # 1.7 and -1.6001 are out; 1.6 and y = -1.0 are on the edge, which rps accepts (strict test)
    assert count_violations(poses, ROBOT).boundary == 2


def test_counts_agree_with_installed_rps_validate_on_random_crowds():
    rng = np.random.default_rng(3)
    for _ in range(20):
        n = 15
        poses = np.vstack([rng.uniform(-1.8, 1.8, n) * 0.3, rng.uniform(-1.2, 1.2, n) * 0.3,
                           rng.uniform(-math.pi, math.pi, n)])
        poses[0, :3] = [1.65, -1.7, 0.0]
        poses[1, 2] = 1.05
        errors = make_rps(poses)._validate(errors={})
        ours = count_violations(poses, PYPI_RPS_ROBOT)
        assert ours.boundary == errors.get("boundary", 0) == 3
        assert ours.collision == errors.get("collision", 0)
        assert count_violations(poses, ROBOT).collision == upstream_rps_collisions(poses, ROBOT)


def test_actuator_counts_ticks_and_violations_accumulate():
    poses = np.array([[0.0, 1.0], [0.0, 0.0], [0.0, 0.0]])
    assert count_violations(poses, ROBOT, np.array([True, True])).actuator == 1
    assert count_violations(poses, ROBOT, np.array([False, False])).actuator == 0
    assert count_violations(poses, ROBOT).actuator == 0
    total = Violations() + Violations(1, 2, 3) + Violations(4, 5, 6)
    assert total == Violations(5, 7, 9)
    assert total.to_dict() == {"boundary": 5, "collision": 7, "actuator": 9}
