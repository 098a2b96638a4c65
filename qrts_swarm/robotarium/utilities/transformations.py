"""rps 2.1's rps.utilities.transformations, vectorised: single integrator <-> unicycle.

Shapes as rps: single-integrator velocities and points (2, N), poses (3, N), unicycle commands (2, N)
[v m/s; w rad/s]. Where rps 2.1 agrees with the core (qrts_swarm.core.controllers) the core's
function is returned; where it differs, the difference is named at the function.
"""

from __future__ import annotations

import numpy as np

from qrts_swarm.core import controllers as core


def _check_gains(linear_velocity_gain, angular_velocity_limit):
    assert isinstance(linear_velocity_gain, (int, float)) and linear_velocity_gain > 0, \
        "linear_velocity_gain must be a positive number."
    assert isinstance(angular_velocity_limit, (int, float)) and angular_velocity_limit >= 0, \
        "angular_velocity_limit must be non-negative."


def _check_shapes(dxi, states):
    assert dxi.shape[0] == 2 and states.shape[0] == 3 and dxi.shape[1] == states.shape[1], \
        f"dxi must be 2xN and states 3xN with the same N. Got {dxi.shape} and {states.shape}."


def create_si_to_uni_dynamics(linear_velocity_gain=1, angular_velocity_limit=np.pi):
    """v = k (c dx + s dy); w = limit * atan2(-s dx + c dy, c dx + s dy) / (pi/2).

    rps 2.1 takes the angle from the unscaled projection (the core, as rps 0.0.0, from k times it).
    """
    _check_gains(linear_velocity_gain, angular_velocity_limit)

    def si_to_uni(dxi, states):
        _check_shapes(dxi, states)
        c, s = np.cos(states[2]), np.sin(states[2])
        forward = c * dxi[0] + s * dxi[1]
        return np.vstack((linear_velocity_gain * forward,
                          angular_velocity_limit * np.arctan2(-s * dxi[0] + c * dxi[1], forward) / (np.pi / 2)))

    return si_to_uni


def create_si_to_uni_dynamics_with_backwards_motion(linear_velocity_gain=1, angular_velocity_limit=np.pi):
    """As create_si_to_uni_dynamics, but a robot whose desired direction is behind it drives backwards."""
    _check_gains(linear_velocity_gain, angular_velocity_limit)

    def si_to_uni(dxi, states):
        _check_shapes(dxi, states)
        angle = np.arctan2(dxi[1], dxi[0]) - states[2]
        angle = np.arctan2(np.sin(angle), np.cos(angle))
        forwards = (angle > -np.pi / 2) & (angle < np.pi / 2)
        heading = np.where(forwards, states[2], states[2] + np.pi)
        heading = np.where(forwards, heading, np.arctan2(np.sin(heading), np.cos(heading)))
        c, s = np.cos(heading), np.sin(heading)
        v = linear_velocity_gain * (c * dxi[0] + s * dxi[1])
        w = angular_velocity_limit * np.arctan2(-s * dxi[0] + c * dxi[1], v) / (np.pi / 2)
        return np.vstack((np.where(forwards, v, -v), w))

    return si_to_uni


def create_si_to_uni_mapping(projection_distance=0.05):
    """(si_to_uni_dyn, uni_to_si_states) of the point projection_distance ahead; rps 2.1 does not clip w."""
    return core.create_si_to_uni_mapping(projection_distance=projection_distance, angular_velocity_limit=np.inf)


def create_uni_to_si_mapping(projection_distance=0.05):
    """(uni_to_si_dyn, si_to_uni_states): the projected point's velocity, and the centre back from the point."""
    uni_to_si_dyn = core.create_uni_to_si_dynamics(projection_distance=projection_distance)

    def si_to_uni_states(uni_states, si_states):
        assert uni_states.shape[0] == 3 and si_states.shape[0] == 2 and uni_states.shape[1] == si_states.shape[1], \
            f"uni_states must be 3xN and si_states 2xN. Got {uni_states.shape} and {si_states.shape}."
        return si_states[:2] - projection_distance * np.vstack((np.cos(uni_states[2]), np.sin(uni_states[2])))

    return uni_to_si_dyn, si_to_uni_states
