"""The four ultrasonic range sensors (paper §2.1): what each robot reads (Table 1 states: core.state).

Each robot casts `len(angles_deg)` rays from its centre, at the given angles to its heading
(front-left +60, front 0, front-right -60, back 180 degrees by default), against both borders of
the track. A reading is the distance to the nearest border crossing along the ray, whether the
robot is inside the track or not; no crossing within max_range reads inf.
"""

from __future__ import annotations

import functools

import numpy as np

from qrts_swarm.core import geometry
from qrts_swarm.core.config import SensorConfig
from qrts_swarm.core.tracks import Track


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
    angles = poses[2][:, None] + _mounting_radians(sensors.angles_deg)  # (N, 4)
    distances = geometry.ray_distances(poses, angles, track.segments, track.ray_endpoints)
    np.putmask(distances, distances > sensors.max_range, np.inf)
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
