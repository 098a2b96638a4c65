"""rps 2.1's own numerical code, for `qrts-swarm rps --certificates rps` (the Robotarium's exact behaviour).

transformations, controllers, barrier_certificates (cvxopt) and sensors are rps 2.1's modules (MIT,
third_party/robotarium_python_simulator-2.1.0/LICENSE), unchanged but for their imports of each other;
euler_step is its Robotarium.step integration. The drop-in's vectorised versions
(qrts_swarm.robotarium.utilities, the core's unicycle_step) give the same numbers to 1e-12 but not bit
for bit (rps 2.1 takes np.dot and @ per robot, through BLAS, in its own operation order; the rays are
1e-13 m apart), and under a certificate one ulp can grow: with only the certificates swapped for rps
2.1's, consensus_fewer_errors.py (one of the Robotarium's GitHub examples) ends 8.6e-4 m from rps 2.1
after 2969 steps; with all of this package it retraces rps 2.1 bit for bit.
"""

import numpy as np


def euler_step(poses, velocities, robot):
    """rps 2.1's Robotarium.step integration of (3, N) poses by clipped (2, N) velocities over robot.time_step,
    in its operation order (the core's unicycle_step multiplies in another order: an ulp apart); new poses."""
    poses = poses.copy()
    i = np.arange(poses.shape[1])
    temp = robot.time_step * velocities[0, i]
    poses[0, i] += temp * np.cos(poses[2, i])
    poses[1, i] += temp * np.sin(poses[2, i])
    poses[2, i] += robot.time_step * velocities[1, i]
    poses[2, i] = np.arctan2(np.sin(poses[2, i]), np.cos(poses[2, i]))
    return poses
