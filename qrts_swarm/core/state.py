"""The Q-table state: four Table 1 sensor states and the inside flag, 2 * 3^4 = 162 states.

    index = inside * 81 + 27 * (s0 - 1) + 9 * (s1 - 1) + 3 * (s2 - 1) + (s3 - 1)

s0 front-left (+60 deg), s1 front, s2 front-right (-60 deg), s3 back, each in {1, 2, 3}
(sensor_states below). The "robot nearby" flag is not part of the table: it
pauses learning and hands the robot to collision avoidance (qrts_swarm.core.learner).
"""

from __future__ import annotations

import numpy as np

from qrts_swarm.core.config import SensorConfig

N_SENSORS = 4
N_SENSOR_STATES = 3  # Table 1: 1 near, 2 mid, 3 far or no echo
N_STATES = 2 * N_SENSOR_STATES**N_SENSORS  # 162
N_ACTIONS = 3
# Index = the paper's action number - 1; the world maps them to angular speed -w, +w, 0.
TURN_RIGHT, TURN_LEFT, STRAIGHT = 0, 1, 2
ACTION_NAMES = ("turn right", "turn left", "straight")

_SENSOR_WEIGHTS = np.array([27, 9, 3, 1], dtype=np.int64)  # s0 is the most significant digit


def sensor_states(distances: np.ndarray, sensors: SensorConfig) -> np.ndarray:
    """Table 1, (N, 4) int8: d <= near -> 1; near < d <= mid -> 2; d > mid or inf -> 3."""
    # bool viewed as int8 (0/1): the arithmetic stays in int8, no int64 temporaries and cast back
    return 3 - (distances <= sensors.mid).view(np.int8) - (distances <= sensors.near).view(np.int8)


def encode_state(sensor_states: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """(A,) int64 state indices in [0, 162) from sensor states (A, 4) in {1,2,3} and inside (A,) bool."""
    digits = np.asarray(sensor_states, dtype=np.int64) - 1
    return np.asarray(inside, dtype=np.int64) * N_SENSOR_STATES**N_SENSORS + digits @ _SENSOR_WEIGHTS


def decode_state(index: int) -> tuple[np.ndarray, bool]:
    """The sensor states (4,) int8 in {1,2,3} and the inside flag of one state index."""
    if not 0 <= int(index) < N_STATES:
        raise ValueError(f"state index {index} is outside [0, {N_STATES})")
    inside, rest = divmod(int(index), N_SENSOR_STATES**N_SENSORS)
    digits = (rest // _SENSOR_WEIGHTS) % N_SENSOR_STATES
    return (digits + 1).astype(np.int8), bool(inside)
