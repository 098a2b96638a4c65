"""The reward of Fig. 2/3: 13 pose cases read from the four sensors, a value for each.

    rewards, cases = reward(distances, inside, cfg.reward, cfg.sensors)

Readings d (A, 4): 0 front-left (+60 deg), 1 front, 2 front-right (-60 deg), 3 back; inf = no
echo. Table 1 states s (1 near, 2 mid, 3 far or none) come from qrts_swarm.core.state. The
paper names the cases and the cues (side sensors compared for the middle, front and back sensors
for heading in or out, which side is nearer for the turn direction); the rules below are ours.

Inside the track (in this order):
  5  heading straight at a border: the front sees a border within `near` (s1 == 1), or within
     `mid` (s1 == 2) and it is the nearest of the three front readings (d1 <= d0, d2: the
     heading is within ~30 deg of the border normal); going straight leaves the track
  1  centred, clear ahead: the side sensors in the same state (s0 == s2) and s1 == 3
  2  centred, a border ahead within `mid` (a bend): s0 == s2, s1 <= 2
  3  off-centre, the left border nearer (d0 < d2): drifting or turning towards it
  4  off-centre, the right border nearer (d2 < d0)
Outside the track (in this order):
  11 no sensor sees the track (all inf)
  12 every sensor sees the track, the nearest border behind (d3 < min(d0, d1, d2)): leaving
  13 every sensor sees the track, the nearest border ahead: heading in
  6  the back sees the track (just came out), the track on the left or straight behind (d0 <= d2)
  7  the back sees the track, the track on the right (d2 < d0)
  9  the back sees nothing, the front sees the track (heading to it), on the left (d0 <= d2)
  10 the back sees nothing, the front sees the track, on the right (d2 < d0)
  8  only a side sensor sees the track: passing by it
"""

from __future__ import annotations

import functools

import numpy as np

from qrts_swarm.core.config import RewardConfig, SensorConfig
from qrts_swarm.core.state import N_STATES, decode_state, encode_state, sensor_states

N_CASES = 13
FRONT_LEFT, FRONT, FRONT_RIGHT, BACK = 0, 1, 2, 3

# case -> (inside?, RewardConfig field of its value, sign of the border-distance term: +1 inside
# gain, -1 outside gain, 0 none). The one table the reward and its bound are computed from.
CASES: dict[int, tuple[bool, str, int]] = {
    1: (True, "middle_clear", 0),
    2: (True, "middle_bend", 0),
    3: (True, "towards_border", +1),
    4: (True, "towards_border", +1),
    5: (True, "at_border", +1),
    6: (False, "came_out", -1),
    7: (False, "came_out", -1),
    8: (False, "passing_by", -1),
    9: (False, "heading_in", -1),
    10: (False, "heading_in", -1),
    11: (False, "lost", 0),
    12: (False, "leaving", 0),
    13: (False, "entering", 0),
}


# The comparisons of readings the rules read, row 0 the left-hand sensors, row 1 the right-hand ones.
_AT_MOST = np.array([[FRONT_LEFT, FRONT, FRONT], [FRONT_RIGHT, FRONT_LEFT, FRONT_RIGHT]])  # d0<=d2, d1<=d0, d1<=d2
_BELOW = np.array([[FRONT_LEFT, BACK, BACK, BACK], [FRONT_RIGHT, FRONT, FRONT_LEFT, FRONT_RIGHT]])  # d0<d2, d3<d1,d0,d2
_SPLITS = [4, 4 + _AT_MOST.shape[1]]  # code bits: 4 seen (one per sensor), then _AT_MOST, then _BELOW
_N_CODES = 1 << (_SPLITS[1] + _BELOW.shape[1])
_BIT_WEIGHTS = 1 << np.arange(_SPLITS[1] + _BELOW.shape[1])


def classify_pose(distances: np.ndarray, inside: np.ndarray, sensors_cfg: SensorConfig,
                  states: np.ndarray | None = None) -> np.ndarray:
    """(A,) int8 pose case in 1..13 from readings (A, 4) in m and inside (A,) bool (rules: module doc).

    states: the Q-table states (A,) of these readings and inside flags (encode_state), when the caller
    has them; the case is read from them and the readings.
    """
    d = np.asarray(distances, dtype=np.float64)
    if states is None:
        states = encode_state(sensor_states(d, sensors_cfg), np.asarray(inside, dtype=bool))
    # The rules read only the state and these comparisons: one lookup, not a dozen masked writes per tick.
    bits = np.concatenate((np.isfinite(d), d.take(_AT_MOST[0], axis=1) <= d.take(_AT_MOST[1], axis=1),
                           d.take(_BELOW[0], axis=1) < d.take(_BELOW[1], axis=1)), axis=1)
    cases, offsets = case_lookup()
    return cases.take(offsets.take(states) + bits @ _BIT_WEIGHTS)


def _rules(s: np.ndarray, inside: np.ndarray, seen: np.ndarray, at_most: np.ndarray, below: np.ndarray) -> np.ndarray:
    """The case (module doc) from sensor states s (N, 4), inside (N,) and the comparisons of readings:
    seen (N, 4) finite readings, at_most (N, 3) and below (N, 4) in the order of _AT_MOST and _BELOW."""
    track_left = at_most[:, 0]  # left <= right: inf compares as farthest; a tie (both inf) counts as left
    front_nearest = at_most[:, 1] & at_most[:, 2]  # front <= min(left, right)
    back_nearest = below[:, 1] & below[:, 2] & below[:, 3]  # back < min(front, left, right)
    centred = s[:, FRONT_LEFT] == s[:, FRONT_RIGHT]
    front_close = s[:, FRONT] <= 2
    heading_at_border = (s[:, FRONT] == 1) | (front_close & front_nearest)

    every_seen = seen.all(axis=1)
    case = _first_match([
        (~seen.any(axis=1), 11),
        (every_seen & back_nearest, 12),
        (every_seen, 13),
        (seen[:, BACK] & track_left, 6),
        (seen[:, BACK], 7),
        (seen[:, FRONT] & track_left, 9),
        (seen[:, FRONT], 10),
    ], default=8)
    inside_case = _first_match([
        (heading_at_border, 5),
        (centred & ~front_close, 1),
        (centred, 2),
        (below[:, 0], 3),  # left < right
    ], default=4)
    np.copyto(case, inside_case, where=inside)
    return case


@functools.cache
def case_lookup() -> tuple[np.ndarray, np.ndarray]:
    """The rules run once on every state and comparison code: cases (R * _N_CODES,) int8, R distinct rows
    (the rules read only part of the state: kept small for the agent processes), and each state's row
    offset (N_STATES,) int64; the case of (state, code) is cases[offsets[state] + code]."""
    code_bits = (np.arange(_N_CODES)[:, None] & _BIT_WEIGHTS) > 0  # (_N_CODES, bits): every code
    seen, at_most, below = np.split(code_bits, _SPLITS, axis=1)
    rows: dict[bytes, int] = {}  # distinct rows of cases -> their index
    offsets = np.empty(N_STATES, dtype=np.int64)
    for state in range(N_STATES):
        s, inside = decode_state(state)
        row = _rules(np.broadcast_to(s, (_N_CODES, len(s))), np.full(_N_CODES, inside), seen, at_most, below)
        offsets[state] = rows.setdefault(row.tobytes(), len(rows)) * _N_CODES
    offsets.setflags(write=False)
    return np.frombuffer(b"".join(rows), dtype=np.int8), offsets  # frombuffer: read-only


def _first_match(rules: list[tuple[np.ndarray, int]], default: int) -> np.ndarray:
    """The case of the first rule whose condition (A,) holds (np.select, without its overhead)."""
    case = np.full(rules[0][0].shape, default, dtype=np.int8)
    for condition, value in reversed(rules):  # the first rule writes last, so it wins
        case[condition] = value
    return case


@functools.lru_cache(maxsize=32)
def case_table(cfg: RewardConfig) -> tuple[np.ndarray, np.ndarray]:
    """(14,) each, by case: the constant part (general + case value) and the border-distance gain."""
    constant, gain = np.zeros(N_CASES + 1), np.zeros(N_CASES + 1)
    for case, (is_inside, field, sign) in CASES.items():
        constant[case] = (cfg.inside if is_inside else cfg.outside) + getattr(cfg, field)
        gain[case] = sign * (cfg.inside_distance_gain if sign > 0 else cfg.outside_distance_gain)
    constant.setflags(write=False)
    gain.setflags(write=False)
    return constant, gain


def reward(distances: np.ndarray, inside: np.ndarray, cfg: RewardConfig, sensors_cfg: SensorConfig,
           states: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Rewards (A,) float64 and pose cases (A,) int8 for readings (A, 4) and inside (A,).

    r = general + case value + gain * min(border_distance, distance_cap), border_distance the
    smallest reading (every reading inf only in case 11, which has no distance term: capped, it adds 0).
    states: the Q-table states (A,) of these readings, when the caller has them (see classify_pose).
    """
    distances = np.asarray(distances, dtype=np.float64)
    cases = classify_pose(distances, inside, sensors_cfg, states)
    constant, gain = case_table(cfg)
    border_distance = np.minimum.reduce(distances, axis=1, initial=cfg.distance_cap)  # the cap joins the min
    return constant.take(cases) + gain.take(cases) * border_distance, cases


def reward_bound(cfg: RewardConfig) -> float:
    """max |r| over every case and border distance: the reward is linear in d in [0, distance_cap]."""
    constant, gain = case_table(cfg)
    return float(max(np.abs(constant[1:]).max(), np.abs(constant[1:] + gain[1:] * cfg.distance_cap).max()))
