"""Swarms past the paper's 8 robots: every aggregation mode at 16 and 32 agents in process, the knowledge layers
(views, relay rows, the codec, the barrier) at 256 and more. The bus runs of 16 agents against their in-process
twins are in test_distributed.py and test_links_bus.py; one arena holds 50 robots at most, so larger swarms
are checked here a layer at a time.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from qrts_swarm.bus import Bus, Inbox, SessionOptions, keys
from qrts_swarm.bus.codec import MAX_PAYLOAD_BYTES, decode, encode
from qrts_swarm.bus.membership import Membership
from qrts_swarm.bus.session import free_port, loopback_endpoint
from qrts_swarm.core.config import Config, LinkConfig, RobotConfig
from qrts_swarm.core.qrts import swarm_aggregate
from qrts_swarm.core.state import N_ACTIONS, N_STATES
from qrts_swarm.engine.swarm_views import create_views
from qrts_swarm.engine.train import train
from qrts_swarm.nodes.lockstep import Lockstep
from qrts_swarm.nodes.run_config import run_q_bound
from qrts_swarm.nodes.sharing import create_share
from test_links_bus import _wait_matched  # tests/test_links_bus.py: until a put would reach a subscriber
from test_lockstep import Alive  # tests/test_lockstep.py: the one Membership method a barrier calls

pytestmark = pytest.mark.timeout(120)
MODES = ("coordinator", "p2p", "relay", "independent")


def swarm_config(n: int, **fields) -> Config:
    """A Config of n agents; past one arena's max_robots only the knowledge layers are run, never the world."""
    return Config(agents=n, robot=RobotConfig(max_robots=max(n, RobotConfig().max_robots)), **fields)


@pytest.mark.parametrize("agents", [16, 32])
@pytest.mark.parametrize("aggregation", MODES)
def test_in_process_swarms_of_16_and_32_run_to_the_end_in_every_mode(aggregation, agents):
    result = train(Config(agents=agents, episodes=2, iterations=100, aggregation=aggregation, seed=3))
    assert result.ticks == 200 and result.rewards.shape == (200, agents) and result.q_local.shape[0] == agents
    assert all(np.abs(q).max() > 0 for q in result.q_local)  # every agent learned
    # lossless, no delay: the coordinator's copy of every table is current, so Q_sw is eq. 3 over all of them
    np.testing.assert_array_equal(result.q_swarm, swarm_aggregate(result.q_local))


@pytest.mark.parametrize("aggregation", ["coordinator", "p2p", "relay"])
def test_every_view_of_256_agents_is_eq3_over_every_table(aggregation):
    """The in-process swarm views at 256 agents: lossless, in range, no lag, each agent decides on Q-RTS's Q_sw."""
    n, rng = 256, np.random.default_rng(5)
    q_local = np.zeros((n, N_STATES, N_ACTIONS))
    views = create_views(swarm_config(n, aggregation=aggregation), q_local)
    for tick in range(2):
        changed = rng.integers(0, N_STATES, n)
        q_local[np.arange(n), changed] = rng.normal(size=(n, N_ACTIONS))
        views.update(tick, changed, np.zeros((3, n)))
        expected = swarm_aggregate(q_local)
        assert all(np.array_equal(views.view[j], expected) for j in range(n)), tick
    assert np.count_nonzero(expected.any(axis=1)) > 100


@pytest.mark.parametrize("aggregation", ["p2p", "relay"])
def test_each_peer_view_stays_eq3_over_its_copies_while_rows_rise_and_fall(aggregation):
    """PeerViews keeps each receiver's max and min over origins instead of taking eq. 3 over every origin again:
    with rows that rise and fall (the extremes move inward), loss, a range, a delay and 3 sites, every view is
    eq. 3 over what its receiver holds, bit for bit, at every tick."""
    n, rng = 24, np.random.default_rng(11)
    cfg = swarm_config(n, aggregation=aggregation, sites=3, links=LinkConfig(loss=0.3, comm_range=0.6, delay=1))
    q_local = np.zeros((n, N_STATES, N_ACTIONS))
    views = create_views(cfg, q_local)
    for tick in range(300):
        changed = np.where(rng.random(n) < 0.8, rng.integers(0, 6, n), -1)  # 6 states: rows change again and again
        moved = changed >= 0
        q_local[moved.nonzero()[0], changed[moved]] = rng.normal(size=(moved.sum(), N_ACTIONS))
        views.update(tick, changed, rng.uniform(-1.0, 1.0, (3, n)))
        assert all(np.array_equal(views.view[j], swarm_aggregate(views.copies[j])) for j in range(n)), tick
        assert np.array_equal(views.n_high, (views.copies == views.high[:, None]).sum(axis=1)), tick
    held = views.copies[:, :, :6]
    assert not np.array_equal(held[0], held[1])  # loss and range made the receivers hold different copies


def test_a_relay_agent_holding_rows_of_300_members_sends_them_all(tmp_path):
    """A relay q_rows forwards every row accepted since the last one plus a sweep row per origin: 300 members with
    4 new rows each are 1,200 + 300 forwarded rows, past the 1,000 ids a list could hold (the agent raised)."""
    n, run = 301, "rscale"
    cfg = swarm_config(n, aggregation="relay")
    bound, members = run_q_bound(cfg), [f"a{k}" for k in range(n)]
    endpoint = loopback_endpoint(free_port())
    sender = Bus.open(SessionOptions(listen=[endpoint]), run, "agent", "a0", q_bound=bound, token=False)
    peer = Bus.open(SessionOptions(connect=[endpoint]), run, "agent", "a1", q_bound=bound, token=False)
    try:
        box = peer.inbox(keys.q_rows(run, "a0"), "q_rows")
        share = create_share(cfg, sender, Membership(sender), "a0", np.zeros((1, N_STATES, N_ACTIONS)), None, {})
        share.begin({"tick": 9, "agents": members}, Lockstep(Inbox(), Alive(*members), threading.Event(), 0.1))
        rows = np.arange(4) * 40 + 10 % N_STATES  # the state tick 10 sweeps among them: those go out twice
        values = np.random.default_rng(2).uniform(-bound, bound, (n, 4, N_ACTIONS))
        for k in range(1, n):
            share.apply(decode("q_rows", encode("q_rows", tick=8, agent=members[k], states=rows, values=values[k]),
                               key_id=members[k], q_bound=bound), True)
        _wait_matched(sender, keys.q_rows(run, "a0"))
        share.send_own(10, np.zeros(0, dtype=np.int64))
        got = box.get(timeout=5.0)
        assert got is not None and sender.stats()["rejected"] == {} and peer.stats()["rejected"] == {}
        message = got[1]
        forwarded = {(o, int(s)) for o, s in zip(message["relay_origins"], message["relay_states"])}
        assert len(message["relay_origins"]) == (n - 1) * 5 and len(forwarded) == (n - 1) * 4
        origin = np.array([members.index(o) for o in message["relay_origins"]])
        slot = np.searchsorted(rows, message["relay_states"])
        np.testing.assert_array_equal(message["relay_values"], values[origin, slot])
        assert (message["relay_ticks"] == 8).all() and (message["relay_starts"] == 0).all()
    finally:
        peer.close()
        sender.close()


def test_a_tick_and_the_coordinators_rows_of_a_thousand_and_more_agents_fit_the_codec():
    """Lists of agents were capped at 1,000 ids: the world's tick and the coordinator's qsw_rows of a larger swarm
    were refused (the world's own put raised); a tick of 4,096 robots is ~255 KiB, within one payload."""
    n = 4096
    agents = [f"a{k}" for k in range(n)]
    tick = dict(tick=7, episode=0, training=True, agents=agents, distances=np.full((n, 4), np.inf),
                inside=np.ones(n, bool), nearby=np.zeros(n, bool), poses=np.zeros((3, n)))
    payload = encode("tick", **tick)
    assert len(payload) < MAX_PAYLOAD_BYTES and decode("tick", payload)["agents"] == agents
    rows = dict(tick=7, states=np.arange(3), values=np.ones((3, N_ACTIONS)), members=agents)
    assert decode("qsw_rows", encode("qsw_rows", **rows), q_bound=1.0)["members"] == agents


def test_a_staleness_barrier_over_256_senders_ends_once_each_has_a_later_row():
    """With a grace the wait for rows of tick 5 ends once every awaited sender's row of tick 6 is in (its row of 5
    was lost), not at the grace's end."""
    senders = [f"a{k}" for k in range(256)]
    box, applied = Inbox(), []
    lockstep = Lockstep(box, Alive(*senders), threading.Event(), deadline_s=30.0)
    lockstep.current = 6
    for agent in senders:
        box("k", {"kind": "q_rows", "agent": agent, "tick": 6})
    started = time.monotonic()
    missing = lockstep.wait(5, set(senders), "agent", lambda m, on_time: applied.append(m) or True, slack=1,
                            grace_s=20.0)
    assert missing == set(senders) and time.monotonic() - started < 5.0
    assert applied == [] and len(lockstep.kept) == 256 and lockstep.missed == 1
