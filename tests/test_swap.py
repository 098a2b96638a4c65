"""20 robots swap to the opposite side of an ellipse through the robust certificate, stepped like
the Robotarium: si position controller -> si_to_uni -> robust certificate with boundary -> wheel
clip -> unicycle Euler step (0.033 s), 2500 steps. No collision (rps's rule: 0.135 m after moving
each centre 0.025 m forward), no robot outside the arena, no wheel over its limit, and most robots
arrive."""

import numpy as np

from qrts_swarm.core.certificates import create_unicycle_differential_drive_barrier_certificate_with_boundary
from qrts_swarm.core.config import RobotConfig
from qrts_swarm.core.controllers import create_si_position_controller, create_si_to_uni_dynamics
from qrts_swarm.core.dynamics import Violations, clip_wheel_speeds, count_violations, unicycle_step

N_ROBOTS = 20
STEPS = 2500
ARRIVED = 0.1  # m from the goal


def test_twenty_robots_swap_sides_without_collisions():
    robot = RobotConfig()
    rng = np.random.default_rng(1)
    angles = np.linspace(0, 2 * np.pi, N_ROBOTS, endpoint=False)
    start = np.vstack((1.35 * np.cos(angles), 0.85 * np.sin(angles)))
    goals = -start  # the opposite side: every path crosses the middle
    poses = np.vstack((start, angles + np.pi + rng.uniform(-0.3, 0.3, N_ROBOTS)))
    position_controller = create_si_position_controller()
    si_to_uni = create_si_to_uni_dynamics()
    certificate = create_unicycle_differential_drive_barrier_certificate_with_boundary()
    violations = Violations()
    closest = np.inf
    for _ in range(STEPS):
        dxu = certificate(si_to_uni(position_controller(poses[:2], goals), poses), poses)
        velocities, actuator = clip_wheel_speeds(dxu, robot)
        violations = violations + count_violations(poses, robot, actuator)
        poses = unicycle_step(poses, velocities, robot)
        gaps = np.hypot(*(poses[:2, :, None] - poses[:2, None, :]))
        closest = min(closest, gaps[np.triu_indices(N_ROBOTS, 1)].min())
    violations = violations + count_violations(poses, robot)
    assert violations == Violations(boundary=0, collision=0, actuator=0), violations
    assert closest > robot.collision_distance
    arrived = np.linalg.norm(poses[:2] - goals, axis=0) < ARRIVED
    assert np.count_nonzero(arrived) >= 0.75 * N_ROBOTS
    stats = certificate.stats
    assert stats.calls == STEPS and stats.failed == 0 and stats.solved > STEPS // 2
