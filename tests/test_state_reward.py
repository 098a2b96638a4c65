"""State encoding (162 states) and the 13 pose cases of the reward (Fig. 2/3)."""

import itertools

import numpy as np
import pytest

from qrts_swarm.core.config import Config, RewardConfig, SensorConfig
from qrts_swarm.core.reward import CASES, classify_pose, reward, reward_bound
from qrts_swarm.core.state import N_STATES, decode_state, encode_state

INF = np.inf
SENSORS = SensorConfig()

# (case, readings [front-left, front, front-right, back] in m, inside, the pose they describe)
SYNTHETIC = [
    (1, [0.29, INF, 0.29, INF], True, "centred on a straight, nothing ahead"),
    (1, [0.29, 0.9, 0.28, 0.9], True, "centred, far borders ahead and behind"),
    (2, [0.30, 0.45, 0.30, INF], True, "centred, a bend 0.45 m ahead"),
    (3, [0.15, 0.70, 0.40, 0.70], True, "off-centre, the left border 0.15 m away"),
    (3, [0.25, 0.43, INF, INF], True, "angled 30 deg towards the left border"),
    (4, [0.40, INF, 0.13, INF], True, "off-centre, the right border 0.13 m away"),
    (5, [0.43, 0.25, 0.43, 0.25], True, "perpendicular to the border, 0.25 m from it"),
    (5, [0.01, 0.02, 0.15, INF], True, "nose into a corner: front within near"),
    (6, [INF, INF, INF, 0.05], False, "just out, heading straight away"),
    (6, [0.30, INF, INF, 0.10], False, "just out, the track behind-left"),
    (7, [INF, INF, 0.26, 0.07], False, "just out at 45 deg, the track behind-right"),
    (8, [INF, INF, 0.12, INF], False, "parallel to the track, the track on the right"),
    (8, [0.20, INF, INF, INF], False, "parallel to the track, the track on the left"),
    (9, [0.20, 0.30, INF, INF], False, "heading to the track, ahead-left"),
    (10, [INF, 0.22, 0.16, INF], False, "heading to the track, ahead-right"),
    (11, [INF, INF, INF, INF], False, "nothing within range"),
    (12, [0.68, 0.45, 0.68, 0.05], False, "in the hole, the border just crossed behind"),
    (13, [0.43, 0.25, 0.43, 0.25], False, "in the hole, heading at the inner border"),
]


@pytest.mark.parametrize("case, readings, inside, pose", SYNTHETIC, ids=[p for *_, p in SYNTHETIC])
def test_synthetic_pose_is_classified(case, readings, inside, pose):
    got = classify_pose(np.array([readings]), np.array([inside]), SENSORS)
    assert got.tolist() == [case]


def test_every_case_has_a_synthetic_pose():
    assert {c for c, *_ in SYNTHETIC} == set(range(1, 14)) == set(CASES)


# Real poses (x, y, heading) on the default ellipse (outer 1.2 x 0.75, inner 0.7 x 0.25).
REAL = [
    (1, (0.0, 0.5, 0.0), "centred on the top straight, heading +x"),
    (1, (0.0, -0.5, np.pi), "centred on the bottom straight, heading -x"),
    (2, (-0.26, 0.59, -2.08), "near the centre, the inner border 0.48 m ahead"),
    (3, (0.0, 0.62, 0.0), "0.12 m off-centre towards the outer (left) border"),
    (4, (0.0, 0.36, 0.0), "0.14 m off-centre towards the inner (right) border"),
    (5, (0.0, 0.5, np.pi / 2), "perpendicular to the outer border"),
    (6, (0.0, 0.8, np.pi / 2), "0.05 m out, heading away"),
    (7, (0.0, 0.8, np.pi / 4), "0.05 m out at 45 deg, the track behind-right"),
    (8, (0.0, 0.85, 0.0), "0.1 m out, parallel to the track"),
    (9, (1.0, 0.54, 3.07), "outside the x end, heading -x at the track"),
    (10, (0.0, 0.9, -np.pi / 4), "0.15 m out, heading in at 45 deg"),
    (11, (-1.55, -0.95, -np.pi / 2), "arena corner, heading down the left wall"),
    (12, (0.0, 0.2, -np.pi / 2), "in the hole, just came in from the track behind"),
    (13, (0.0, 0.0, np.pi / 2), "in the hole's centre, heading at the inner border"),
]


@pytest.mark.parametrize("case, pose, what", REAL, ids=[w for *_, w in REAL])
def test_real_pose_on_the_ellipse_is_classified(case, pose, what):
    tracks = pytest.importorskip("qrts_swarm.core.tracks")
    sensors = pytest.importorskip("qrts_swarm.core.sensors")
    track = tracks.get_track("ellipse")
    poses = np.array(pose, dtype=float).reshape(3, 1)
    distances = sensors.read_sensors(poses, track, SENSORS)
    assert classify_pose(distances, track.contains(poses[:2]), SENSORS).tolist() == [case]


def test_every_case_has_a_real_pose():
    assert {c for c, *_ in REAL} == set(range(1, 14))


def _reward_of(readings, inside, cfg=RewardConfig()):
    r, cases = reward(np.array([readings]), np.array([inside]), cfg, SENSORS)
    return float(r[0]), int(cases[0])


def test_reward_is_general_plus_case_value_plus_distance_term():
    cfg = RewardConfig()
    assert _reward_of([0.29, INF, 0.29, INF], True) == (cfg.inside + cfg.middle_clear, 1)
    assert _reward_of([INF] * 4, False) == (cfg.outside + cfg.lost, 11)
    r, _ = _reward_of([0.15, 0.70, 0.40, 0.70], True)
    assert r == pytest.approx(cfg.inside + cfg.towards_border + cfg.inside_distance_gain * 0.15, rel=1e-15)
    r, _ = _reward_of([INF, INF, 0.26, 0.07], False)
    assert r == pytest.approx(cfg.outside + cfg.came_out - cfg.outside_distance_gain * 0.07, rel=1e-15)
    capped = RewardConfig(distance_cap=0.5)  # beyond the cap the distance counts as the cap
    r, _ = _reward_of([INF, INF, INF, 0.9], False, capped)
    assert r == pytest.approx(capped.outside + capped.came_out - capped.outside_distance_gain * 0.5, rel=1e-15)


def test_reward_values_follow_field_changes():
    cfg = RewardConfig(middle_clear=7.0, inside=0.5)
    assert _reward_of([0.29, INF, 0.29, INF], True, cfg)[0] == 7.5


def _total(case: int, d: float, cfg: RewardConfig) -> float:
    """The documented formula: general + case value + sign * gain * min(d, cap)."""
    is_in, field, sign = CASES[case]
    gain = cfg.inside_distance_gain if sign > 0 else cfg.outside_distance_gain
    return (cfg.inside if is_in else cfg.outside) + getattr(cfg, field) + sign * gain * min(d, cfg.distance_cap)


def test_default_values_order_the_cases():
    cfg = RewardConfig()
    grid = np.linspace(0.0, cfg.distance_cap, 26)
    low = {c: min(_total(c, d, cfg) for d in grid) for c in CASES}
    high = {c: max(_total(c, d, cfg) for d in grid) for c in CASES}
    inside = [c for c, (is_in, *_) in CASES.items() if is_in]
    outside = [c for c in CASES if c not in inside]
    assert low[1] > max(high[c] for c in CASES if c != 1)  # centred and clear: the best pose
    assert low[2] > max(high[c] for c in (3, 4, 5))  # centred in a bend beats off-centre
    assert min(low[c] for c in inside) >= 0.0 > max(high[c] for c in outside)  # in always beats out
    near_border = np.linspace(0.0, SENSORS.mid, 11)  # cases 3-5 always have a reading within mid
    assert max(_total(5, d, cfg) for d in near_border) <= min(_total(3, d, cfg) for d in near_border)
    assert low[3] == low[4]
    assert high[11] < min(low[c] for c in outside if c != 11)  # track not seen: the highest penalty
    for d in grid:  # at the same distance: closer borders are worse inside, farther track worse outside
        assert _total(9, d, cfg) > _total(8, d, cfg) > _total(6, d, cfg)  # heading in > passing > leaving
        assert _total(3, d, cfg) > _total(5, d, cfg)
    assert _total(13, 0, cfg) > _total(12, 0, cfg)
    assert reward_bound(cfg) == max(max(abs(low[c]), abs(high[c])) for c in CASES)


def test_reward_matches_the_documented_formula_on_every_synthetic_pose():
    cfg = RewardConfig()
    for case, readings, inside, _ in SYNTHETIC:
        r, got = _reward_of(readings, inside, cfg)
        assert got == case
        assert r == pytest.approx(_total(case, float(np.min(readings)), cfg), rel=1e-15)


def test_reward_bound_holds_on_random_readings():
    rng = np.random.default_rng(3)
    cfg = RewardConfig()
    d = rng.uniform(0.0, 1.0, (20_000, 4))
    d[rng.random(d.shape) < 0.4] = INF
    r, cases = reward(d, rng.random(len(d)) < 0.5, cfg, SENSORS)
    assert set(np.unique(cases)) == set(range(1, 14))
    assert np.abs(r).max() <= reward_bound(cfg)
    assert np.abs(r).max() > 0.9 * reward_bound(cfg)  # the bound is attained, not loose


def test_encoding_round_trip_over_all_states():
    all_states = np.array(list(itertools.product([1, 2, 3], repeat=4)) * 2, dtype=np.int8)
    inside = np.repeat([False, True], 81)
    index = encode_state(all_states, inside)
    assert index.dtype == np.int64
    assert index.tolist() == list(range(N_STATES))  # the documented digit order, inside the top bit
    for i in range(N_STATES):
        states, flag = decode_state(i)
        assert states.tolist() == all_states[i].tolist() and flag == inside[i]
    with pytest.raises(ValueError):
        decode_state(N_STATES)


def test_encoding_of_one_state_by_the_formula():
    assert encode_state(np.array([[3, 1, 2, 3]]), np.array([True])).tolist() == [81 + 27 * 2 + 0 + 3 + 2]


def test_config_round_trip_keeps_reward_fields():
    cfg = Config(reward=RewardConfig(lost=-5.0))
    assert Config.from_dict(cfg.to_dict()).reward == cfg.reward
