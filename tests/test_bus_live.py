"""The bus on REAL Zenoh sessions over loopback (127.0.0.1, free ports, multicast scouting off)."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import click
import msgpack
import numpy as np
import pytest
from click.testing import CliRunner

from qrts_swarm.bus import keys
from qrts_swarm.bus.codec import N_STATES, Rejected, encode, q_bound
from qrts_swarm.bus.membership import Membership
from qrts_swarm.bus.node import Bus, TickGuard
from qrts_swarm.bus.session import BusError, SessionOptions, free_port, loopback_endpoint, open_session, run_router
from qrts_swarm.cli.options import bus_options

RUN = "live-1"
BOUND = q_bound(1.0, 0.8)
pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def endpoint():
    return loopback_endpoint(free_port())


@pytest.fixture
def pair(endpoint):
    """A listening world and a connecting agent, both peers; always closed."""
    world = Bus.open(SessionOptions(listen=[endpoint]), RUN, "world", "w0", q_bound=BOUND)
    try:
        agent = Bus.open(SessionOptions(connect=[endpoint]), RUN, "agent", "a0", q_bound=BOUND)
        try:
            yield world, agent
        finally:
            agent.close()
    finally:
        world.close()


def wait_matching(bus: Bus, key: str, timeout: float = 2.0) -> None:
    """Block until a subscriber for `key` is known to `bus` (declarations take a few ms to travel)."""
    publisher = bus.publisher(key)
    deadline = time.monotonic() + timeout
    while not publisher.matching_status.matching:
        assert time.monotonic() < deadline, f"no subscriber matched {key}"
        time.sleep(0.005)


def wait_until(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


MESSAGES = [  # (key, kind, fields) for every published kind
    (keys.tick(RUN), "tick", dict(tick=3, episode=0, training=True, agents=["a0", "a1"],
                                  distances=np.array([[0.1, np.inf, 0.3, 0.9], [1, 1, 1, 1]]),
                                  inside=np.array([True, False]), nearby=np.array([False, True]),
                                  poses=np.arange(6.0).reshape(3, 2))),
    (keys.act(RUN, "a0"), "act", dict(tick=3, agent="a0", action=1)),
    (keys.q_rows(RUN, "a0"), "q_rows", dict(tick=3, agent="a0", states=np.array([4, 9]), values=np.ones((2, 3)))),
    (keys.qsw(RUN), "qsw_rows", dict(tick=3, states=np.array([4]), values=-np.ones((1, 3)), members=["a0"])),
    (keys.metrics(RUN, "agent", "a0"), "metrics", dict(time=time.time(), role="agent", id="a0", pid=1,
                                                       host="h", tick=3, reward=0.5)),
    (keys.ctl(RUN, "a0"), "ctl", dict(op="stop", target="a0", args={}, request_id="q1")),
    (keys.ctl_reply(RUN, "q1"), "reply", dict(request_id="q1", ok=True, result={"stopped": 1})),
    (keys.fault(RUN), "fault", dict(op="delay", args={"delay_s": 0.1}, request_id="q2")),
]


def test_every_kind_goes_through_and_is_counted(pair):
    world, agent = pair
    inboxes = {kind: world.inbox(key, kind) for key, kind, _ in MESSAGES}
    everything = world.inbox(keys.everything(RUN), None)  # a monitor: any known kind
    for key, kind, fields in MESSAGES:
        wait_matching(agent, key)
        assert agent.put(key, kind, **fields)
        got = inboxes[kind].get(timeout=2.0)
        assert got is not None, kind
        assert got[0] == key and got[1]["kind"] == kind
        for name, value in fields.items():
            np.testing.assert_array_equal(got[1][name], value)
    # the catch-all is a second subscriber: wait for each message there too, never just drain
    seen = [everything.get(timeout=2.0) for _ in MESSAGES]
    assert [m["kind"] for _, m in seen if m] == [kind for _, kind, _ in MESSAGES]
    assert everything.drain() == []
    assert json.loads(json.dumps(world.stats())) == world.stats()  # JSON-friendly, for summary.json
    sent, received = agent.stats()["out"], world.stats()["in"]
    assert {kind for _, kind, _ in MESSAGES} == set(sent) == set(received)
    # each message arrived twice: once on its own inbox, once on the catch-all
    assert all(received[k]["messages"] == 2 * sent[k]["messages"] == 2 for k in sent)


def test_malformed_payloads_are_counted_and_the_subscriber_keeps_going(pair):
    world, agent = pair
    key = keys.act(RUN, "a0")
    acts = world.inbox(keys.act_all(RUN), "act")
    wait_matching(agent, key)
    agent.session.put(key, b"\x00not msgpack\xff")  # raw zenoh, bypassing the codec
    agent.session.put(key, b"\x81\xa1v\x01")  # a map without kind
    agent.put(keys.act(RUN, "a0"), "act", tick=1, agent="a0", action=0)
    agent.session.put(keys.act(RUN, "a7"), msgpack.packb(
        {"v": 1, "kind": "act", "tick": 2, "agent": "a0", "action": 0}))  # key says a7: id mismatch
    agent.put(keys.act(RUN, "a0"), "act", tick=3, agent="a0", action=2)
    good = [acts.get(timeout=2.0), acts.get(timeout=2.0)]
    assert [m["tick"] for _, m in good] == [1, 3]
    assert wait_until(lambda: sum(world.stats()["rejected"].values()) == 3, 2.0)
    assert world.stats()["rejected"] == {"id_mismatch": 1, "missing_field": 1, "not_msgpack": 1}
    assert world.stats()["in"]["act"]["messages"] == 2


def test_a_tick_carries_row_messages_each_checked_and_a_bad_one_left_out(pair):
    # staleness >= 1: the world forwards the row messages it took, unchanged, inside its next tick
    world, agent = pair
    ticks = agent.inbox(keys.tick(RUN), "tick")
    rows = world.inbox(keys.q_rows_all(RUN), "q_rows")
    taken = []
    world.subscribe(keys.q_rows_all(RUN), "q_rows", lambda key, message: taken.append(message), keep_payload=True)
    wait_matching(agent, keys.q_rows(RUN, "a0"))
    agent.put(keys.q_rows(RUN, "a0"), "q_rows", tick=3, agent="a0", states=np.array([4]), values=np.ones((1, 3)))
    assert rows.get(timeout=2.0) is not None and wait_until(lambda: len(taken) == 1, 2.0)
    hostile = msgpack.packb({"v": 1, "kind": "q_rows", "tick": 3, "agent": "a1", "states": "no"})
    wrong_kind = encode("act", tick=3, agent="a1", action=0)
    too_big = encode("qsw_rows", tick=3, states=np.array([0]), values=np.full((1, 3), 2 * BOUND), members=["a0"])
    _, tick_fields = MESSAGES[0][1:]
    wait_matching(world, keys.tick(RUN))
    world.put(keys.tick(RUN), "tick", **{**tick_fields, "tick": 4},
              carried=[taken[0]["payload"], hostile, wrong_kind, too_big])
    got = ticks.get(timeout=2.0)
    assert got is not None
    carried = got[1]["carried"]
    assert [(m["kind"], m["agent"], m["tick"]) for m in carried] == [("q_rows", "a0", 3)]
    np.testing.assert_array_equal(carried[0]["values"], np.ones((1, 3)))
    assert agent.stats()["rejected"] == {"bad_type": 1, "wrong_kind": 1, "out_of_range": 1}


def test_a_world_reads_only_acts_and_rows_on_its_two_chunk_subscription_and_no_tick_moves_its_window(pair):
    # the p2p world with --staleness >= 1 takes acts and rows through one subscription on qrts/<run>/*/*
    world, agent = pair
    got = []
    world.subscribe(keys.two_chunks_all(RUN), {"act": "act", "q": "q_rows"}, lambda key, m: got.append(m["kind"]))
    world.tick_guard.advance(10)
    forged = encode("tick", **{**MESSAGES[0][2], "tick": 14})
    wait_matching(agent, keys.act(RUN, "a0"))
    for key in (keys.fault(RUN), keys.q_rows(RUN, "a0"), keys.act(RUN, "a0")):
        for _ in range(30):  # each would move a following window by up to 4 ticks
            agent.session.put(key, forged)
    agent.put(keys.act(RUN, "a0"), "act", tick=11, agent="a0", action=1)
    agent.put(keys.q_rows(RUN, "a0"), "q_rows", tick=11, agent="a0", states=np.array([3]), values=np.ones((1, 3)))
    assert wait_until(lambda: len(got) == 2, 2.0)
    assert got == ["act", "q_rows"] and world.tick_guard.current == 10
    world.tick_guard.check({"kind": "tick", "tick": 13})  # in the window, yet the sender of ticks does not follow it
    assert world.tick_guard.current == 10
    assert world.stats()["rejected"] == {"wrong_kind": 60}  # on q/ and act/: refused; on fault/req: not read


def test_a_tick_that_jumped_from_inside_the_window_is_followed_at_once():
    # a world of several sites, cut off and back, joins the others' tick: its agents follow it without the 3 s resync
    guard = TickGuard()
    guard.check({"kind": "tick", "tick": 600})
    with pytest.raises(Rejected, match="future_tick"):
        guard.check({"kind": "tick", "tick": 1500})
    with pytest.raises(Rejected, match="future_tick"):  # a jump from a tick this node never had: not taken
        guard.check({"kind": "tick", "tick": 1500, "jumped_from": 300})
    with pytest.raises(Rejected, match="future_tick"):  # only a tick message moves the window
        guard.check({"kind": "q_rows", "tick": 1500, "jumped_from": 601})
    guard.check({"kind": "tick", "tick": 1500, "jumped_from": 601})
    assert guard.current == 1500
    with pytest.raises(Rejected, match="stale_tick"):  # a "jump" backwards is no jump
        guard.check({"kind": "tick", "tick": 1300, "jumped_from": 1499})
    with pytest.raises(Rejected, match="stale_tick"):
        guard.check({"kind": "q_rows", "tick": 601})
    assert guard.current == 1500


def test_handler_exception_is_counted_not_raised(pair):
    world, agent = pair
    calls = []

    def handler(key, message):
        calls.append(message["tick"])
        raise RuntimeError("handler bug")

    world.subscribe(keys.act_all(RUN), "act", handler)
    wait_matching(agent, keys.act(RUN, "a0"))
    for tick in range(3):
        agent.put(keys.act(RUN, "a0"), "act", tick=tick, agent="a0", action=0)
    assert wait_until(lambda: len(calls) == 3, 2.0)
    assert world.stats()["handler_errors"] == 3 and calls == [0, 1, 2]


def test_fault_hook_drops_with_seeded_rng_and_delays(pair):
    world, agent = pair
    key = keys.act(RUN, "a0")
    acts = world.inbox(keys.act_all(RUN), "act")
    wait_matching(agent, key)
    agent.set_fault("out", drop_rate=0.5)
    sent = [agent.put(key, "act", tick=t, agent="a0", action=0) for t in range(200)]
    assert 60 < sum(sent) < 140 and agent.stats()["dropped"]["out"] == 200 - sum(sent)
    assert wait_until(lambda: len(acts) == sum(sent), 2.0)
    acts.drain()
    agent.set_fault("out")  # heal
    world.set_fault("in", delay_s=0.2, peer="a0")
    start = time.monotonic()
    agent.put(key, "act", tick=500, agent="a0", action=0)
    got = acts.get(timeout=2.0)
    assert got is not None and got[1]["tick"] == 500 and time.monotonic() - start >= 0.2
    assert world.stats()["delayed"]["in"] == 1


def test_queryable_table_and_get_with_timeout(pair):
    world, agent = pair
    table = np.linspace(-BOUND, BOUND, N_STATES * 3).reshape(N_STATES, 3)
    agent.serve(keys.q_table(RUN, "a0"), "table", lambda: {"tick": 7, "owner": "a0", "q": table})
    replies = []
    assert wait_until(lambda: bool(replies.extend(world.get(keys.q_table_all(RUN), "table", timeout=0.5)) or replies), 3.0)
    key, message = replies[0]
    assert key == keys.q_table(RUN, "a0") and message["tick"] == 7
    np.testing.assert_array_equal(message["q"], table)
    start = time.monotonic()
    assert world.get(keys.qsw_table(RUN), "table", timeout=0.3) == []  # nobody serves it: bounded wait
    assert time.monotonic() - start < 1.0


CHILD = textwrap.dedent("""
    import sys, time
    from qrts_swarm.bus.node import Bus
    from qrts_swarm.bus.session import SessionOptions
    with Bus.open(SessionOptions(connect=[sys.argv[1]]), sys.argv[2], "agent", "child") as bus:
        print("ready", flush=True)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            time.sleep(0.05)
""")


@pytest.mark.parametrize("sig, limit_s", [(signal.SIGKILL, 1.0), (signal.SIGSTOP, 2.0)])
def test_membership_notices_a_killed_or_hung_child(endpoint, sig, limit_s):
    changes = []
    with Bus.open(SessionOptions(listen=[endpoint]), RUN, "monitor", "m0") as monitor:
        members = Membership(monitor, on_change=lambda event, m: changes.append((event, m.node_id)))
        assert [m.node_id for m in members.current("monitor")] == ["m0"]
        child = subprocess.Popen([sys.executable, "-c", CHILD, endpoint, RUN], stdout=subprocess.PIPE, text=True)
        try:
            assert child.stdout.readline().strip() == "ready"
            assert members.wait_for("agent", 1, timeout=3.0), "child token never appeared"
            joined = members.current("agent")[0]
            assert joined.node_id == "child" and joined.alive
            start = time.monotonic()
            child.send_signal(sig)
            assert members.wait_gone("agent", "child", timeout=5.0)
            noticed_s = time.monotonic() - start
            print(f"\nmembership noticed {sig.name} after {noticed_s * 1000:.0f} ms")
            assert noticed_s < limit_s
            assert ("joined", "child") in changes and changes[-1] == ("left", "child")
            assert members.history()[-1].left is not None and members.current("agent") == []
        finally:
            child.send_signal(signal.SIGCONT)
            child.kill()
            child.wait(timeout=5)


def test_a_token_the_subscriber_said_gone_is_found_again_by_asking_and_a_stale_reply_changes_nothing(pair):
    """Membership.refresh: with 70 processes starting, a world's liveliness subscriber was seen to miss live agents'
    tokens or to say them gone; a `get` sent after that finds them (the run's worlds ask every 5 s while waiting)."""
    world, agent = pair  # a0's token is alive
    members = Membership(world)
    assert members.wait_for("agent", 1, timeout=3.0)
    key = keys.alive(RUN, "agent", "a0")
    members._apply(key, joined=False)  # the subscriber's word (the sample Zenoh delivered wrongly, made by hand)
    assert members.ids("agent") == []
    asked = members._events
    members._apply(key, joined=True)
    members._apply(key, joined=False)  # a reply to a get sent before these samples is older than they are
    members._apply(key, joined=True, asked=asked)
    assert members.ids("agent") == []
    members.refresh(timeout=2.0)  # a real get through Zenoh, after every sample: it is newer
    assert members.ids("agent") == ["a0"]
    assert [m.left is None for m in members.history() if m.node_id == "a0"] == [False, False, True]


def test_router_routes_between_two_clients():
    port = free_port()
    router_endpoint = loopback_endpoint(port)
    stop, ready = threading.Event(), threading.Event()
    router = threading.Thread(target=run_router, args=(SessionOptions(listen=[router_endpoint]), stop,
                                                       lambda session: ready.set()), daemon=True)
    router.start()
    try:
        assert ready.wait(3.0), "router did not start"
        client_options = SessionOptions(mode="client", connect=[router_endpoint])
        with Bus.open(client_options, RUN, "world", "w0") as world, Bus.open(client_options, RUN, "agent", "a0") as agent:
            ticks = agent.inbox(keys.tick(RUN), "tick")
            _, kind, fields = MESSAGES[0]
            wait_matching(world, keys.tick(RUN))
            world.put(keys.tick(RUN), kind, **fields)
            got = ticks.get(timeout=2.0)
            assert got is not None and got[1]["agents"] == ["a0", "a1"]
            members = Membership(world)
            assert members.wait_for("agent", 1, timeout=2.0)
    finally:
        stop.set()
        router.join(timeout=5)
    assert not router.is_alive()


def test_round_trip_latency_tick_to_act(pair):
    """World puts a tick, the agent answers with an act from its handler: the lockstep round trip."""
    world, agent = pair
    answered = threading.Event()
    agent.subscribe(keys.tick(RUN), "tick",
                    lambda key, m: agent.put(keys.act(RUN, "a0"), "act", tick=m["tick"], agent="a0", action=2))
    world.subscribe(keys.act_all(RUN), "act", lambda key, m: answered.set())
    wait_matching(world, keys.tick(RUN))
    wait_matching(agent, keys.act(RUN, "a0"))
    _, kind, fields = MESSAGES[0]
    samples = []
    for tick in range(150):
        answered.clear()
        start = time.perf_counter()
        world.put(keys.tick(RUN), kind, **dict(fields, tick=tick))
        assert answered.wait(2.0)
        samples.append(time.perf_counter() - start)
    median_us = float(np.median(samples[20:]) * 1e6)
    print(f"\ntick->act round trip median {median_us:.0f} us")
    assert median_us < 20_000


def test_session_errors_are_one_line_and_name_the_option(endpoint, tmp_path):
    with open_session(SessionOptions(listen=[endpoint])) as holder:
        with pytest.raises(BusError, match=r"^--listen tcp/127\.0\.0\.1:\d+: .*port in use"):
            open_session(SessionOptions(listen=[endpoint]))
    nobody = loopback_endpoint(free_port())
    with pytest.raises(BusError, match="^--connect .*nothing answers"):
        open_session(SessionOptions(mode="client", connect=[nobody]))
    for bad in ["garbage", "tcp/127.0.0.1", "tcp/127.0.0.1:99999", "tcp/not an address:7447"]:
        with pytest.raises(BusError, match="^--connect") as info:
            open_session(SessionOptions(connect=[bad]))
        assert "\n" not in str(info.value)
    broken = tmp_path / "zenoh.json5"
    broken.write_text("{ mode: ")
    with pytest.raises(BusError, match="^--zenoh-config .*cannot be read"):
        open_session(SessionOptions(config_file=str(broken)))
    with pytest.raises(BusError, match="^--mode client needs"):
        open_session(SessionOptions(mode="client"))
    assert holder.is_closed()


def test_click_options_build_session_options(endpoint):
    seen = []

    @click.command()
    @bus_options
    def node(session_options):
        seen.append(session_options)

    runner = CliRunner()
    result = runner.invoke(node, ["--mode", "client", "--connect", endpoint, "--connect", "tcp/127.0.0.1:1"])
    assert result.exit_code == 0, result.output
    assert seen[-1] == SessionOptions(mode="client", connect=[endpoint, "tcp/127.0.0.1:1"])
    result = runner.invoke(node, ["--listen", "tcp/127.0.0.1:notaport"])
    assert result.exit_code == 2 and "--listen" in result.output


def test_docs_example_subscriber_follows_a_run(endpoint, tmp_path):
    """The ~20-line script in docs/bus.md (zenoh + msgpack only) must keep working."""
    page = (Path(__file__).resolve().parents[1] / "docs" / "bus.md").read_text()
    script = tmp_path / "follow.py"
    script.write_text(re.search(r"```python\n(.*?)```", page, re.S).group(1))
    with Bus.open(SessionOptions(listen=[endpoint]), RUN, "world", "w0") as world:
        follower = subprocess.Popen([sys.executable, str(script), RUN, endpoint], stdin=subprocess.PIPE,
                                    stdout=subprocess.PIPE, text=True)
        try:
            assert follower.stdout.readline().startswith("members: ['qrts/live-1/alive/world/w0']")
            assert follower.stdout.readline().startswith("following")
            wait_matching(world, keys.tick(RUN))
            _, kind, fields = MESSAGES[0]
            world.put(keys.tick(RUN), kind, **dict(fields, tick=41))
            assert follower.stdout.readline().strip() == "41 inside: 0.5"
            out, _ = follower.communicate("\n", timeout=10)
            assert follower.returncode == 0
        finally:
            follower.kill()
            follower.wait(timeout=5)


def test_shared_memory_is_off_by_default_and_a_config_file_decides_otherwise(tmp_path):
    """SHM maps ~15-25 MB per process on its first query and none of our payloads use it."""
    from qrts_swarm.bus.session import build_config

    assert build_config(SessionOptions()).get_json("transport/shared_memory/enabled") == "false"
    config_file = tmp_path / "zenoh.json5"
    config_file.write_text("{transport: {shared_memory: {enabled: true}}}")
    assert build_config(SessionOptions(config_file=str(config_file))).get_json("transport/shared_memory/enabled") == "true"
