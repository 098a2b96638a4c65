"""rps 2.1's ARobotarium (rps/robotarium_abc.py): the testbed's constants, the checks, the sensor getters, the figure.

The checks and the wheel clip are the core's (qrts_swarm.core.dynamics, compiled); the figure is
rps 2.1's drawing code (MIT, third_party/robotarium_python_simulator-2.1.0), so it looks the same.
`REDRAW = False` (qrts-swarm rps --no-figure) builds the figure but never redraws it per step.

The constants are rps 2.1's, and where they differ from qrts_swarm.core's RobotConfig (the world we
train on, the PyPI rps 0.0.0) rps 2.1 wins here, so a script sees the numbers it sees under rps 2.1:
the wheel base is 0.11 m (ours 0.105). `ROBOT` is that RobotConfig, for the core's dynamics.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import matplotlib.patches as patches
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.lines import Line2D

from qrts_swarm.core.config import RobotConfig
from qrts_swarm.core.dynamics import clip_wheel_speeds, count_violations
from qrts_swarm.robotarium.patch_creation.gternal_patch import GTERNALRobotPatch, gternal_patch

_CORE = RobotConfig()


class ARobotarium(ABC):
    """The base of Robotarium: constants (class attributes, as scripts read them: r.BOUNDARIES ...),
    state, checks and figure; get_poses, initialize, step and debug are abstract, as in rps 2.1."""

    REDRAW = True  # False: the figure is built (scripts draw on r._axes_handle) but not redrawn each step
    last_created = None  # the newest instance, for qrts-swarm rps --record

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

    def __init__(self, **kwargs):
        number_of_robots = kwargs.get("number_of_robots", 0)
        initial_conditions = kwargs.get("initial_conditions", np.array([]))
        self.show_obstacles = kwargs.get("show_obstacles", True)
        self.show_arena_boundaries = kwargs.get("show_arena_boundaries", True)
        self.show_robot_patches = kwargs.get("show_robot_patches", True)
        self.show_distance_endpoints = kwargs.get("show_distance_endpoints", True)
        self.show_distance_rays = kwargs.get("show_distance_rays", False)
        assert 0 <= number_of_robots <= 50, "Number of robots must be >= 0 and <= 50"
        n = self.number_of_robots = number_of_robots
        self.show_figure = kwargs.get("show_figure", False)
        self._velocities = np.zeros((2, n))
        self._velocities_old = np.zeros((2, n))
        self._poses = initial_conditions.copy() if initial_conditions.size > 0 else np.zeros((3, n))
        self._distances = np.full((7, n), np.nan)
        self._accelerations = np.zeros((3, n))
        self._orientations = np.zeros(n)
        self._magnetic_fields = np.zeros((3, n))
        self._gyros = np.zeros((3, n))
        self._initial_encoders = np.zeros((2, n))
        self._encoders = np.zeros((2, n))
        self._leds = np.zeros((3, n))
        self._distance_sensors_enabled = kwargs.get("use_distance_sensors", False)
        if self._distance_sensors_enabled:
            self._distance_endpoints = np.full((2, 7, n), np.nan)
        self._cm = plt.get_cmap("tab20")
        self.obstacles = kwargs.get("obstacles", None)
        if self.show_figure:
            self._initialize_visualization()
        self.initializing = True
        ARobotarium.last_created = self

    @abstractmethod
    def get_poses(self):
        pass

    @abstractmethod
    def initialize(self, initial_conditions):
        pass

    @abstractmethod
    def step(self):
        pass

    @abstractmethod
    def debug(self):
        pass

    def set_velocities(self, ids, velocities):
        assert velocities.shape[1] <= self.number_of_robots, (
            f"Column count of velocities ({velocities.shape[1]}) must be <= number_of_robots ({self.number_of_robots})")
        self._velocities[:, ids] = velocities

    def robot_colormap(self):
        return self._cm

    def get_distances(self):
        return self._distances.copy()

    def get_distance_endpoints(self):
        return self._distance_endpoints.copy()

    def get_accelerations(self):
        return self._accelerations.copy()

    def get_orientations(self):
        return self._orientations.copy()

    def get_magnetic_fields(self):
        return self._magnetic_fields.copy()

    def get_gyros(self):
        return self._gyros.copy()

    def get_encoders(self):
        return np.int32(self._encoders) - np.int32(self._initial_encoders)

    def _threshold(self, dxu):
        return clip_wheel_speeds(dxu, ROBOT)[0]

    def _uni_to_diff(self, dxu):
        r, l = self.WHEEL_RADIUS, self.BASE_LENGTH
        return np.vstack(((1 / (2 * r)) * (2 * dxu[0] - l * dxu[1]), (1 / (2 * r)) * (2 * dxu[0] + l * dxu[1])))

    def _diff_to_uni(self, dxdd):
        r, l = self.WHEEL_RADIUS, self.BASE_LENGTH
        return np.vstack(((r / 2) * (dxdd[0] + dxdd[1]), (r / l) * (dxdd[1] - dxdd[0])))

    def _validate(self, errors):
        """rps 2.1's counts: ticks with a robot outside, colliding pairs per tick, ticks over the wheel limit."""
        if not self.initializing:
            found = count_violations(self._poses, ROBOT, clip_wheel_speeds(self._velocities, ROBOT)[1])
            for key, count in (("robots_outside_boundaries", int(found.boundary > 0)),
                               ("robots_too_close", found.collision), ("exceeded_actuator_limits", found.actuator)):
                if count:
                    errors[key] = errors.get(key, 0) + count
        return errors

    # rps 2.1's figure (robotarium_abc.py), unchanged but for REDRAW

    def _initialize_visualization(self) -> None:
        view_padding = 0.05
        
        # Calculate the total span including padding
        x_span = (self.BOUNDARIES[1] - self.BOUNDARIES[0]) + 2 * view_padding
        y_span = (self.BOUNDARIES[3] - self.BOUNDARIES[2]) + 2 * view_padding
        
        # Set figsize to match the physical aspect ratio (scaled up for screen visibility)
        scale = 2.5
        self._fig, self._axes_handle = plt.subplots(figsize=(x_span * scale, y_span * scale))
        ax = self._axes_handle
        
        ax.set_aspect('equal')
        ax.set_xlim([self.BOUNDARIES[0] - view_padding, self.BOUNDARIES[1] + view_padding])
        ax.set_ylim([self.BOUNDARIES[2] - view_padding, self.BOUNDARIES[3] + view_padding])
        ax.axis('off')

        # Draw the arena boundaries
        if self.show_arena_boundaries:
            rect = patches.Rectangle(
                (self.BOUNDARIES[0], self.BOUNDARIES[2]),
                self.BOUNDARIES[1] - self.BOUNDARIES[0],
                self.BOUNDARIES[3] - self.BOUNDARIES[2],
                linewidth=2, edgecolor='k', facecolor='none'
            )
            ax.add_patch(rect)

        # Get the standard geometry and color data for a single robot
        shared_patch_data = gternal_patch()

        # Build one GTERNALRobotPatch per robot
        self._robot_handle = []
        if self.show_robot_patches:
            for i in range(self.number_of_robots):
                robot_patch = GTERNALRobotPatch(
                    axes=ax,
                    pose=self._poses[:, i],
                    patch_data=shared_patch_data,
                )
                self._robot_handle.append(robot_patch)

        # Distance sensor scatter plot setup
        if self._distance_sensors_enabled and self.show_distance_endpoints:
            N = self.number_of_robots
            self._distance_endpoint_patches = []
            for i in range(N):
                patch = ax.scatter(
                    np.full(7, np.nan), np.full(7, np.nan),
                    s=50, color=self._cm(i % 20), zorder=3, label=f'Robot {i} Sensors'
                )
                self._distance_endpoint_patches.append(patch)

        # Distance rays
        if self._distance_sensors_enabled and self.show_distance_rays:
            self._distance_ray_lines = []
            for i in range(self.number_of_robots):
                ray_lines = []
                for j in range(7):
                    line = Line2D(
                        [self._poses[0, i], self._poses[0, i]],  # Start and end x (updated in _draw_distance_endpoints)
                        [self._poses[1, i], self._poses[1, i]],  # Start and end y (updated in _draw_distance_endpoints)
                        linewidth=0.5, color=self._cm(i % 20), zorder=2
                    )
                    ax.add_line(line)
                    ray_lines.append(line)
                self._distance_ray_lines.append(ray_lines)

        if self.show_obstacles and self.obstacles is not None:
            for i in range(self.obstacles.shape[0]):
                obs_line = Line2D(
                    [self.obstacles[i, 0, 0], self.obstacles[i, 1, 0]],
                    [self.obstacles[i, 0, 1], self.obstacles[i, 1, 1]],
                    linewidth=4, color="0.5",
                )
                ax.add_line(obs_line)

        if self.REDRAW:  # headless (--no-figure): no window to open
            plt.ion()
            plt.show()
        
        # Keep margins tight to the new perfectly-proportioned figure window
        plt.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.99)

    def _draw_robots(self) -> None:
        """Update every robot patch to the current poses and LED colours."""
        if not self.REDRAW:  # headless: the patches stay where the figure was built
            return
        if self.show_robot_patches:
            for i in range(self.number_of_robots):
                self._robot_handle[i].set_pose(self._poses[:, i])
                self._robot_handle[i].set_led(self._leds[:, i])
                self._robot_handle[i].set_zorder(2)
                
        # Force Matplotlib to flush GUI events and redraw the canvas
        if self.show_figure:
            self._fig.canvas.draw_idle()
            self._fig.canvas.flush_events()

    def _calculate_endpoints(self, distances: NDArray[np.floating]) -> NDArray[np.floating]:
        endpoints = np.full((2, 7, self.number_of_robots), np.nan)
        for i in range(self.number_of_robots):
            R = np.array([[np.cos(self._poses[2, i]), -np.sin(self._poses[2, i])],
                          [np.sin(self._poses[2, i]),  np.cos(self._poses[2, i])]])
            for j in range(7):
                if distances[j, i] >= 0:
                    start_point = R @ self.DISTANCE_SENSORS_ORIENTATION[:2, j] + self._poses[:2, i]
                    end_point = start_point + distances[j, i] * np.array([np.cos(self._poses[2, i] + self.DISTANCE_SENSORS_ORIENTATION[2, j]), np.sin(self._poses[2, i] + self.DISTANCE_SENSORS_ORIENTATION[2, j])])
                    endpoints[:, j, i] = end_point
        return endpoints
    
    def _draw_distance_rays(self, endpoints: NDArray[np.floating]):
        """
        Update the distance sensor ray Line2D objects based on the latest sensor endpoint coordinates

        Inputs:
        - endpoints: (2, 7, N) array of distance sensor endpoint coordinates in metres; NaN where no detection 
        """
        for i in range(self.number_of_robots):
                R = np.array([[np.cos(self._poses[2, i]), -np.sin(self._poses[2, i])],
                            [np.sin(self._poses[2, i]),  np.cos(self._poses[2, i])]])
                for j in range(7):
                    start_point = R @ self.DISTANCE_SENSORS_ORIENTATION[:2, j] + self._poses[:2, i]
                    self._distance_ray_lines[i][j].set_data(
                        [start_point[0], endpoints[0, j, i]],
                        [start_point[1], endpoints[1, j, i]]
                    )

    def _draw_distance_endpoints(self, endpoints: NDArray[np.floating]):
        """
        Update the distance sensor endpoint scatter plots based on the latest sensor readings

        Inputs:
        - endpoints: (2, 7, N) array of distance sensor endpoint coordinates in metres; NaN where no detection 
        """
        for i in range(self.number_of_robots):
            self._distance_endpoint_patches[i].set_offsets(endpoints[:, :, i].T)


# rps 2.1's robot for the core's dynamics (clip_wheel_speeds, count_violations, unicycle_step)
ROBOT = RobotConfig(base_length=ARobotarium.BASE_LENGTH, max_wheel_speed=ARobotarium.MAX_WHEEL_VELOCITY)
