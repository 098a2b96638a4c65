"""The Robotarium's controllers and single-integrator <-> unicycle transformations, vectorised.

Same factory names, arguments, defaults and array shapes as rps (rps/utilities/controllers.py and
transformations.py), so an rps script gets the same numbers:

    si_position_controller = create_si_position_controller()
    si_to_uni_dyn = create_si_to_uni_dynamics()
    dxi = si_position_controller(x[:2], goals)      # (2, N) m/s
    dxu = si_to_uni_dyn(dxi, x)                     # (2, N) [v m/s; w rad/s]

Shapes: poses (3, N) [x m; y m; heading rad]; single-integrator states and velocities (2, N);
unicycle velocities (2, N) [linear m/s; angular rad/s]. Inputs are never modified in place.
Factory arguments are checked with ValueError (rps uses assert).
"""

from __future__ import annotations

import numpy as np

from qrts_swarm.core import portable


def limit_magnitude(vectors: np.ndarray, limit: float) -> np.ndarray:
    """A copy of `vectors` (2, N) with every column longer than `limit` scaled down to length `limit`."""
    norms = np.linalg.norm(vectors, axis=0)
    too_long = norms > limit
    scaled = np.array(vectors, dtype=float)
    scaled[:, too_long] *= limit / norms[too_long]  # rps's operation, so results agree bit for bit
    return scaled


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


def create_si_position_controller(x_velocity_gain=1, y_velocity_gain=1, velocity_magnitude_limit=0.15):
    """Proportional single-integrator position controller (rps): u = K (goal - x), norm-clipped.

    -> si_position_controller(xi (2, N) m, positions (2, N) m goals) -> dxi (2, N) m/s
    """
    _require(x_velocity_gain > 0 and y_velocity_gain > 0, "velocity gains must be positive")
    _require(velocity_magnitude_limit >= 0, "velocity_magnitude_limit must not be negative")
    gains = np.array([[x_velocity_gain], [y_velocity_gain]], dtype=float)

    def si_position_controller(xi, positions):
        return limit_magnitude(gains * (positions - xi), velocity_magnitude_limit)

    return si_position_controller


def create_si_to_uni_dynamics(linear_velocity_gain=1, angular_velocity_limit=np.pi):
    """Single-integrator velocity -> unicycle command (rps): v = k (c dx + s dy), w from the heading error.

    w = angular_velocity_limit * atan2(-s dx + c dy, v) / (pi/2), so |w| <= 2 * angular_velocity_limit
    when the desired direction is behind the robot (rps's formula, kept as is).
    -> si_to_uni_dyn(dxi (2, N) m/s, poses (3, N)) -> dxu (2, N)
    """
    _require(linear_velocity_gain > 0, "linear_velocity_gain must be positive")
    _require(angular_velocity_limit >= 0, "angular_velocity_limit must not be negative")

    def si_to_uni_dyn(dxi, poses):
        cos_h, sin_h = portable.cos(poses[2]), portable.sin(poses[2])
        dxu = np.empty((2, dxi.shape[1]))
        dxu[0] = linear_velocity_gain * (cos_h * dxi[0] + sin_h * dxi[1])
        dxu[1] = angular_velocity_limit * portable.arctan2(-sin_h * dxi[0] + cos_h * dxi[1], dxu[0]) / (np.pi / 2)
        return dxu

    return si_to_uni_dyn


def create_si_to_uni_mapping(projection_distance=0.05, angular_velocity_limit=np.pi):
    """The near-identity diffeomorphism of rps: a point `projection_distance` m ahead of each robot.

    -> (si_to_uni_dyn(dxi (2, N), poses (3, N)) -> dxu (2, N), with |w| clipped to angular_velocity_limit,
        uni_to_si_states(poses (3, N)) -> projected points (2, N) m)
    """
    _require(projection_distance > 0, "projection_distance must be positive")
    _require(angular_velocity_limit >= 0, "angular_velocity_limit must not be negative")

    def si_to_uni_dyn(dxi, poses):
        cos_h, sin_h = portable.cos(poses[2]), portable.sin(poses[2])
        dxu = np.empty((2, dxi.shape[1]))
        dxu[0] = cos_h * dxi[0] + sin_h * dxi[1]
        dxu[1] = (1 / projection_distance) * (-sin_h * dxi[0] + cos_h * dxi[1])
        dxu[1] = np.clip(dxu[1], -angular_velocity_limit, angular_velocity_limit)
        return dxu

    def uni_to_si_states(poses):
        return poses[:2] + projection_distance * np.vstack((portable.cos(poses[2]), portable.sin(poses[2])))

    return si_to_uni_dyn, uni_to_si_states


def create_uni_to_si_dynamics(projection_distance=0.05):
    """Unicycle command -> velocity of the projected point (rps): [c, -l s; s, l c] [v; w].

    -> uni_to_si_dyn(dxu (2, N), poses (3, N)) -> dxi (2, N) m/s
    """
    _require(projection_distance > 0, "projection_distance must be positive")

    def uni_to_si_dyn(dxu, poses):
        cos_h, sin_h = portable.cos(poses[2]), portable.sin(poses[2])
        dxi = np.empty((2, dxu.shape[1]))
        dxi[0] = cos_h * dxu[0] - projection_distance * sin_h * dxu[1]
        dxi[1] = sin_h * dxu[0] + projection_distance * cos_h * dxu[1]
        return dxi

    return uni_to_si_dyn


def create_clf_unicycle_position_controller(linear_velocity_gain=0.8, angular_velocity_gain=3):
    """Control-Lyapunov unicycle position controller (rps): drives each robot to a point.

    -> position_uni_clf_controller(states (3, N) poses, positions (2, N) m goals) -> dxu (2, N)
    """
    _require(linear_velocity_gain >= 0 and angular_velocity_gain >= 0, "gains must not be negative")

    def position_uni_clf_controller(states, positions):
        error = positions - states[:2]
        heading_error = portable.arctan2(error[1], error[0]) - states[2]
        distance = np.linalg.norm(error, axis=0)
        return np.vstack((linear_velocity_gain * distance * portable.cos(heading_error),
                          angular_velocity_gain * distance * portable.sin(heading_error)))

    return position_uni_clf_controller
