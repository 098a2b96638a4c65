"""The link model on the bus: real processes on 127.0.0.1 under a fault schedule end with the in-process
engine's tables, never wait on a row the model dropped, and the relay's forwarded rows stay bounded.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from qrts_swarm.bus import Bus, Inbox, SessionOptions, keys
from qrts_swarm.bus.codec import Rejected, decode, encode
from qrts_swarm.bus.membership import Membership
from qrts_swarm.bus.session import free_port, loopback_endpoint
from qrts_swarm.core.config import Config, LearningConfig, LinkConfig, RobotConfig
from qrts_swarm.core.state import N_STATES
from qrts_swarm.engine import rundir
from qrts_swarm.engine.train import train
from qrts_swarm.nodes.lockstep import Lockstep
from qrts_swarm.nodes.run_config import run_q_bound
from qrts_swarm.nodes.sharing import create_share, row_stamp, subscribe_ticks_and_rows
from processes import kill_processes_with  # tests/processes.py

pytestmark = pytest.mark.timeout(120)


def _bus_run(out: Path, cfg: Config, *extra: str) -> dict:
    config = out.parent / f"{out.name}.json"
    rundir.write_json(config, {"aggregation": cfg.aggregation, "links": cfg.to_dict()["links"],
                               "learning": cfg.to_dict()["learning"]})
    try:
        done = subprocess.run([sys.executable, "-m", "qrts_swarm", "run", "--engine", "bus", "--config", str(config),
                               "--agents", str(cfg.agents), "--episodes", str(cfg.episodes), "--iterations",
                               str(cfg.iterations), "--seed", str(cfg.seed), "--out", str(out), "--quiet", *extra],
                              capture_output=True, timeout=100)
        assert done.returncode == 0, done.stdout.decode()[-2000:] + done.stderr.decode()[-2000:]
    finally:
        kill_processes_with(str(out))
    return json.loads((out / "summary.json").read_text())


def _agents(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((out / "nodes").glob("agent-*.json"))]


SCHEDULES = {
    "coordinator, 30 % loss and churn": Config(aggregation="coordinator",
                                               links=LinkConfig(loss=0.3, churn_every=100)),
    "p2p, 30 % loss and churn": Config(aggregation="p2p", links=LinkConfig(loss=0.3, churn_every=100)),
    "relay, 30 % loss, 0.5 m range and a partition": Config(aggregation="relay", links=LinkConfig(
        loss=0.3, comm_range=0.5, partitions=({"from": 50, "until": 200, "groups": [[0], [1, 2]]},))),
    "coordinator, delay 2": Config(aggregation="coordinator", links=LinkConfig(delay=2)),
    # epsilon 0.8 (the text's arm): at the default 0.2 these 300 ticks learn what lossless ones do (measured)
    "relay, delay 1, staleness 2, 20 % loss": Config(aggregation="relay", links=LinkConfig(delay=1, staleness=2, loss=0.2),
                                                      learning=LearningConfig(epsilon=0.8)),
    # staleness 1: the rows ride the world's next tick (nodes/sharing.carries_rows)
    "coordinator, staleness 1, 30 % loss": Config(aggregation="coordinator", links=LinkConfig(staleness=1, loss=0.3)),
    "p2p, staleness 1, 0.5 m range": Config(aggregation="p2p", links=LinkConfig(staleness=1, comm_range=0.5)),
    # 16 agents: relay rows of 16 origins a message, members past MemberTables' first capacity of 8
    "relay, 16 agents, 30 % loss": Config(aggregation="relay", links=LinkConfig(loss=0.3)),
    "relay, 16 agents, staleness 1, 30 % loss": Config(aggregation="relay", links=LinkConfig(staleness=1, loss=0.3)),
}
# 16 agents: 16 processes on the cores, so fewer ticks; the other schedules run 3 agents
SIZES = {name: dict(agents=16, episodes=1, iterations=120) for name in SCHEDULES if "16 agents" in name}


@pytest.mark.parametrize("name", SCHEDULES)
def test_a_bus_run_under_a_fault_schedule_ends_with_its_in_process_twins_tables(tmp_path, name):
    cfg = SCHEDULES[name].replace(**SIZES.get(name, dict(agents=3, episodes=2, iterations=150)), seed=11)
    summary = _bus_run(tmp_path / "bus", cfg)
    reference = train(cfg)
    assert summary["q_local_sha256"] == [rundir.q_swarm_sha256(q) for q in reference.q_local]
    assert summary["q_swarm_sha256"] == rundir.q_swarm_sha256(reference.q_swarm)
    lossless = train(cfg.replace(links=LinkConfig()))
    assert not np.array_equal(lossless.q_local, reference.q_local)  # the schedule changed what was learned
    assert summary["deadline_misses"] == 0 and all(a["missed"] == 0 for a in _agents(tmp_path / "bus"))


@pytest.mark.parametrize("staleness", [0, 1])
def test_no_barrier_waits_for_a_row_the_link_model_dropped(tmp_path, staleness):
    """With a 30 s deadline, one wait on a dropped row would cost 30 s (staleness 0: a deadline miss) or be
    skipped after the grace (staleness 1: counted in `skipped`); neither happens, and the tables are exact."""
    cfg = Config(agents=3, episodes=1, iterations=300, seed=4, aggregation="p2p",
                 links=LinkConfig(loss=0.3, staleness=staleness))
    summary = _bus_run(tmp_path / "bus", cfg, "--deadline", "30")
    agents = _agents(tmp_path / "bus")
    assert [a["missed"] for a in agents] == [0, 0, 0] and [a["skipped"] for a in agents] == [0, 0, 0]
    assert summary["q_local_sha256"] == [rundir.q_swarm_sha256(q) for q in train(cfg).q_local]
    assert summary["wall_s"] < 30  # no deadline ran out


# ---- the relay's forwarded rows, on a real session: bounded like a peer's own -------------------------

@pytest.fixture
def relay_share():
    cfg = Config(agents=3, aggregation="relay")
    bus = Bus.open(SessionOptions(mode="peer"), "rrelay", "agent", "a0", q_bound=run_q_bound(cfg), token=False)
    membership = Membership(bus)
    q = np.zeros((1, N_STATES, 3))
    share = create_share(cfg, bus, membership, "a0", q, None, {})
    lockstep = Lockstep(Inbox(), membership, threading.Event(), 0.1)
    share.begin({"tick": 10, "agents": ["a0", "a1", "a2"]}, lockstep)
    yield cfg, bus, share, q
    bus.close()


def _rows(bound: float, **relay) -> dict:
    message = dict(tick=10, agent="a1", states=np.zeros(0, dtype=np.int64), values=np.zeros((0, 3)), **relay)
    return decode("q_rows", encode("q_rows", **message), key_id="a1", q_bound=bound)


def _relay(origins, states, values, ticks) -> dict:
    return dict(relay_origins=origins, relay_states=np.array(states), relay_values=np.array(values, dtype=float),
                relay_starts=np.zeros(len(ticks), dtype=np.int64), relay_ticks=np.array(ticks))


def test_relayed_rows_beyond_the_q_bound_are_refused_by_the_codec(relay_share):
    cfg, bus, share, _ = relay_share
    bound = run_q_bound(cfg)
    with pytest.raises(Rejected, match="out_of_range"):
        _rows(bound, **_relay(["a2"], [3], [[bound * 1.01, 0, 0]], [9]))


def test_forged_relayed_rows_are_counted_and_cannot_outlive_the_origins_next_row(relay_share):
    cfg, bus, share, q = relay_share
    bound = run_q_bound(cfg)
    share.apply(_rows(bound, **_relay(["a2"], [3], [[5.0, 0, 0]], [11])), True)  # newer than the message
    share.apply(_rows(bound, **_relay(["x9"], [3], [[5.0, 0, 0]], [9])), True)  # not a member
    partial = _rows(bound)
    partial["relay_origins"] = ["a2"]
    share.apply(partial, True)
    q[0, 3] = (1.0, 0, 0)
    share.send_own(10, np.array([3]))
    share.apply(_rows(bound, **_relay(["a0"], [3], [[5.0, 0, 0]], [9])), True)  # this agent's own rows
    share.swarm.refresh()
    rejected = bus.stats()["rejected"]
    assert rejected.get("future_tick") == 1 and rejected.get("unknown_sender") == 1 and rejected.get("missing_field") == 1
    assert share.swarm.table_of("a0")[3, 0] == 1.0 and share.view[3, 0] == 1.0
    share.apply(_rows(bound, **_relay(["a2"], [4], [[-bound, 0, 0]], [8])), True)  # a forged, in-bound row of a2
    share.swarm.refresh()
    assert share.view[4, 0] == -bound  # eq. 3 takes it: a member's id is not authenticated (docs/security.md)
    genuine = decode("q_rows", encode("q_rows", tick=10, agent="a2", states=np.array([4]), values=np.array([[0.5, 0, 0]])),
                     key_id="a2", q_bound=bound)
    share.apply(genuine, True)
    share.apply(_rows(bound, **_relay(["a2"], [4], [[-bound, 0, 0]], [8])), True)  # the forgery again: older now
    share.swarm.refresh()
    assert share.view[4, 0] == 0.5


def test_after_a_world_restart_rows_of_the_new_start_win_though_its_ticks_are_smaller(relay_share):
    """A restarted world replays tick numbers from its snapshot: a row of the new start at tick 5 is newer than one of
    the old start at tick 10, and a relayed copy of the old row, or the old row late, cannot replace it (before the
    world counted its starts, the old tick won and the new row was dropped: knowledge lost under chaos)."""
    cfg, bus, share, q = relay_share
    bound = run_q_bound(cfg)

    def rows(tick: int, start: int, value: float, **relay) -> dict:
        message = dict(tick=tick, start=start, agent="a1", states=np.array([3]), values=np.array([[value, 0, 0]]))
        return decode("q_rows", encode("q_rows", **message, **relay), key_id="a1", q_bound=bound)

    share.apply(rows(10, 0, 1.0), True)
    share.begin({"tick": 5, "start": 1, "agents": ["a0", "a1", "a2"]}, Lockstep(Inbox(), share.membership,
                                                                                  threading.Event(), 0.1))
    share.apply(rows(5, 1, 2.0), True)
    share.apply(rows(10, 0, 1.0), True)  # the old start's row, late
    stale = _relay(["a1"], [3], [[1.0, 0, 0]], [10])  # a2 forwards a1's row of the old start
    share.apply(decode("q_rows", encode("q_rows", tick=6, start=1, agent="a2", states=np.zeros(0, dtype=np.int64),
                                        values=np.zeros((0, 3)), **stale), key_id="a2", q_bound=bound), True)
    share.swarm.refresh()
    assert share.swarm.table_of("a1")[3, 0] == 2.0 and share.view[3, 0] == 2.0
    q[0, 7] = (0.5, 0, 0)
    share.send_own(6, np.array([7]))  # what it sends, and relays of others, carry the new start
    stamps, index = share.swarm.stamps, share.swarm.index
    assert stamps[index["a1"], 3] == row_stamp(1, 5) and stamps[index["a0"], 7] == row_stamp(1, 6)
    assert bus.stats()["rejected"] == {}


def _wait_matched(bus: Bus, key: str) -> None:
    """Until `bus` knows a subscriber of `key` (a put before that is lost)."""
    publisher, deadline = bus.publisher(key), time.monotonic() + 5
    while not publisher.matching_status.matching:
        assert time.monotonic() < deadline, f"nobody subscribed to {key}"
        time.sleep(0.01)


def test_rows_a_tick_cannot_carry_reach_the_agents_before_it_at_256_relay_agents():
    """256 relay agents: each q_rows sweeps a row of every origin, ~2.6 MB a tick against the 512 KiB a tick carries.
    The agent's barrier of tick 5 must still find every peer's rows of tick 4 (before: the rest rode later ticks)."""
    from qrts_swarm.nodes import world

    n, run = 256, "rcarry"
    cfg = Config(agents=n, aggregation="relay", links=LinkConfig(staleness=1), robot=RobotConfig(max_robots=n))
    bound, members = run_q_bound(cfg), [f"a{k}" for k in range(n)]
    endpoint = loopback_endpoint(free_port())
    sender = Bus.open(SessionOptions(listen=[endpoint]), run, "world", "world", q_bound=bound, token=False)
    receiver = Bus.open(SessionOptions(connect=[endpoint]), run, "agent", "a0", q_bound=bound, token=False)
    try:
        box, membership = Inbox(), Membership(receiver)
        subscribe_ticks_and_rows(cfg, receiver, box)  # what an agent process subscribes to
        share = create_share(cfg, receiver, membership, "a0", np.zeros((1, N_STATES, 3)), None, {})
        lockstep = Lockstep(box, membership, threading.Event(), 5.0, lag=share.lag)
        carrier = world._RowCarrier(cfg, sender)
        for key in (keys.tick(run), keys.carry(run)):
            _wait_matched(sender, key)

        def tick(t: int, **extra) -> dict:
            sender.put(keys.tick(run), "tick", tick=t, episode=0, training=True, agents=members,
                       distances=np.ones((n, 4)), inside=np.ones(n, bool), nearby=np.zeros(n, bool),
                       poses=np.zeros((3, n)), **extra)
            deadline = time.monotonic() + 10
            while (message := lockstep.next_tick(share.apply)) is None:
                assert time.monotonic() < deadline, f"tick {t} did not come"
            lockstep.hold(message.get("carried", []), share.apply)
            share.begin(message, lockstep)
            return message

        tick(4)
        rng = np.random.default_rng(8)
        own = rng.uniform(-bound, bound, (n, 3))  # agent k's own row of state 5 + k % 150 at tick 4
        swept = rng.uniform(-bound, bound, (n, 3))  # each origin's row of state 4 (tick 4's sweep), of tick 3, all relay
        carrier.payloads = [encode("q_rows", tick=4, agent=f"a{k}", states=np.array([5 + k % 150]), values=own[k:k + 1],
                                   relay_origins=members[1:], relay_states=np.full(n - 1, 4), relay_values=swept[1:],
                                   relay_starts=np.zeros(n - 1, dtype=np.int64), relay_ticks=np.full(n - 1, 3))
                             for k in range(1, n)]
        total = sum(map(len, carrier.payloads))
        carried = carrier.take()
        assert sum(map(len, carried)) <= world.CARRY_BUDGET < total and carrier.payloads == []
        message = tick(5, carried=carried)
        share.wait_rows(lockstep, 5, acted=False)  # the barrier of the rows of tick 4: nothing is waited for
        assert len(message["carried"]) == len(carried) < n - 1
        assert share.skipped == 0 and lockstep.missed == 0 and receiver.stats()["rejected"] == {}
        for k in range(1, n):
            table = share.swarm.table_of(f"a{k}")
            np.testing.assert_array_equal(table[[5 + k % 150, 4]], [own[k], swept[k]])
        assert sender.stats()["out"]["q_rows"]["messages"] == n - 1 - len(carried)  # the rest went on `carry`
    finally:
        receiver.close()
        sender.close()


def test_realtime_pipelined_coordinator_runs_carry_the_rows(tmp_path):
    # with --clock realtime the world's tick ends on the clock: what the coordinator sent by then rides it
    cfg = Config(agents=3, episodes=1, iterations=90, seed=2, aggregation="coordinator", links=LinkConfig(staleness=1),
                 clock="realtime")
    _bus_run(tmp_path / "bus", cfg, "--clock", "realtime")
    agents = _agents(tmp_path / "bus")
    assert all(a["ticks"] == 90 for a in agents)
    assert sum(a["skipped"] for a in agents) < 0.1 * 3 * 90  # without carried rows every tick would skip
