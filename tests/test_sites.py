"""Sites (core/sites.py): robots dealt to several Robotarium arenas, a World each, knowledge shared by all.

In process only: the bus's world server per site is not built yet, and the bus says so in one line.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from qrts_swarm.core.config import Config, ConfigError, LinkConfig
from qrts_swarm.core.links import in_range
from qrts_swarm.core.qrts import swarm_aggregate
from qrts_swarm.core.sites import Sites, site_of
from qrts_swarm.core.streams import world_rng
from qrts_swarm.core.world import World
from qrts_swarm.engine.run import summarize
from qrts_swarm.engine.swarm_views import create_views
from qrts_swarm.engine.train import train

MODES = ("coordinator", "p2p", "relay", "independent")


def test_robots_are_dealt_in_turn_so_a_robots_site_does_not_depend_on_the_swarms_size():
    assert site_of(7, 3).tolist() == [0, 1, 2, 0, 1, 2, 0]
    assert (site_of(100, 8)[:64] == site_of(64, 8)).all()
    assert np.bincount(site_of(64, 8)).tolist() == [8] * 8


def test_one_site_is_the_world_itself_tick_for_tick():
    cfg, actions = Config(agents=6), np.random.default_rng(1).integers(0, 3, size=(40, 6))
    sites, world = Sites(cfg, 6, seed=3), World(cfg, 6, world_rng(3))
    a, b = sites.reset(), world.reset()
    for step in actions:
        assert all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("distances", "inside", "nearby", "poses"))
        a, b = sites.step(step), world.step(step)
    assert sites.violations == world.violations and sites.certificate == world.avoidance.stats


def test_each_site_moves_as_its_world_alone_whatever_the_other_sites_do():
    cfg = Config(agents=9, sites=3)
    sites = Sites(cfg, 9, seed=4)
    alone = World(cfg, 3, world_rng(4, 1))  # site 1 holds robots 1, 4, 7
    obs, own = sites.reset(), alone.reset()
    rng = np.random.default_rng(2)
    for _ in range(60):
        assert np.array_equal(obs.poses[:, [1, 4, 7]], own.poses)
        assert np.array_equal(obs.distances[[1, 4, 7]], own.distances)
        actions = rng.integers(0, 3, size=9)
        obs, own = sites.step(actions), alone.step(actions[[1, 4, 7]])


def test_robots_of_two_sites_on_the_same_spot_never_sense_avoid_or_collide():
    poses = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])  # both robots at the centre, facing +x
    apart = Sites(Config(agents=2, sites=2), 2, seed=0)
    together = Sites(Config(agents=2), 2, seed=0)
    a, b = apart.reset(poses), together.reset(poses)
    assert not a.nearby.any() and b.nearby.all()  # one arena: each is the other's neighbour
    for _ in range(30):
        a, b = apart.step(np.array([2, 2])), together.step(np.array([2, 2]))
    assert apart.violations.collision == 0 and together.violations.collision > 0
    assert np.array_equal(a.poses[:, 0], a.poses[:, 1])  # unimpeded: the same straight line in each arena


def test_comm_range_reaches_within_a_site_by_distance_and_always_between_sites():
    poses = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0] * 4])
    site = np.array([0, 0, 1, 1])
    reach = in_range(poses, 0.5, site)
    assert not reach[0, 1] and not reach[1, 0]  # 1 m apart in one arena
    assert reach[0, 2] and reach[1, 3] and reach[3, 0]  # other sites: over the network joining them
    assert (reach == in_range(poses, 0.5)).sum() == 12  # one frame: robots 0, 2, 3 (same spot) hear each other


def test_knowledge_crosses_sites_where_the_radio_would_not_reach():
    q = np.random.default_rng(0).normal(size=(2, 162, 3))
    poses = np.array([[-1.5, 1.5], [0.0, 0.0], [0.0, 0.0]])  # 3 m apart: out of a 0.1 m range
    changed = np.array([5, 7])
    for sites, heard in ((1, False), (2, True)):
        cfg = Config(agents=2, sites=sites, aggregation="p2p", links=LinkConfig(comm_range=0.1))
        views = create_views(cfg, q.copy())
        views.update(0, changed, poses)
        assert bool(views.ticks[0, 1, 7] == 0) is heard, sites  # agent 0 holds agent 1's row of tick 0


@pytest.mark.parametrize("aggregation", MODES)
def test_64_robots_on_8_sites_learn_in_every_mode_and_the_summary_has_each_site(aggregation):
    cfg = Config(agents=64, sites=8, episodes=2, iterations=100, aggregation=aggregation)
    result = train(cfg)
    assert result.ticks == 200 and np.isfinite(result.q_local).all()
    assert result.violations["collision"] == 0
    if aggregation == "coordinator":
        assert np.array_equal(result.q_swarm, swarm_aggregate(result.q_local))  # eq. 3 over all 8 arenas
    summary = summarize(result, run_id="t", engine="inprocess", members=[])
    per_site = summary["sites"]
    assert [s["site"] for s in per_site] == list(range(8)) and {s["agents"] for s in per_site} == {8}
    pooled = np.mean([s["success_rate"] for s in per_site])  # equal sites: the pooled SRP is their mean
    assert abs(pooled - summary["success_rate"]) < 1e-9


@pytest.mark.parametrize("aggregation", MODES)
def test_256_robots_on_32_sites_run_to_the_end_in_every_mode(aggregation):
    result = train(Config(agents=256, sites=32, episodes=1, iterations=20, aggregation=aggregation))
    assert result.ticks == 20 and result.q_local.shape[0] == 256 and np.isfinite(result.q_swarm).all()
    assert np.bincount(result.site).tolist() == [8] * 32


def test_each_site_can_have_its_own_track():
    cfg = Config(agents=4, sites=2, site_tracks=("ellipse", "rounded_rectangle"))
    sites = Sites(cfg.validate(), 4, seed=0)
    assert [w.track.name for w in sites.worlds] == ["ellipse", "rounded_rectangle"]


@pytest.mark.parametrize("fields, message", [
    ({"agents": 64}, "invalid agents: 64; accepted: an integer from 1 to 50: a robot at least and 50 at most per "
                     "site (--sites adds arenas)"),
    ({"agents": 2, "sites": 3}, "invalid agents: 2; accepted: an integer from 3 to 150"),
    ({"sites": 0}, "invalid sites: 0"),
    ({"sites": 2, "site_tracks": ("ellipse",)}, "invalid site_tracks"),
])
def test_a_swarm_that_does_not_fit_its_sites_is_one_line_naming_the_fix(fields, message):
    with pytest.raises(ConfigError, match="^" + message.replace("(", r"\(").replace(")", r"\)")):
        Config(**fields).validate()


@pytest.mark.parametrize("flags, message", [
    (["--clock", "realtime"], "--sites 2 with --clock realtime: the bus runs several sites in lockstep only for now; "
                              "use --clock lockstep, or --engine inprocess")])
def test_what_the_bus_cannot_run_on_several_sites_yet_is_one_line_and_starts_nothing(tmp_path, flags, message):
    done = subprocess.run([sys.executable, "-m", "qrts_swarm", "run", "--sites", "2", "--agents", "4", *flags,
                           "--out", str(tmp_path / "r")], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done
    assert done.stderr.strip().splitlines() == [f"qrts-swarm: error: {message}"]
    assert not (tmp_path / "r").exists()


def test_two_labs_over_a_lossy_link_lose_only_what_crosses_it():
    from qrts_swarm.core.links import COORDINATOR, LinkModel

    links = LinkModel(LinkConfig(site_loss=({"sites": [0, 1], "loss": 0.5},)), seed=0, sites=2)
    ticks = np.arange(4000)
    inside = [links.delivered(0, 2, "q_rows", ticks), links.delivered(3, 1, "q_rows", ticks)]  # sites 0-0, 1-1
    across = [links.delivered(0, 1, "q_rows", ticks), links.delivered(3, 2, "q_rows", ticks)]
    assert all(d.all() for d in inside) and not links.lossless
    assert all(0.45 < d.mean() < 0.55 for d in across)
    assert links.delivered(COORDINATOR, 1, "qsw_rows", ticks).all()  # the coordinator is in no site: `loss`, 0


def test_a_partition_between_sites_cuts_every_pair_of_their_robots_and_no_other():
    cfg = Config(agents=4, sites=2, aggregation="p2p",
                 links=LinkConfig(site_partitions=({"from": 0, "until": 10, "groups": [[0], [1]]},)))
    q = np.random.default_rng(0).normal(size=(4, 162, 3))
    views = create_views(cfg.validate(), q.copy())
    views.update(0, np.array([3, 4, 5, 6]), np.zeros((3, 4)))
    for receiver, origin, heard in ((0, 2, True), (0, 1, False), (0, 3, False), (1, 3, True), (3, 0, False)):
        assert bool(views.ticks[receiver, origin, 3 + origin] == 0) is heard, (receiver, origin)


def test_a_delay_between_two_labs_holds_back_only_what_crosses_it():
    """site_delay [0, 1] 3: a row of site 0 reaches site 1 three ticks on, and its own site at once; the coordinator
    (-1) may sit in a site's lab (delay 0 to it) and be far from the other's."""
    from qrts_swarm.core.links import COORDINATOR, LinkModel

    links = LinkModel(LinkConfig(site_delay=({"sites": [0, 1], "delay": 3}, {"sites": [-1, 1], "delay": 2})),
                      seed=0, sites=2)
    assert links.lag_from(np.arange(4)[:, None], np.arange(4)).tolist() == [[0, 3, 0, 3], [3, 0, 3, 0]] * 2
    assert links.delay_from(np.arange(4), COORDINATOR).tolist() == [0, 2, 0, 2] and links.lag == 3
    assert not links.uniform_lag and LinkModel(LinkConfig(delay=2), seed=0, sites=2).uniform_lag
    stale = LinkModel(LinkConfig(staleness=2, site_delay=({"sites": [0, 1], "delay": 3},)), seed=0, sites=2)
    assert stale.lag_from(0, np.arange(2)).tolist() == [2, 3]  # a link's lag: its delay, or K if longer

    cfg = Config(agents=4, sites=2, aggregation="p2p", links=LinkConfig(site_delay=({"sites": [0, 1], "delay": 3},)))
    q = np.random.default_rng(0).normal(size=(4, 162, 3))
    views = create_views(cfg.validate(), q.copy())
    views.update(0, np.array([3, 4, 5, 6]), np.zeros((3, 4)))  # agent i changes state 3 + i at tick 0
    assert views.ticks[2, 0, 3] == 0 and views.ticks[1, 0, 3] == -1  # site 0's a0 reached a2 (site 0), not a1
    for tick in (1, 2):
        views.update(tick, np.full(4, -1), np.zeros((3, 4)))
        assert views.ticks[1, 0, 3] == -1
    views.update(3, np.full(4, -1), np.zeros((3, 4)))
    assert views.ticks[1, 0, 3] == 0 and views.ticks[0, 3, 6] == 0  # three ticks on, both ways
    assert np.array_equal(views.view, [swarm_aggregate(held) for held in views.copies])  # eq. 3 kept exact


@pytest.mark.parametrize("links, message", [
    ({"site_loss": ({"sites": [0, 2], "loss": 0.1},)}, "invalid links.site_loss"),
    ({"site_loss": ({"sites": [0, 1], "loss": 1.0},)}, "invalid links.site_loss"),
    ({"site_delay": ({"sites": [0, 2], "delay": 1},)}, "invalid links.site_delay"),
    ({"site_delay": ({"sites": [0, 1], "delay": 17},)}, "invalid links.site_delay"),
    ({"site_delay": ({"sites": [-2, 1], "delay": 1},)}, "invalid links.site_delay"),
    ({"site_delay": ({"sites": [0, 1], "loss": 0.1},)}, "invalid links.site_delay"),
    ({"site_partitions": ({"from": 0, "until": 5, "groups": [[0], [2]]},)}, "invalid links.site_partitions"),
])
def test_links_between_sites_that_do_not_exist_are_one_line(links, message):
    with pytest.raises(ConfigError, match="^" + message):
        Config(agents=4, sites=2, aggregation="p2p", links=LinkConfig(**links)).validate()


def test_table_2_is_given_per_site_and_pooled():
    from qrts_swarm.ops.analysis.experiments import RunSpec, execute

    spec = RunSpec("sites", agents=6, step_delay=0, episodes=1, iterations=150, evaluation_episodes=2,
                   changes={"sites": 3})
    evaluation = execute(spec)["evaluation"]
    by_site = evaluation["srp_mean_by_site"]
    assert len(by_site) == 3 and all(0 <= srp <= 100 for srp in by_site)
    assert np.mean(by_site) == pytest.approx(evaluation["srp_mean"], abs=0.01)  # equal sites: pooled = their mean
    assert "srp_mean_by_site" not in execute(RunSpec("one", agents=2, step_delay=0, episodes=1, iterations=150,
                                                     evaluation_episodes=1))["evaluation"]
