"""The link model (core/links.py) and the in-process views that obey it (engine/swarm_views.py)."""

from __future__ import annotations

import numpy as np
import pytest

from qrts_swarm.core.config import Config, ConfigError, LearningConfig, LinkConfig
from qrts_swarm.core.links import COORDINATOR, LinkModel, link_uniform
from qrts_swarm.core.state import N_STATES
from qrts_swarm.engine.swarm_views import create_views
from qrts_swarm.engine.train import train

LINE = np.array([[0.0, 0.4, 0.8], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])  # 0 - 1 - 2, 0.4 m apart


def test_drop_decisions_are_a_pure_function_of_their_five_inputs():
    ticks = np.arange(20_000)
    a = link_uniform(7, 1, 2, 1, ticks)
    assert np.array_equal(a, link_uniform(7, 1, 2, 1, ticks))  # no hidden stream
    for other in (link_uniform(8, 1, 2, 1, ticks), link_uniform(7, 2, 1, 1, ticks), link_uniform(7, 1, 3, 1, ticks),
                  link_uniform(7, 1, 2, 2, ticks), link_uniform(7, 1, 2, 1, ticks + 1)):
        assert not np.array_equal(a, other)
    assert abs((a < 0.3).mean() - 0.3) < 0.01  # the loss rate is the asked one
    scalar = [link_uniform(7, 1, 2, 1, t)[0] for t in (0, 5, 19_999)]  # one message at a time, as a bus node asks
    assert scalar == [a[0], a[5], a[19_999]]


def test_partitions_cut_links_between_groups_only_in_their_window():
    links = LinkModel(LinkConfig(partitions=({"from": 10, "until": 20, "groups": [[COORDINATOR, 0], [1, 2]]},)), 0)
    assert links.delivered(0, COORDINATOR, "q_rows", 15)[0] and links.delivered(1, 2, "q_rows", 15)[0]
    assert not links.delivered(1, COORDINATOR, "q_rows", 15)[0] and not links.delivered(0, 2, "qsw_rows", 10)[0]
    assert links.delivered(1, COORDINATOR, "q_rows", 9)[0] and links.delivered(1, COORDINATOR, "q_rows", 20)[0]
    assert not links.delivered(3, 0, "q_rows", 12)[0]  # in no group: alone


def test_churn_replaces_a_quarter_in_turn():
    links = LinkModel(LinkConfig(churn_every=100), 0)
    assert links.replaced(0, 8).size == 0 and links.replaced(150, 8).size == 0
    assert links.replaced(100, 8).tolist() == [0, 1] and links.replaced(200, 8).tolist() == [2, 3]
    assert links.replaced(500, 8).tolist() == [0, 1]


def _views(mode: str, **links):
    cfg = Config(agents=3, aggregation=mode, links=LinkConfig(**links))
    q = np.zeros((3, N_STATES, 3))
    return q, create_views(cfg, q)


def test_relay_carries_rows_across_peers_out_of_each_others_range():
    for mode, reaches_far_end in (("p2p", False), ("relay", True)):
        q, views = _views(mode, comm_range=0.5)
        q[0, 5] = (0.0, 2.0, 0.0)
        views.update(0, np.array([5, -1, -1]), LINE)
        assert views.view[:, 5, 1].tolist() == [2.0, 2.0, 0.0]  # agent 1 is in range, agent 2 is not
        views.update(1, np.array([-1, -1, -1]), LINE)
        assert views.view[2, 5, 1] == (2.0 if reaches_far_end else 0.0)


def test_relay_never_lets_an_older_row_overwrite_a_newer_one():
    q, views = _views("relay")  # unlimited range: everyone hears the origin directly, then its relays
    q[0, 5] = (0.0, 2.0, 0.0)
    views.update(0, np.array([5, -1, -1]), LINE)
    q[0, 5] = (0.0, 1.0, 0.0)  # the origin lowers the value; agents 1 and 2 relay the old one at this tick
    views.update(1, np.array([5, -1, -1]), LINE)
    views.update(2, np.array([-1, -1, -1]), LINE)
    assert views.view[:, 5, 1].tolist() == [1.0, 1.0, 1.0]


def test_known_drops_leave_exactly_the_dropped_receivers_behind():
    q, views = _views("coordinator", loss=0.5)
    links = LinkModel(LinkConfig(loss=0.5), 0)
    for tick in range(40):
        q[tick % 3, tick] = tick + 1.0
        changed = np.full(3, -1)
        changed[tick % 3] = tick
        views.update(tick, changed, LINE)
        reached = links.delivered(tick % 3, COORDINATOR, "q_rows", tick)[0]
        heard = links.delivered(COORDINATOR, np.arange(3), "qsw_rows", tick) & reached
        assert (views.view[:, tick, 0] == tick + 1.0).tolist() == heard.tolist()


def test_staleness_decides_on_the_rows_of_k_ticks_ago():
    q, views = _views("p2p", staleness=2)
    q[0, 5, 0] = 1.0
    views.update(0, np.array([5, -1, -1]), LINE)
    views.update(1, np.array([-1, -1, -1]), LINE)
    assert views.view[1, 5, 0] == 0.0 and views.view[0, 5, 0] == 1.0  # own rows at once
    views.update(2, np.array([-1, -1, -1]), LINE)
    assert views.view[1, 5, 0] == 1.0


def test_a_perfect_network_gives_the_papers_q_rts_in_every_sharing_mode():
    base = Config(agents=5, episodes=1, iterations=1500, seed=2, learning=LearningConfig(epsilon=0.2))
    tables = [train(base.replace(aggregation=mode)).q_local for mode in ("coordinator", "p2p", "relay")]
    assert np.array_equal(tables[0], tables[1]) and np.array_equal(tables[0], tables[2])
    lossy = train(base.replace(aggregation="p2p", links=LinkConfig(loss=0.3))).q_local
    assert not np.array_equal(tables[0], lossy)
    assert np.array_equal(lossy, train(base.replace(aggregation="p2p", links=LinkConfig(loss=0.3))).q_local)


def test_churn_starts_new_learners_from_empty_tables():
    cfg = Config(agents=4, episodes=1, iterations=400, seed=1, links=LinkConfig(churn_every=399),
                 learning=LearningConfig(epsilon=0.2))
    steady = train(cfg.replace(links=LinkConfig())).q_local
    churned = train(cfg).q_local  # the 400th tick (399) replaces agent 0 before it learns
    assert np.count_nonzero(steady[0]) > 0 and np.count_nonzero(churned[0]) == 0
    assert np.array_equal(steady[1:], churned[1:])  # the others learned that tick on the same views


@pytest.mark.parametrize("links, message", [
    ({"loss": 1.0}, "links.loss"), ({"comm_range": 0.5}, "links.comm_range"), ({"staleness": 99}, "links.staleness"),
    ({"partitions": [{"from": 0, "groups": [[0]]}]}, "links.partitions"), ({"churn_fraction": 0}, "links.churn_fraction")])
def test_bad_links_name_the_field(links, message):
    with pytest.raises(ConfigError, match=message):
        Config.from_dict({"links": links}).validate()


def test_a_config_of_before_links_still_loads():
    assert Config.from_dict({"aggregation": "p2p", "comm_range": 0.5}).links.comm_range == 0.5
