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

import functools
from dataclasses import asdict, dataclass

import numpy as np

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
    r, l, limit = robot.wheel_radius, robot.base_length, robot.max_wheel_speed
    v, w = velocities[0], velocities[1]
    # rps _uni_to_diff, same operation order so the flags agree with rps bit for bit
    phi_left = 1 / (2 * r) * (2 * v - l * w)
    phi_right = 1 / (2 * r) * (2 * v + l * w)
    violation = (np.abs(phi_left) > limit) | (np.abs(phi_right) > limit)
    phi_left = np.clip(phi_left, -limit, limit)
    phi_right = np.clip(phi_right, -limit, limit)
    # rps _diff_to_uni
    clipped = np.vstack((r / 2 * (phi_left + phi_right), r / l * (phi_right - phi_left)))
    return clipped, violation


def unicycle_step(poses: np.ndarray, velocities: np.ndarray, robot: RobotConfig) -> np.ndarray:
    """One forward-Euler step of time_step s (rps Robotarium.step): new poses (3, N), heading wrapped.

    poses (3, N), velocities (2, N) already clipped; the input arrays are not modified.
    """
    dt = robot.time_step
    heading = poses[2]
    new = np.empty_like(poses, dtype=float)
    new[0] = poses[0] + dt * np.cos(heading) * velocities[0]
    new[1] = poses[1] + dt * np.sin(heading) * velocities[0]
    turned = poses[2] + dt * velocities[1]
    new[2] = np.arctan2(np.sin(turned), np.cos(turned))
    return new


@functools.lru_cache(maxsize=64)
def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Every pair i < j of n robots (cached: the same every tick)."""
    return np.triu_indices(n, 1)


def count_violations(poses: np.ndarray, robot: RobotConfig,
                     actuator_violation: np.ndarray | None = None) -> Violations:
    """The Robotarium's checks on one tick: poses (3, N) before the step, flags (N,) from clip_wheel_speeds.

    boundary: robots whose centre is outside the arena (strictly, rps `x < x_min or x > x_max ...`);
    collision: pairs i < j whose centres, each moved collision_offset m along its heading, are
    <= collision_distance m apart; actuator: 1 if any robot's wheels were over the limit, else 0
    (rps counts ticks, not robots).
    """
    x_min, x_max, y_min, y_max = robot.arena
    x, y, heading = poses[0], poses[1], poses[2]
    boundary = np.count_nonzero((x < x_min) | (x > x_max) | (y < y_min) | (y > y_max))
    cx = x + robot.collision_offset * np.cos(heading)
    cy = y + robot.collision_offset * np.sin(heading)
    first, second = _pairs(len(x))
    collision = np.count_nonzero(np.hypot(cx[first] - cx[second], cy[first] - cy[second]) <= robot.collision_distance)
    actuator = int(actuator_violation is not None and bool(np.any(actuator_violation)))
    return Violations(int(boundary), int(collision), actuator)
