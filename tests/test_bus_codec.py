"""Codec and keys: round trip of every kind, and every rejection reason from a crafted payload."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qrts_swarm.bus import codec, keys
from qrts_swarm.bus.codec import (KINDS, MAX_PAYLOAD_BYTES, N_ACTIONS, N_STATES, REASONS, SCHEMA_VERSION,
                                  Rejected, decode, encode, q_bound)

BOUND = q_bound(1.0, 0.8)  # 5.0
ids = st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True)
ticks = st.integers(0, 2**40)


def sample_fields(kind: str, n: int = 3, k: int = 2) -> dict:
    """A valid field set for `kind` with n agents and k rows."""
    agents = [f"a{i}" for i in range(n)]
    rows = dict(states=np.arange(k) * 7, values=np.linspace(-BOUND, BOUND, k * 3).reshape(k, 3))
    return {
        "tick": dict(tick=5, episode=1, training=True, agents=agents,
                     distances=np.array([[0.1, np.inf, 0.7, 2.0]] * n), inside=np.arange(n) % 2 == 0,
                     nearby=np.zeros(n, bool), poses=np.arange(3.0 * n).reshape(3, n),
                     in_range=np.eye(n, dtype=bool)),
        "roster": dict(tick=5, site=1, agents=agents),
        "act": dict(tick=5, agent="a1", action=2),
        "q_rows": dict(tick=5, agent="a1", **rows),
        "qsw_rows": dict(tick=5, members=agents, **rows),
        "table": dict(tick=5, owner="a1", q=np.full((N_STATES, N_ACTIONS), -1.5)),
        "metrics": dict(time=1.7e9, role="agent", id="a1", pid=42, host="box", tick=5, reward=-0.5, ticks_per_s=300),
        "ctl": dict(op="spawn", target="all", args={"count": 2, "ids": ["a9"], "opt": None}, request_id="r-1"),
        "fault": dict(op="drop", args={"rate": 0.2, "peers": ["a1", "a2"]}, request_id="r-2"),
        "reply": dict(request_id="r-1", ok=False, error="no such agent", result={}),
    }[kind]


def assert_same(fields: dict, message: dict) -> None:
    for name, value in fields.items():
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(message[name], value)
            assert message[name].shape == value.shape
        else:
            assert message[name] == value


def repack(payload: bytes, **changes) -> bytes:
    """Unpack a valid payload, apply changes (None deletes a field), pack again: a crafted payload."""
    wire = msgpack.unpackb(payload, raw=False)
    for name, value in changes.items():
        if value is None:
            wire.pop(name, None)
        else:
            wire[name] = value
    return msgpack.packb(wire, use_bin_type=True)


def reason_of(kind: str, payload: bytes, **kwargs) -> str:
    with pytest.raises(Rejected) as info:
        decode(kind, payload, **kwargs)
    return info.value.reason


@pytest.mark.parametrize("kind", KINDS)
def test_round_trip_every_kind(kind):
    fields = sample_fields(kind)
    message = decode(kind, encode(kind, **fields), q_bound=BOUND)
    assert message["v"] == SCHEMA_VERSION and message["kind"] == kind
    assert_same(fields, message)


def test_decoded_arrays_are_read_only_views_with_schema_dtypes():
    message = decode("tick", encode("tick", **sample_fields("tick")))
    assert message["distances"].dtype == np.float64 and not message["distances"].flags.writeable
    assert message["inside"].dtype == np.bool_
    assert math.isinf(message["distances"][0, 1])


def test_optional_in_range_may_be_omitted_and_empty_rows_are_valid():
    fields = sample_fields("tick")
    del fields["in_range"]
    assert "in_range" not in decode("tick", encode("tick", **fields))
    empty = decode("q_rows", encode("q_rows", tick=0, agent="a0", states=np.zeros(0, int), values=np.zeros((0, 3))))
    assert empty["states"].shape == (0,) and empty["values"].shape == (0, 3)


def test_with_sites_in_range_spans_the_whole_swarm_and_without_them_the_ticks_agents():
    fields = sample_fields("tick")  # 3 agents of this site
    wide = dict(fields, swarm=["a0", "a1", "a2", "a7", "a9"], in_range=np.ones((3, 5), dtype=bool))
    assert decode("tick", encode("tick", **wide))["in_range"].shape == (3, 5)
    with pytest.raises(Rejected, match="bad_shape"):  # no swarm: the columns are the agents
        encode("tick", **dict(fields, in_range=np.ones((3, 5), dtype=bool)))
    with pytest.raises(Rejected, match="bad_shape"):
        encode("tick", **dict(wide, swarm=["a0", "a1", "a2", "a7"]))


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 20), tick=ticks, episode=st.integers(0, 1000), training=st.booleans(),
       seed=st.integers(0, 2**32 - 1), with_range=st.booleans())
def test_tick_round_trip_random(n, tick, episode, training, seed, with_range):
    rng = np.random.default_rng(seed)
    distances = np.where(rng.random((n, 4)) < 0.3, np.inf, rng.random((n, 4)) * 3)
    fields = dict(tick=tick, episode=episode, training=training, agents=[f"r{i}" for i in range(n)],
                  distances=distances, inside=rng.random(n) < 0.5, nearby=rng.random(n) < 0.5,
                  poses=rng.normal(size=(3, n)), in_range=(rng.random((n, n)) < 0.5) if with_range else None)
    message = decode("tick", encode("tick", **fields))
    assert_same({k: v for k, v in fields.items() if v is not None}, message)


@settings(max_examples=60, deadline=None)
@given(agent=ids, tick=ticks, states=st.sets(st.integers(0, N_STATES - 1), max_size=N_STATES),
       seed=st.integers(0, 2**32 - 1))
def test_q_rows_round_trip_random(agent, tick, states, seed):
    states = np.array(sorted(states), dtype=np.int64)
    values = np.random.default_rng(seed).uniform(-BOUND, BOUND, (states.size, 3))
    payload = encode("q_rows", tick=tick, agent=agent, states=states, values=values)
    message = decode("q_rows", payload, key_id=agent, q_bound=BOUND)
    assert_same(dict(tick=tick, agent=agent, states=states, values=values), message)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_are_rejected_never_crash(data):
    for kind in KINDS:
        with pytest.raises(Rejected) as info:
            decode(kind, data)
        assert info.value.reason in REASONS


@settings(max_examples=100, deadline=None)
@given(value=st.one_of(st.integers(-2**63, 2**64 - 1), st.floats(), st.text(max_size=5), st.none(), st.booleans(),
                       st.lists(st.integers(-2**63, 2**63 - 1), max_size=3), st.binary(max_size=8)),
       kind=st.sampled_from(KINDS), data=st.data())
def test_any_field_with_a_wrong_msgpack_value_is_rejected_or_valid(value, kind, data):
    """Replace one field with an arbitrary value: decode must either accept it or raise Rejected."""
    payload = encode(kind, **sample_fields(kind))
    field = data.draw(st.sampled_from(sorted(msgpack.unpackb(payload, raw=False))))
    try:
        decode(kind, repack(payload, **{field: value}), q_bound=BOUND)
    except Rejected as exc:
        assert exc.reason in REASONS


def test_every_reason_from_a_crafted_payload():
    q = encode("q_rows", **sample_fields("q_rows"))
    tick = encode("tick", **sample_fields("tick"))
    states = msgpack.unpackb(q, raw=False)["states"]
    values = msgpack.unpackb(q, raw=False)["values"]
    nan_values = dict(values, data=np.array([[np.nan, 0, 0], [0, 0, 0]]).tobytes())
    big_values = dict(values, data=np.full((2, 3), BOUND * 2).tobytes())
    crafted = {
        "oversized": ("q_rows", b"\x80" * (MAX_PAYLOAD_BYTES + 1), {}),
        "not_msgpack": ("q_rows", b"\xc1\xc1\xc1", {}),
        "not_a_map": ("q_rows", msgpack.packb([1, 2, 3]), {}),
        "wrong_kind": ("act", q, {}),
        "bad_version": ("q_rows", repack(q, v=2), {}),
        "missing_field": ("q_rows", repack(q, values=None), {}),
        "unknown_field": ("q_rows", repack(q, colour="red"), {}),
        "bad_type": ("q_rows", repack(q, tick="5"), {}),
        "bad_shape": ("q_rows", repack(q, states=dict(states, shape=[3])), {}),
        "non_finite": ("q_rows", repack(q, values=nan_values), {}),
        "out_of_range": ("q_rows", repack(q, values=big_values), {"q_bound": BOUND}),
        "bad_id": ("q_rows", repack(q, agent="a/b"), {}),
        "duplicate": ("q_rows", repack(q, states=dict(states, data=np.array([3, 3], "<i4").tobytes())), {}),
        "id_mismatch": ("q_rows", q, {"key_id": "a2"}),
    }
    assert set(crafted) == set(REASONS)
    for reason, (kind, payload, kwargs) in crafted.items():
        assert reason_of(kind, payload, **kwargs) == reason, reason
    assert reason_of("tick", repack(tick, training=1)) == "bad_type"  # an int is not a bool


@pytest.mark.parametrize("bad, reason", [
    ({"action": 3}, "out_of_range"), ({"action": -1}, "out_of_range"), ({"action": True}, "bad_type"),
    ({"action": 1.0}, "bad_type"), ({"tick": -1}, "out_of_range"), ({"agent": ""}, "bad_id"),
    ({"agent": "x" * 65}, "bad_id"),
])
def test_act_field_checks(bad, reason):
    payload = repack(encode("act", **sample_fields("act")), **bad)
    assert reason_of("act", payload) == reason


def test_state_and_array_checks():
    fields = sample_fields("q_rows")
    for states, reason in [(np.array([0, N_STATES]), "out_of_range"), (np.array([-1, 4]), "out_of_range")]:
        with pytest.raises(Rejected) as info:
            encode("q_rows", **dict(fields, states=states))
        assert info.value.reason == reason
    with pytest.raises(Rejected, match="bad_shape"):
        encode("q_rows", **dict(fields, values=np.zeros((2, 4))))
    with pytest.raises(Rejected, match="bad_shape"):  # k disagrees between states and values
        encode("q_rows", **dict(fields, values=np.zeros((3, 3))))
    with pytest.raises(Rejected, match="non_finite"):
        encode("q_rows", **dict(fields, values=np.array([[np.inf, 0, 0], [0, 0, 0]])))
    with pytest.raises(Rejected, match="bad_type"):
        encode("q_rows", **dict(fields, states=np.array([0.5, 1.5])))
    tick = sample_fields("tick")
    with pytest.raises(Rejected, match="bad_shape"):  # N from agents, poses must be 3 x N
        encode("tick", **dict(tick, poses=np.zeros((3, 4))))
    with pytest.raises(Rejected, match="non_finite"):  # +inf is fine for distances, NaN never
        encode("tick", **dict(tick, distances=np.full((3, 4), np.nan)))
    with pytest.raises(Rejected, match="out_of_range"):
        encode("tick", **dict(tick, distances=np.full((3, 4), -0.1)))
    with pytest.raises(Rejected, match="non_finite"):
        encode("tick", **dict(tick, poses=np.full((3, 3), np.inf)))
    raw = msgpack.unpackb(encode("tick", **tick), raw=False)
    assert reason_of("tick", repack(encode("tick", **tick), inside=dict(raw["inside"], data=b"\x02\x00\x01"))) == "out_of_range"


def test_q_bound_is_the_callers_and_inclusive():
    at_bound = dict(sample_fields("table"), q=np.full((N_STATES, 3), -BOUND))
    payload = encode("table", **at_bound)
    assert decode("table", payload, q_bound=BOUND)["q"].min() == -BOUND
    assert reason_of("table", payload, q_bound=BOUND * 0.99) == "out_of_range"
    with pytest.raises(Rejected, match="bad_shape"):
        encode("table", **dict(at_bound, q=np.zeros((N_STATES - 1, 3))))
    with pytest.raises(ValueError):
        q_bound(1.0, 1.0)


def test_metrics_free_fields_and_ctl_args():
    fields = sample_fields("metrics")
    assert decode("metrics", encode("metrics", **fields))["ticks_per_s"] == 300
    for bad, reason in [({"note": "text"}, "bad_type"), ({"loss": math.nan}, "non_finite"),
                        ({"Bad-Name": 1}, "unknown_field"), ({"role": "wizard"}, "bad_id")]:
        with pytest.raises(Rejected) as info:
            encode("metrics", **dict(fields, **bad))
        assert info.value.reason == reason
    ctl = sample_fields("ctl")
    with pytest.raises(Rejected, match="out_of_range"):
        encode("ctl", **dict(ctl, op="Spawn Now"))
    with pytest.raises(Rejected, match="non_finite"):
        encode("ctl", **dict(ctl, args={"x": [math.inf]}))
    with pytest.raises(Rejected, match="bad_type"):
        encode("ctl", **dict(ctl, args=[1, 2]))
    assert reason_of("ctl", encode("ctl", **ctl), key_id="a0") == "id_mismatch"
    with pytest.raises(Rejected, match="wrong_kind"):
        encode("nonsense", tick=1)
    assert decode(None, encode("ctl", **ctl))["kind"] == "ctl"  # any known kind
    assert reason_of(None, repack(encode("ctl", **ctl), kind="nonsense")) == "wrong_kind"


def test_keys_layout_parse_and_ids():
    run = "run-1"
    assert keys.tick(run) == "qrts/run-1/tick"
    assert keys.q_table(run, "a0") == "qrts/run-1/q/a0/table"
    for key, channel, node in [(keys.act(run, "a0"), "act", "a0"), (keys.q_rows(run, "a0"), "q", "a0"),
                               (keys.q_table(run, "a0"), "q_table", "a0"), (keys.qsw(run), "qsw", None),
                               (keys.qsw_table(run), "qsw_table", None), (keys.ctl(run, "all"), "ctl", "all"),
                               (keys.alive(run, "agent", "a0"), "alive", "a0"), (keys.fault(run), "fault", None),
                               (keys.ctl_reply(run, "r1"), "ctl_reply", "r1"),
                               (keys.metrics(run, "world", "w"), "metrics", "w"),
                               (keys.tick(run, 3), "tick", "world-3"), (keys.carry(run, 3), "carry", "world-3"),
                               (keys.roster(run, 12), "roster", "world-12")]:
        parsed = keys.parse(key)
        assert (parsed.run_id, parsed.channel, parsed.node_id) == (run, channel, node)
    for bad in ["", "a/b", "a*", "x" * 65, "é", None]:
        with pytest.raises(keys.BadKey, match="invalid"):
            keys.act(run, bad)
    with pytest.raises(keys.BadKey, match="role"):
        keys.alive(run, "wizard", "a0")
    with pytest.raises(keys.BadKey, match="site"):
        keys.tick(run, -1)
    assert keys.world_id(0, 1) == "world" and keys.world_id(2, 3) == "world-2"  # one site keeps the old id
    with pytest.raises(keys.BadKey, match="not a qrts-swarm key"):
        keys.parse("qrts/run-1/alive/wizard/a0")


@given(st.lists(st.integers(0, N_STATES - 1), max_size=12))
def test_repeated_states_are_found_exactly_as_np_unique_would(states):
    array = np.array(states, dtype="<i4")
    assert codec._has_repeats(array) == (np.unique(array).size != array.size)
    fields = dict(sample_fields("q_rows"), states=array, values=np.zeros((array.size, 3)))
    if np.unique(array).size != array.size:
        with pytest.raises(Rejected, match="duplicate"):
            encode("q_rows", **fields)
    else:
        assert decode("q_rows", encode("q_rows", **fields))["states"].tolist() == states


def test_a_state_beyond_the_wire_int32_is_refused_before_packing():
    with pytest.raises(Rejected, match="does not fit <i4"):
        encode("q_rows", **dict(sample_fields("q_rows"), states=np.array([2**40, 1]), values=np.zeros((2, 3))))
