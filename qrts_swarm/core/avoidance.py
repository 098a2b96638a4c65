"""The paper's collision avoidance (§2.5, Algorithm 1), for the whole swarm at once.

A robot with another robot within `nearby_distance` (0.3 m) pauses learning and heads for a goal
`goal_distance` (0.3 m) ahead along its heading: si position controller -> si-to-unicycle
dynamics. The other robots keep their nominal (learned-action) velocities. Then the robust
barrier certificate with the arena boundary (rps's
create_unicycle_differential_drive_barrier_certificate_with_boundary, the paper's
create_uni_barrier_certificate2) filters every robot's command, so no pair collides.

    nearby = nearby_robots(poses, cfg.avoidance.nearby_distance)      # (N,) bool
    avoidance = CollisionAvoidance(cfg.avoidance, cfg.robot)
    velocities = avoidance(poses, nominal, nearby)                     # (2, N) [v m/s; w rad/s]
    avoidance.stats                                                    # certificate outcome counts
"""

from __future__ import annotations

import math

import numba
import numpy as np

from qrts_swarm.core import portable
from qrts_swarm.core.certificates import (CertificateStats,
                                          create_unicycle_differential_drive_barrier_certificate_with_boundary)
from qrts_swarm.core.config import AvoidanceConfig, RobotConfig
from qrts_swarm.core.controllers import create_si_position_controller, create_si_to_uni_dynamics


def nearby_robots(poses: np.ndarray, distance: float = 0.3) -> np.ndarray:
    """(N,) bool: True where another robot's centre is closer than `distance` m. poses (3, N) or (2, N)."""
    return _nearby_robots(np.ascontiguousarray(poses[:2], dtype=float), float(distance))


@numba.njit(cache=True, nogil=True)
def _nearby_robots(xy, distance):
    n = xy.shape[1]
    nearby = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        for j in range(i + 1, n):
            if math.hypot(xy[0, i] - xy[0, j], xy[1, i] - xy[1, j]) < distance:
                nearby[i] = nearby[j] = True
    return nearby


class CollisionAvoidance:
    """Algorithm 1 for robots flagged nearby, then the robust certificate on all robots (or on those only)."""

    def __init__(self, avoidance: AvoidanceConfig, robot: RobotConfig):
        self.config = avoidance
        self.position_controller = create_si_position_controller(
            velocity_magnitude_limit=avoidance.velocity_magnitude_limit)
        self.si_to_uni_dynamics = create_si_to_uni_dynamics()
        self.certificate = create_unicycle_differential_drive_barrier_certificate_with_boundary(
            disturbance=avoidance.disturbance, wheel_vel_limit=robot.max_wheel_speed,
            base_length=robot.base_length, wheel_radius=robot.wheel_radius,
            projection_distance=avoidance.projection_distance, barrier_gain=avoidance.barrier_gain,
            safety_radius=avoidance.safety_radius,
            boundary_points=np.array(robot.arena, dtype=float) if avoidance.arena_boundary else None)

    @property
    def stats(self) -> CertificateStats:
        """Outcome counts of the certificate (calls, solved, skipped_feasible, slack_used, failed)."""
        return self.certificate.stats

    def __call__(self, poses: np.ndarray, nominal: np.ndarray, nearby: np.ndarray) -> np.ndarray:
        """poses (3, N), nominal (2, N) [v m/s; w rad/s], nearby (N,) bool -> safe velocities (2, N)."""
        velocities = np.array(nominal, dtype=float)
        nearby = np.asarray(nearby, dtype=bool)
        if nearby.any():
            pose = poses[:, nearby]
            heading = np.empty((2, pose.shape[1]))
            heading[0], heading[1] = portable.cos(pose[2]), portable.sin(pose[2])
            goals = pose[:2] + self.config.goal_distance * heading  # Algorithm 1: ahead along the heading
            dxi = self.position_controller(pose[:2], goals)
            velocities[:, nearby] = self.si_to_uni_dynamics(dxi, pose)
        if self.config.certificate and self.config.certificate_scope == "all":
            velocities = self.certificate(velocities, poses)
        elif self.config.certificate and nearby.any():  # scope "avoiding": only the robots Algorithm 1 took over
            velocities[:, nearby] = self.certificate(velocities[:, nearby], poses[:, nearby])
        return velocities
