"""rps 2.1's rps.utilities.sensors: the 7 range sensors of each robot, the geometry vectorised.

The rays (from the sensor poses, DISTANCE_SENSORS_ORIENTATION, to distance_sensor_range) hit line
segment obstacles and the other robots (circles of robot_diameter about their centres, moved
robot_center_offset forward). The noise is rps 2.1's mixture, drawn ray by ray in rps's order
(robot-major, only for rays that hit something) from numpy's global generator, so a seeded
script reads the same values: a dropout (-1), an outlier (uniform in range) or Gaussian noise.
"""

from __future__ import annotations

import numpy as np


def _rays(poses, orientation, distance_sensor_range):
    """Each sensor's ray start (2, 7, N) and vector to its range end (2, 7, N)."""
    c, s = np.cos(poses[2]), np.sin(poses[2])
    bx, by = orientation[0][:, None], orientation[1][:, None]
    start = np.stack((c * bx - s * by + poses[0], s * bx + c * by + poses[1]))
    angle = poses[2] + orientation[2][:, None]
    return start, distance_sensor_range * np.stack((np.cos(angle), np.sin(angle)))


def _obstacle_hits(start, ray, obstacles, distance_sensor_range):
    """(7, N) distance to the nearest segment crossing each ray, range if none."""
    nearest = np.full(start.shape[1:], float(distance_sensor_range))
    if obstacles is None or obstacles.size == 0:
        return nearest
    o_start = obstacles[:, 0, :].T[:, :, None, None]  # (2, M, 1, 1)
    o_vec = (obstacles[:, 1, :] - obstacles[:, 0, :]).T[:, :, None, None]
    rx, ry = ray[0][None], ray[1][None]
    cross = rx * o_vec[1] - ry * o_vec[0]  # (M, 7, N)
    gx, gy = o_start[0] - start[0][None], o_start[1] - start[1][None]
    parallel = np.abs(cross) < 1e-10
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (gx * o_vec[1] - gy * o_vec[0]) / cross
        u = (gx * ry - gy * rx) / cross
    hit = ~parallel & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    distance = np.hypot(t * rx, t * ry)
    return np.minimum(nearest, np.min(np.where(hit, distance, np.inf), axis=0))


def _robot_hits(start, ray, centres, robot_diameter, nearest):
    """nearest (7, N) lowered where a ray enters another robot's circle."""
    n = centres.shape[1]
    length = np.hypot(ray[0], ray[1])
    ux, uy = ray[0] / length, ray[1] / length
    tx = centres[0][:, None, None] - start[0][None]  # (M=N others, 7, N)
    ty = centres[1][:, None, None] - start[1][None]
    along = tx * ux[None] + ty * uy[None]
    perp = np.hypot(start[0][None] + along * ux[None] - centres[0][:, None, None],
                    start[1][None] + along * uy[None] - centres[1][:, None, None])
    radius = robot_diameter / 2
    with np.errstate(invalid="ignore"):
        distance = along - np.sqrt(radius ** 2 - perp ** 2)
    hit = (along >= 0) & (along <= length[None]) & (perp <= radius) & (distance >= 0)
    hit &= ~np.eye(n, dtype=bool)[:, None, :]  # not the robot's own circle
    return np.minimum(nearest, np.min(np.where(hit, distance, np.inf), axis=0, initial=np.inf))


def _noisy(true_distance, distance_sensor_range, distance_sensor_error, dropout, outlier):
    """(7, N) readings: rps 2.1's mixture, drawn in rps's order; -1 where nothing is within range."""
    readings = np.full(true_distance.shape, -1.0)
    for i in range(true_distance.shape[1]):
        for j in range(true_distance.shape[0]):
            d = true_distance[j, i]
            if d < distance_sensor_range:
                if np.random.rand() < dropout:
                    continue
                if np.random.rand() < outlier:
                    readings[j, i] = np.random.uniform(0, distance_sensor_range)
                else:
                    readings[j, i] = np.clip(d + distance_sensor_error * d * np.random.randn(), 0, distance_sensor_range)
    return readings


def simulate_distance_sensors(poses, obstacles, distance_sensors_orientation, robot_diameter, robot_center_offset,
                              distance_sensor_range, distance_sensor_error, distance_sensor_dropout_prob,
                              distance_sensor_outlier_prob):
    """(7, N) readings in m, -1 where no detection: obstacles (M, 2, 2) segments and the other robots."""
    poses = np.array(poses, dtype=float)
    poses[:2] += robot_center_offset * np.vstack((np.cos(poses[2]), np.sin(poses[2])))
    start, ray = _rays(poses, distance_sensors_orientation, distance_sensor_range)
    nearest = _robot_hits(start, ray, poses[:2], robot_diameter,
                          _obstacle_hits(start, ray, obstacles, distance_sensor_range))
    return _noisy(nearest, distance_sensor_range, distance_sensor_error, distance_sensor_dropout_prob,
                  distance_sensor_outlier_prob)


def simulate_distance_sensors_without_robots(poses, obstacles, distance_sensors_orientation, distance_sensor_range,
                                             distance_sensor_error, distance_sensor_dropout_prob,
                                             distance_sensor_outlier_prob):
    """(7, N) readings of the obstacles only (the robots are not seen), from the centres."""
    start, ray = _rays(np.asarray(poses, dtype=float), distance_sensors_orientation, distance_sensor_range)
    return _noisy(_obstacle_hits(start, ray, obstacles, distance_sensor_range), distance_sensor_range,
                  distance_sensor_error, distance_sensor_dropout_prob, distance_sensor_outlier_prob)
