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
    # rps _uni_to_diff, same operation order so the flags agree with rps bit for bit, both wheels in
    # one (2, N) array: row 0 left 2v - lw, row 1 right 2v + lw (x - (-y) is exactly x + y)
    phi = 2 * v - _LEFT_RIGHT * (l * w)
    phi *= 1 / (2 * r)
    magnitude = np.abs(phi)
    violation = np.fmax(magnitude[0], magnitude[1]) > limit  # either wheel over (fmax: a NaN wheel is not)
    np.minimum(np.maximum(phi, -limit, out=phi), limit, out=phi)  # np.clip, without its wrapper
    # rps _diff_to_uni: row 0 r/2 (left + right), row 1 r/l (right - left)
    clipped = phi + _LEFT_RIGHT * phi[::-1]
    clipped *= _diff_to_uni_scale(r, l)
    return clipped, violation


_LEFT_RIGHT = np.array([[1.0], [-1.0]])  # (2, 1) signs of the left and right wheel rows
_LEFT_RIGHT.setflags(write=False)


@functools.lru_cache(maxsize=64)
def _diff_to_uni_scale(r: float, l: float) -> np.ndarray:
    """(2, 1) column [r / 2; r / l] (cached: the same every tick)."""
    scale = np.array([[r / 2], [r / l]])
    scale.setflags(write=False)  # shared by every call
    return scale


def unicycle_step(poses: np.ndarray, velocities: np.ndarray, robot: RobotConfig) -> np.ndarray:
    """One forward-Euler step of time_step s (rps Robotarium.step): new poses (3, N), heading wrapped.

    poses (3, N), velocities (2, N) already clipped; the input arrays are not modified.
    """
    dt = robot.time_step
    heading = poses[2]
    new = np.empty_like(poses, dtype=float)
    # x += dt cos(heading) v, y += dt sin(heading) v, in rps's order, on both rows at once
    step = new[:2]
    np.cos(heading, out=step[0])
    np.sin(heading, out=step[1])
    step *= dt
    step *= velocities[0]
    np.add(poses[:2], step, out=step)  # poses + step, in rps's operand order
    turned = dt * velocities[1]
    np.add(heading, turned, out=turned)
    np.arctan2(np.sin(turned), np.cos(turned), out=new[2])
    return new


@functools.lru_cache(maxsize=64)
def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Every pair i < j of n robots (cached: the same every tick)."""
    return np.triu_indices(n, 1)


@functools.lru_cache(maxsize=64)
def _arena_bounds(arena: tuple[float, float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) (2, 1) columns [x; y] of the arena (cached: the same every tick)."""
    x_min, x_max, y_min, y_max = arena
    lower, upper = np.array([[x_min], [y_min]], dtype=float), np.array([[x_max], [y_max]], dtype=float)
    lower.setflags(write=False)  # shared by every call
    upper.setflags(write=False)
    return lower, upper


def count_violations(poses: np.ndarray, robot: RobotConfig,
                     actuator_violation: np.ndarray | None = None) -> Violations:
    """The Robotarium's checks on one tick: poses (3, N) before the step, flags (N,) from clip_wheel_speeds.

    boundary: robots whose centre is outside the arena (strictly, rps `x < x_min or x > x_max ...`);
    collision: pairs i < j whose centres, each moved collision_offset m along its heading, are
    <= collision_distance m apart; actuator: 1 if any robot's wheels were over the limit, else 0
    (rps counts ticks, not robots).
    """
    xy, heading = poses[:2], poses[2]
    lower, upper = _arena_bounds(robot.arena)
    out = (xy < lower) | (xy > upper)  # (2, N): x, y out of range
    boundary = np.count_nonzero(out[0] | out[1])
    centres = np.empty((2, heading.shape[0]))  # rows cx, cy: each centre moved along its heading
    np.cos(heading, out=centres[0])
    np.sin(heading, out=centres[1])
    centres *= robot.collision_offset
    centres += xy
    first, second = _pairs(heading.shape[0])
    gaps = centres.take(first, axis=1) - centres.take(second, axis=1)  # (2, pairs)
    collision = np.count_nonzero(np.hypot(gaps[0], gaps[1]) <= robot.collision_distance)
    actuator = int(actuator_violation is not None and np.count_nonzero(actuator_violation) > 0)
    return Violations(int(boundary), int(collision), actuator)
