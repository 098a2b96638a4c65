"""rps 2.1's ARobotarium (rps/robotarium_abc.py): the testbed's constants, the checks, the sensor getters, the figure.

The constants are rps 2.1's, and where they differ from qrts_swarm.core's RobotConfig (the world we
train on, the PyPI rps 0.0.0) rps 2.1 wins here, so a script sees the numbers it sees under rps 2.1:
the wheel base is 0.11 m (ours 0.105). `ROBOT` is that RobotConfig, for the core's dynamics.
"""

from __future__ import annotations

import math

import numpy as np

from qrts_swarm.core.config import RobotConfig

_CORE = RobotConfig()


class ARobotarium:
    """The base of Robotarium: constants (class attributes, as scripts read them: r.BOUNDARIES ...)."""

    TIME_STEP = _CORE.time_step  # s
    MAX_LINEAR_VELOCITY = 0.2  # m/s
    ROBOT_DIAMETER = _CORE.diameter  # m
    WHEEL_RADIUS = _CORE.wheel_radius  # m
    BASE_LENGTH = 0.11  # m: rps 2.1's (core's RobotConfig, like rps 0.0.0: 0.105)
    COLLISION_DIAMETER = _CORE.collision_distance  # m
    COLLISION_OFFSET = _CORE.collision_offset  # m
    BOUNDARIES = np.array(_CORE.arena)  # m [x_min, x_max, y_min, y_max]
    CENTER_OFFSET = 0.01  # m: the distance sensors' origin, forward of the centre

    DISTANCE_SENSOR_ERROR = 0.03  # fractional
    DISTANCE_SENSOR_DROPOUT_PROB = 0.035
    DISTANCE_SENSOR_OUTLIER_PROB = 0.014
    DISTANCE_SENSOR_RANGE = 1.2  # m
    DISTANCE_SENSORS_ORIENTATION = np.array([
        [-0.04, 0.0, 0.04, 0.05, 0.04, 0.0, -0.04],
        [0.04, 0.06, 0.05, 0.0, -0.05, -0.06, -0.04],
        [math.pi, math.pi / 2, math.pi / 4, 0.0, -math.pi / 4, -math.pi / 2, -math.pi],
    ])

    ENCODER_COUNTS_PER_REVOLUTION = 28
    MOTOR_GEAR_RATIO = 100.37
    IMU_ORIENTATION = np.array([0.0594 - 0.00319, 0.0344628 - 0.0475, 0.0])
    ENCODER_NOISE_STD = 0.25  # counts
    ACCELEROMETER_NOISE_STDS = np.array([0.012929, 0.012127, 0.052979])  # m/s^2
    GYRO_NOISE_STDS = np.array([0.001663, 0.001216, 0.002372])  # rad/s
    MAGNETOMETER_NOISE_STDS = np.array([3.275843, 2.365798, 5.232685])  # uT
    MAGNETOMETER_Z_AVG = -39.8594  # uT
    MAGNETOMETER_XY_AVG = 6.0712  # uT
    ORIENTATION_NOISE_STD = 0.310830  # degrees

    MAX_WHEEL_VELOCITY = MAX_LINEAR_VELOCITY / WHEEL_RADIUS  # 12.5 rad/s, core's max_wheel_speed
    MAX_ANGULAR_VELOCITY = 2.0 * (WHEEL_RADIUS / ROBOT_DIAMETER) * (MAX_LINEAR_VELOCITY / WHEEL_RADIUS)


# rps 2.1's robot for the core's dynamics (clip_wheel_speeds, count_violations, unicycle_step)
ROBOT = RobotConfig(base_length=ARobotarium.BASE_LENGTH, max_wheel_speed=ARobotarium.MAX_WHEEL_VELOCITY)
