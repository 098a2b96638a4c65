"""The four ultrasonic range sensors (paper §2.1): what each robot reads (Table 1 states: core.state).

Each robot casts `len(angles_deg)` rays from its centre, at the given angles to its heading
(front-left +60, front 0, front-right -60, back 180 degrees by default), against both borders of
the track. A reading is the distance to the nearest border crossing along the ray, whether the
robot is inside the track or not; no crossing within max_range reads inf.

The cast is a compiled loop (numba) over robots, rays and the track's segments: each step is a few
flops, which as (N, 4, S) numpy arrays cost more in array set-up than in arithmetic (docs/performance.md).
Only the world imports this module (agents read their Table 1 states from core.state).
"""

from __future__ import annotations

import functools
import math

import numba
import numpy as np

from qrts_swarm.core.config import SensorConfig
from qrts_swarm.core.tracks import Track


@numba.njit(cache=True, nogil=True, error_model="numpy")  # numpy error model: x / 0 is inf or nan, not an exception
def cast_rays(poses: np.ndarray, mounting: np.ndarray, segments: np.ndarray, max_range: float) -> np.ndarray:
    """Distance (N, K) m from each robot's centre along each of its K rays to the first segment crossing;
    inf if there is none within max_range. poses (3, N); mounting (K,) rad from the heading; segments (S, 4)
    rows [x1, y1, x2, y2].

    A ray o + t d meets segment p-q where its end points lie on opposite sides of the ray's line
    (side = d x (end - o), a product <= 0) at t = ((p - o) x (q - o)) / (side_q - side_p) >= 0. A ray
    through a segment's end point counts as a crossing; a ray along a segment does not (0 / 0 is nan,
    which fails t >= 0; the neighbouring segments are met at their shared vertices).
    """
    n, k = poses.shape[1], mounting.shape[0]
    distances = np.empty((n, k))
    for robot in range(n):
        ox, oy = poses[0, robot], poses[1, robot]
        for ray in range(k):
            angle = poses[2, robot] + mounting[ray]
            dx, dy = math.cos(angle), math.sin(angle)
            nearest = np.inf
            for segment in range(segments.shape[0]):
                px, py = segments[segment, 0] - ox, segments[segment, 1] - oy
                qx, qy = segments[segment, 2] - ox, segments[segment, 3] - oy
                side_p, side_q = dx * py - dy * px, dx * qy - dy * qx
                if side_p * side_q <= 0.0:
                    t = (px * qy - py * qx) / (side_q - side_p)
                    if t >= 0.0 and t < nearest:
                        nearest = t
            distances[robot, ray] = nearest if nearest <= max_range else np.inf
    return distances


@functools.lru_cache(maxsize=16)
def _mounting_radians(angles_deg: tuple[float, ...]) -> np.ndarray:
    radians = np.deg2rad(np.asarray(angles_deg, dtype=float))
    radians.setflags(write=False)
    return radians


def read_sensors(poses: np.ndarray, track: Track, sensors: SensorConfig,
                 rng: np.random.Generator | None = None) -> np.ndarray:
    """Range readings (N, 4) in m for robots at poses (3, N); inf = no echo within max_range.

    With noise_std > 0, a finite reading gets Gaussian noise (clipped at 0; above max_range it
    reads inf); with dropout > 0, each reading is lost (inf) with that probability. Noise and
    dropout draw a full (N, 4) batch from `rng` each call; with both 0, rng is never touched.
    """
    distances = cast_rays(np.ascontiguousarray(poses, dtype=float), _mounting_radians(sensors.angles_deg),
                          track.segments, sensors.max_range)
    if sensors.noise_std > 0 or sensors.dropout > 0:
        if rng is None:
            raise ValueError("read_sensors: sensor noise or dropout is on but no rng was given; "
                             "pass a numpy Generator (qrts_swarm.core.streams.world_rng)")
        if sensors.noise_std > 0:
            noisy = np.maximum(distances + rng.normal(0.0, sensors.noise_std, distances.shape), 0.0)
            distances = np.where(noisy > sensors.max_range, np.inf, noisy)  # inf + noise stays inf
        if sensors.dropout > 0:
            distances[rng.random(distances.shape) < sensors.dropout] = np.inf
    return distances
