"""Unicycle dynamics and the Robotarium's checks, as rps (robotarium_abc.py, robotarium.py) does them.

One world tick, in rps's order:

    velocities, actuator = clip_wheel_speeds(commanded, robot)    # per-wheel clip, |phi| <= 12.5
    violations += count_violations(poses, robot, actuator)        # rps validates before moving
    poses = unicycle_step(poses, velocities, robot)               # forward Euler, atan2 wrap

poses (3, N): x, y in m, heading in rad; velocities (2, N): linear m/s, angular rad/s.

Collision rule: rps on GitHub (robotarium_python_simulator, the current testbed rule) moves each
centre `collision_offset` = 0.025 m forward along its heading and flags a pair at distance
<= `collision_distance` = 0.135 m; the older rps 0.0.0 on PyPI flags centres <= 0.11 m apart with
no offset, which is RobotConfig(collision_distance=0.11, collision_offset=0.0).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numba
import numpy as np

from qrts_swarm.core import portable
from qrts_swarm.core.config import RobotConfig


@dataclass(frozen=True)
class Violations:
    """Robotarium error counts, summed over the ticks of a run with `+`.

    boundary: robot-ticks with a centre outside the arena; collision: pair-ticks of colliding
    robots; actuator: ticks in which some wheel command exceeded the wheel speed limit.
    """

    boundary: int = 0
    collision: int = 0
    actuator: int = 0

    def __add__(self, other: "Violations") -> "Violations":
        return Violations(self.boundary + other.boundary, self.collision + other.collision,
                          self.actuator + other.actuator)

    def to_dict(self) -> dict[str, int]:
        return asdict(self)


def clip_wheel_speeds(velocities: np.ndarray, robot: RobotConfig) -> tuple[np.ndarray, np.ndarray]:
    """Clip each wheel to +-max_wheel_speed and map back, as the GRITSBot-X firmware does.

    velocities (2, N) [v m/s; w rad/s] -> (clipped (2, N), actuator_violation (N,) bool), where the
    violation flags a robot whose commanded wheel speed exceeds the limit (rps `_validate`).
    """
    return _clip_wheel_speeds(np.ascontiguousarray(velocities, dtype=float), robot.wheel_radius, robot.base_length,
                              robot.max_wheel_speed)


@numba.njit(cache=True, nogil=True)
def _clip_wheel_speeds(velocities, r, l, limit):
    # rps _uni_to_diff and _diff_to_uni, in rps's operation order, so the flags and speeds agree with
    # rps bit for bit (a compiled loop: the same IEEE operations as numpy's, without its per-call cost)
    n = velocities.shape[1]
    clipped = np.empty((2, n))
    violation = np.empty(n, dtype=np.bool_)
    to_wheel = 1 / (2 * r)
    for k in range(n):
        v, w = velocities[0, k], velocities[1, k]
        left, right = (2 * v - l * w) * to_wheel, (2 * v + l * w) * to_wheel
        violation[k] = np.fmax(abs(left), abs(right)) > limit  # either wheel over (fmax: a NaN wheel is not)
        left, right = np.minimum(np.maximum(left, -limit), limit), np.minimum(np.maximum(right, -limit), limit)
        clipped[0, k] = (left + right) * (r / 2)
        clipped[1, k] = (right - left) * (r / l)
    return clipped, violation


def unicycle_step(poses: np.ndarray, velocities: np.ndarray, robot: RobotConfig) -> np.ndarray:
    """One forward-Euler step of time_step s (rps Robotarium.step): new poses (3, N), heading wrapped.

    poses (3, N), velocities (2, N) already clipped; the input arrays are not modified.
    """
    dt = robot.time_step
    heading = poses[2]
    new = np.empty_like(poses, dtype=float)
    # x += dt cos(heading) v, y += dt sin(heading) v, in rps's order, on both rows at once
    step = new[:2]
    step[0], step[1] = portable.cos(heading), portable.sin(heading)
    step *= dt
    step *= velocities[0]
    np.add(poses[:2], step, out=step)  # poses + step, in rps's operand order
    turned = dt * velocities[1]
    np.add(heading, turned, out=turned)
    new[2] = portable.arctan2(portable.sin(turned), portable.cos(turned))
    return new


def count_violations(poses: np.ndarray, robot: RobotConfig,
                     actuator_violation: np.ndarray | None = None) -> Violations:
    """The Robotarium's checks on one tick: poses (3, N) before the step, flags (N,) from clip_wheel_speeds.

    boundary: robots whose centre is outside the arena (strictly, rps `x < x_min or x > x_max ...`);
    collision: pairs i < j whose centres, each moved collision_offset m along its heading, are
    <= collision_distance m apart; actuator: 1 if any robot's wheels were over the limit, else 0
    (rps counts ticks, not robots).
    """
    x_min, x_max, y_min, y_max = robot.arena
    boundary, collision = _count_boundary_and_collisions(np.ascontiguousarray(poses, dtype=float), x_min, x_max,
                                                         y_min, y_max, robot.collision_offset, robot.collision_distance)
    actuator = int(actuator_violation is not None and np.count_nonzero(actuator_violation) > 0)
    return Violations(boundary, collision, actuator)


@numba.njit(cache=True, nogil=True)
def _count_boundary_and_collisions(poses, x_min, x_max, y_min, y_max, offset, distance):
    n = poses.shape[1]
    boundary = 0
    centres = np.empty((2, n))  # each centre moved `offset` along its heading
    for k in range(n):
        x, y = poses[0, k], poses[1, k]
        boundary += x < x_min or x > x_max or y < y_min or y > y_max
        centres[0, k] = math.cos(poses[2, k]) * offset + x
        centres[1, k] = math.sin(poses[2, k]) * offset + y
    collision = 0
    for i in range(n):
        for j in range(i + 1, n):
            collision += math.hypot(centres[0, i] - centres[0, j], centres[1, i] - centres[1, j]) <= distance
    return boundary, collision
