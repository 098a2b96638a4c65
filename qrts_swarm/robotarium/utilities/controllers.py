"""rps 2.1's rps.utilities.controllers, vectorised over robots (rps loops over them in Python).

Same names, arguments and defaults as rps 2.1 (whose si gains are 0.8, the core's and rps 0.0.0's 1).
"""

from __future__ import annotations

import numpy as np

from qrts_swarm.core import controllers as core
from qrts_swarm.robotarium.utilities.transformations import create_si_to_uni_dynamics, create_si_to_uni_mapping


def create_si_position_controller(x_velocity_gain=0.8, y_velocity_gain=0.8, velocity_magnitude_limit=0.15):
    """dx = K (goal - x), norm-clipped to velocity_magnitude_limit: the core's controller, rps 2.1's gains."""
    return core.create_si_position_controller(x_velocity_gain, y_velocity_gain, velocity_magnitude_limit)


def create_uni_position_controller(x_velocity_gain=0.8, y_velocity_gain=0.8, velocity_magnitude_limit=0.15,
                                   projection_distance=0.03):
    """The si position controller on the point projection_distance ahead, mapped to (v, w)."""
    si_controller = create_si_position_controller(x_velocity_gain, y_velocity_gain, velocity_magnitude_limit)
    si_to_uni_dyn, uni_to_si_states = create_si_to_uni_mapping(projection_distance=projection_distance)

    def position_controller_uni(states, poses):
        assert states.shape[0] == 3 and poses.shape[0] == 2 and poses.shape[1] == states.shape[1], \
            "states must be 3xN and poses 2xN with the same N."
        return si_to_uni_dyn(si_controller(uni_to_si_states(states), poses), states)

    return position_controller_uni


def _wrap(angle):
    return np.arctan2(np.sin(angle), np.cos(angle))


def create_pose_controller_clf(approach_angle_gain=1, desired_angle_gain=2.7, rotation_error_gain=1,
                               wheel_velocity_limit=10.0, wheel_radius=0.016, base_length=0.105):
    """Control-Lyapunov pose controller: (v, w) to each goal pose, scaled down so no wheel exceeds the limit."""
    gamma, k, h = approach_angle_gain, desired_angle_gain, rotation_error_gain
    to_wheels = np.linalg.inv(np.array([[wheel_radius / 2, wheel_radius / 2],
                                        [-wheel_radius / base_length, wheel_radius / base_length]]))

    def controller_clf(states, poses):
        assert states.shape[0] == 3 and poses.shape[0] == 3 and poses.shape[1] == states.shape[1], \
            "states and poses must be 3xN with the same N."
        c, s = np.cos(-poses[2]), np.sin(-poses[2])
        dx, dy = poses[0] - states[0], poses[1] - states[1]
        ex, ey = c * dx - s * dy, s * dx + c * dy  # the error in the goal's frame
        e = np.hypot(ex, ey)
        theta = np.arctan2(ey, ex)
        alpha = _wrap(theta - (states[2] - poses[2]))
        with np.errstate(invalid="ignore", divide="ignore"):
            sinc = np.where(np.abs(alpha) < 1e-6, 1.0, np.sin(alpha) / alpha)
        dxu = np.vstack((gamma * e * np.cos(alpha), k * alpha + gamma * (np.cos(alpha) * sinc) * (alpha + h * theta)))
        peak = np.max(np.abs(to_wheels @ dxu), axis=0)
        over = peak > wheel_velocity_limit
        dxu[:, over] *= wheel_velocity_limit / peak[over]
        return dxu

    return controller_clf


def create_pose_controller_hybrid(linear_velocity_gain=0.8, angular_velocity_limit=np.pi,
                                  velocity_magnitude_limit=0.15, position_error=0.03,
                                  position_epsilon=0.01, rotation_error=0.05):
    """Two phases per robot: APPROACH the position (si controller mapped to (v, w)), then ROTATE in place.

    Keeps each robot's phase between calls (rps's closure state), or takes and returns it
    (in_approach_state) as rps does.
    """
    si_to_uni = create_si_to_uni_dynamics(linear_velocity_gain=linear_velocity_gain,
                                          angular_velocity_limit=angular_velocity_limit)
    internal = {"approach_state": np.array([])}

    def controller_hybrid(states, poses, in_approach_state=None):
        n = states.shape[1]
        if in_approach_state is not None:
            approach_state = in_approach_state
        else:
            if internal["approach_state"].shape[0] != n:
                internal["approach_state"] = np.ones(n)
            approach_state = internal["approach_state"]
        to_goal = poses[:2] - states[:2]
        distance = np.linalg.norm(to_goal, axis=0)
        heading_error = _wrap(poses[2] - states[2])
        approach = (approach_state != 0) & (distance > position_error - position_epsilon)
        rotate = ~approach & (np.abs(heading_error) > rotation_error)
        dxu = np.zeros((2, n))
        far = approach & (distance > velocity_magnitude_limit)
        to_goal[:, far] = velocity_magnitude_limit * to_goal[:, far] / distance[far]  # rps's order of operations
        dxu[:, approach] = si_to_uni(to_goal[:, approach], states[:, approach])
        approach_state[rotate] = (distance[rotate] > position_error).astype(float)
        dxu[1, rotate] = 2 * heading_error[rotate]
        if in_approach_state is not None:
            return dxu, approach_state
        return dxu

    return controller_hybrid


def _parked(controller, position_error, rotation_error):
    """controller with the commands of robots already at their goal pose set to zero."""

    def parking(states, poses):
        dxu = controller(states, poses)
        at_position = np.linalg.norm(states[:2] - poses[:2], axis=0) < position_error
        dxu[:, at_position & (np.abs(_wrap(states[2] - poses[2])) < rotation_error)] = 0
        return dxu

    return parking


def create_pose_parking_controller_clf(approach_angle_gain=1, desired_angle_gain=2.7, rotation_error_gain=1,
                                       wheel_velocity_limit=10.0, wheel_radius=0.016, base_length=0.105,
                                       position_error=0.05, rotation_error=0.2):
    """create_pose_controller_clf, zero for robots within position_error and rotation_error of their goal."""
    return _parked(create_pose_controller_clf(approach_angle_gain, desired_angle_gain, rotation_error_gain,
                                              wheel_velocity_limit, wheel_radius, base_length),
                   position_error, rotation_error)


def create_pose_parking_controller_hybrid(linear_velocity_gain=0.8, angular_velocity_limit=np.pi,
                                          velocity_magnitude_limit=0.15, position_error=0.05,
                                          position_epsilon=0.01, rotation_error=0.2):
    """create_pose_controller_hybrid, zero for robots within position_error and rotation_error of their goal."""
    return _parked(create_pose_controller_hybrid(linear_velocity_gain, angular_velocity_limit, velocity_magnitude_limit,
                                                 position_error, position_epsilon, rotation_error),
                   position_error, rotation_error)
