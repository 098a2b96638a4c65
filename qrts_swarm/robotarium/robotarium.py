"""rps 2.1's Robotarium (rps/robotarium.py) on qrts-swarm's core: what `import rps.robotarium` gives a script
run by `qrts-swarm rps`.

Same constructor arguments (number_of_robots, show_figure, initial_conditions, use_distance_sensors,
obstacles, sim_in_real_time, skip_initialization, show_*), the same get_poses / set_velocities / step
cycle and its asserts, the same drive from the chargers to the initial conditions, the same error
counts and report (debug(); call_at_scripts_end, the PyPI rps's name for it, is the same method).
Every random draw (chargers, poses, deadlock waypoints, sensor noise) is rps 2.1's, in its order,
from Python's random and numpy's global generator, so a seeded script meets the same numbers.
What differs (docs/robotarium.md): the certificates are exact OSQP optima (rps: cvxopt, reltol
1e-2), the loops are vectorised, unless CERTIFICATES, CONTROLLERS, SENSORS and EULER_STEP are rps
2.1's own (--certificates rps), and `REAL_TIME = False` (qrts-swarm rps --fast) drops the throttle.
"""

from __future__ import annotations

import time

import numpy as np

from qrts_swarm.core.dynamics import unicycle_step
from qrts_swarm.robotarium.robotarium_abc import ROBOT, ARobotarium
from qrts_swarm.robotarium.utilities import barrier_certificates, controllers, sensors
from qrts_swarm.robotarium.utilities.misc import (create_at_pose, determine_font_size, generate_initial_poses,
                                                  generate_random_poses)


class Robotarium(ARobotarium):
    """The Robotarium simulator of rps 2.1 (see the module's docstring for its arguments)."""

    REAL_TIME = True  # False: sim_in_real_time is ignored, every step returns at once
    # the numerical code runs go through: the drop-in's (OSQP, vectorised, the core's Euler step), or rps 2.1's
    # own (qrts-swarm rps --certificates rps sets qrts_swarm.robotarium.rps21's: runner.use_certificates)
    CERTIFICATES = barrier_certificates
    CONTROLLERS = controllers
    SENSORS = sensors
    EULER_STEP = staticmethod(unicycle_step)

    def __init__(self, **kwargs):
        number_of_robots = kwargs.get("number_of_robots", -1)
        show_figure = kwargs.get("show_figure", False)
        initial_conditions = kwargs.get("initial_conditions", np.array([]))
        use_distance_sensors = kwargs.get("use_distance_sensors", False)
        sim_in_real_time = kwargs.get("sim_in_real_time", True)
        assert isinstance(number_of_robots, int), \
            f"NumberOfRobots must be an integer. Received type {type(number_of_robots).__name__}."
        assert isinstance(show_figure, bool), f"ShowFigure must be a boolean. Received type {type(show_figure).__name__}."
        assert isinstance(sim_in_real_time, bool), \
            f"SimInRealTime must be a boolean. Received type {type(sim_in_real_time).__name__}."
        assert isinstance(use_distance_sensors, bool), \
            f"UseDistanceSensors must be a boolean. Received type {type(use_distance_sensors).__name__}."
        assert isinstance(initial_conditions, np.ndarray), \
            f"InitialConditions must be a numpy ndarray. Received type {type(initial_conditions).__name__}."

        # the robots come off their chargers (rps 2.1 draws these first, then the random start)
        initial_poses = generate_initial_poses(
            number_of_robots, width=self.BOUNDARIES[1] - self.BOUNDARIES[0] - self.ROBOT_DIAMETER,
            height=self.BOUNDARIES[3] - self.BOUNDARIES[2] - self.ROBOT_DIAMETER)
        if initial_conditions.size == 0:
            initial_conditions = generate_random_poses(number_of_robots, spacing=0.5, width=2.75, height=1.75)
        super().__init__(**{**kwargs, "number_of_robots": number_of_robots, "show_figure": show_figure,
                            "initial_conditions": initial_poses})
        self._sim_in_real_time = sim_in_real_time
        self._previous_render_time = time.time()
        self._called_step_already = True
        self._checked_poses_already = False
        self._errors = {}
        self._iteration = 0
        if kwargs.get("skip_initialization", False):
            self._poses = initial_conditions.copy()
        else:
            self.initialize(initial_conditions)
        self.initializing = False
        self.drive_iterations = self._iteration  # the charger drive's steps, for --record (rps keeps no such count)

    def initialize(self, initial_conditions):
        """Drive to the initial conditions as the Robotarium does (rps 2.1's algorithm, its deadlock waypoints)."""
        print(f"Initializing {self.number_of_robots} robots to initial conditions...")
        init_label = None
        if self.show_figure:
            init_label = self._axes_handle.text(0, -0.5, "...INITIALIZING...", fontsize=determine_font_size(self, 0.1),
                                                color="b", fontweight="bold", horizontalalignment="center",
                                                verticalalignment="center", zorder=999)
        barrier = self.CERTIFICATES.create_uni_barrier_certificate()
        controller = self.CONTROLLERS.create_pose_controller_hybrid(
            angular_velocity_limit=np.pi / 3.0, position_epsilon=0.03, position_error=0.05, rotation_error=0.1)
        at_pose = create_at_pose(position_error=0.05, rotation_error=0.2)
        n = self.number_of_robots
        x = self.get_poses()
        step = 0
        deadlock_steps, deadlock_epsilon = 5 * 30, 0.1
        timers = np.zeros(n, dtype=int)
        last_deadlock_poses = x.copy()
        waypointing = np.zeros(n, dtype=bool)
        waypoints = generate_random_poses(n, spacing=0.4, width=2.75, height=1.75)

        def new_waypoint(i):  # rps 2.1's draw, argument order kept (its low and high are swapped)
            return np.array([
                np.random.uniform(low=min(x[0, i] + 0.25, self.BOUNDARIES[1]), high=max(x[0, i] - 0.25, self.BOUNDARIES[0])),
                np.random.uniform(low=min(x[1, i] + 0.25, self.BOUNDARIES[3]), high=max(x[1, i] - 0.25, self.BOUNDARIES[2])),
                np.random.uniform(low=-np.pi, high=np.pi)])

        self.step()
        while not at_pose(x, initial_conditions)[0]:
            x = self.get_poses()
            dxu = controller(x, initial_conditions)
            # rps 2.1 hands isin at_pose's boolean mask, not indices: robots 0 (and 1 once any robot is at
            # its pose) never get deadlock waypoints; kept, as the verifier's drive and its draws are rps's
            uninitialised = np.flatnonzero(~np.isin(np.arange(n), at_pose(x, initial_conditions)[1]))
            moved = np.linalg.norm(last_deadlock_poses[:2] - x[:2], axis=0)
            for i in uninitialised:  # per robot, in rps's order: the waypoint draws are sequential
                if waypointing[i]:
                    dxu[:, i] = controller(x[:, i:i + 1], waypoints[:, i:i + 1])[:, 0]
                    if moved[i] > 0.1:
                        waypointing[i] = False
                    elif step - timers[i] > deadlock_steps:
                        waypoints[:, i] = new_waypoint(i)
                        timers[i] = step
                elif step - timers[i] > deadlock_steps and moved[i] < deadlock_epsilon:
                    waypointing[i] = True
                    waypoints[:, i] = new_waypoint(i)
                    timers[i] = step
                elif moved[i] > deadlock_epsilon or np.linalg.norm(
                        controller(x[:, i:i + 1], initial_conditions[:, i:i + 1])[:, 0]) <= 0.1:
                    timers[i] = step
                    last_deadlock_poses[:, i] = x[:, i].copy()
            step += 1
            self.set_velocities(np.arange(n), barrier(dxu, x))
            self.step()
        print("At initial conditions... Starting Experiment")
        if init_label is not None:
            init_label.remove()

    def get_poses(self):
        assert not self._checked_poses_already, "Can only call get_poses() once per call of step()!"
        self._called_step_already = False
        self._checked_poses_already = True
        return self._poses.copy()

    def step(self):
        assert not self._called_step_already, "Make sure you call get_poses before calling step()!"
        self._called_step_already = True
        self._checked_poses_already = False
        self._errors = self._validate(self._errors)
        self._iteration += 1
        self._velocities = self._threshold(self._velocities)
        self._velocities_old = self._velocities.copy()
        self._poses = self.EULER_STEP(self._poses, self._velocities, ROBOT)
        if self._distance_sensors_enabled:
            self._distances = self.SENSORS.simulate_distance_sensors(
                self._poses, self.obstacles, self.DISTANCE_SENSORS_ORIENTATION, self.ROBOT_DIAMETER, self.CENTER_OFFSET,
                self.DISTANCE_SENSOR_RANGE, self.DISTANCE_SENSOR_ERROR, self.DISTANCE_SENSOR_DROPOUT_PROB,
                self.DISTANCE_SENSOR_OUTLIER_PROB)
            self._distance_endpoints = self._calculate_endpoints(self._distances)
        # rps 2.1's sensor models, in its order: each draws its noise from numpy's global generator
        self.simulate_encoder_readings()
        self.simulate_accelerations()
        self.simulate_gyros()
        self.simulate_magnetometers()
        self.simulate_orientations()
        if self.show_figure:
            self._draw_robots()
            if not self.initializing and self._distance_sensors_enabled and self.show_distance_endpoints:
                self._draw_distance_endpoints(self._distance_endpoints)
            if not self.initializing and self._distance_sensors_enabled and self.show_distance_rays:
                self._draw_distance_rays(self._distance_endpoints)
        if self._sim_in_real_time and self.REAL_TIME:  # rps 2.1's busy wait to TIME_STEP per step
            while time.time() - self._previous_render_time < self.TIME_STEP:
                pass
            self._previous_render_time = time.time()

    def simulate_encoder_readings(self):
        """rps 2.1's encoder counts: the wheels' turn this step, its count-scaled noise, rounded."""
        delta = self._uni_to_diff(self._velocities) * self.TIME_STEP * self.ENCODER_COUNTS_PER_REVOLUTION \
            * self.MOTOR_GEAR_RATIO / (2 * np.pi)
        delta += self.ENCODER_NOISE_STD * np.sqrt(np.maximum(np.abs(delta), 1.0)) * np.random.randn(*delta.shape)
        self._encoders += np.round(delta)

    def simulate_accelerations(self):
        """rps 2.1's accelerometer: translational, tangential and centripetal at the IMU, gravity, noise."""
        n, dt = self.number_of_robots, self.TIME_STEP
        linear_acc = (self._velocities[0] - self._velocities_old[0]) / dt
        angular_acc = (self._velocities[1] - self._velocities_old[1]) / dt
        omega = self._velocities[1]
        imu_x, imu_y = self.IMU_ORIENTATION[0], self.IMU_ORIENTATION[1]
        acc = np.vstack((linear_acc - angular_acc * imu_y - omega ** 2 * imu_x,
                         angular_acc * imu_x - omega ** 2 * imu_y, np.full(n, -9.81)))
        self._accelerations = acc + self.ACCELEROMETER_NOISE_STDS.reshape(3, 1) * np.random.randn(3, n)

    def simulate_gyros(self):
        n = self.number_of_robots
        self._gyros = np.vstack((np.zeros(n), np.zeros(n), self._velocities[1])) + \
            self.GYRO_NOISE_STDS.reshape(3, 1) * np.random.randn(3, n)

    def simulate_magnetometers(self):
        n, theta = self.number_of_robots, self._poses[2]
        field = np.vstack((self.MAGNETOMETER_XY_AVG * np.cos(theta), -self.MAGNETOMETER_XY_AVG * np.sin(theta),
                           self.MAGNETOMETER_Z_AVG * np.ones(n)))
        self._magnetic_fields = field + self.MAGNETOMETER_NOISE_STDS.reshape(3, 1) * np.random.randn(3, n)

    def simulate_orientations(self):
        n = self.number_of_robots
        self._orientations = np.mod(self._poses[2] * (180.0 / np.pi) + self.ORIENTATION_NOISE_STD * np.random.randn(n),
                                    360.0)

    def debug(self):
        """rps 2.1's end-of-run report: the simulated time, then the errors and warnings, or none."""
        print(f"Your simulation took approximately {self._iteration * self.TIME_STEP:.2f} real seconds to execute.\n")
        too_close = self._errors.get("robots_too_close", 0)
        out_of_bounds = self._errors.get("robots_outside_boundaries", 0)
        actuator = self._errors.get("exceeded_actuator_limits", 0)
        if too_close + out_of_bounds == 0 and actuator == 0:
            print("No errors or warnings in your simulation!  Your script will run on the Robotarium!\n")
        elif too_close + out_of_bounds == 0:
            print("No hard errors detected, your script will run on the Robotarium!\n")
            print(f"WARNING: {actuator} out of {self._iteration} "
                  f"(~{100 * actuator / max(self._iteration, 1):.0f}%) timesteps had velocity "
                  f"command(s) exceed actuator limits.\n"
                  f"         A large percentage of exceeded actuator commands will cause noticeable\n"
                  f"         differences between this simulation and the physical Robotarium.")
        else:
            print("Errors detected, your script will NOT run on the Robotarium!\n")
            print("Errors:")
            if too_close:
                print(f"\t Simulation had {too_close} time steps where robots were too close (potential collision).")
            if out_of_bounds:
                print(f"\t Simulation had {out_of_bounds} time steps where robots were outside boundaries.")
            print("\nPlease fix the noted errors in your simulation; otherwise, your experiment will be rejected.")

    call_at_scripts_end = debug  # the PyPI rps 0.0.0's name: its scripts end with it
