"""Sites on the bus: one world-server process per site, real processes on 127.0.0.1. Lockstep stays exact across
sites: each run ends with the tables and the per-site success of its in-process twin (core/sites.py), with loss,
range and partitions between sites; and a site's world killed mid-run comes back from its snapshot while the
other site ticks on."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from qrts_swarm.bus import keys
from qrts_swarm.core.config import Config, LinkConfig
from qrts_swarm.engine import rundir
from qrts_swarm.engine.run import summarize
from qrts_swarm.engine.train import train
from processes import kill_processes_with  # tests/processes.py
from test_distributed import LiveRun, cli  # tests/test_distributed.py

pytestmark = pytest.mark.timeout(240)


def bus_run(out: Path, cfg: Config, *extra: str) -> dict:
    config = out.parent / f"{out.name}.json"
    rundir.write_json(config, {key: value for key, value in cfg.to_dict().items() if key in ("aggregation", "links")})
    try:
        done = subprocess.run([sys.executable, "-m", "qrts_swarm", "run", "--engine", "bus", "--config", str(config),
                               "--agents", str(cfg.agents), "--sites", str(cfg.sites), "--episodes", str(cfg.episodes),
                               "--iterations", str(cfg.iterations), "--seed", str(cfg.seed), "--out", str(out),
                               "--quiet", *extra], capture_output=True, timeout=200)
        assert done.returncode == 0, done.stdout.decode()[-2000:] + done.stderr.decode()[-2000:]
    finally:
        kill_processes_with(str(out))
    return json.loads((out / "summary.json").read_text())


CUT = {"from": 60, "until": 160, "groups": [[0], [1, -1]]}  # site 0 alone (the coordinator with site 1)
RUNS = {
    # the coordinator is at no site: its links take `loss`, and a site partition can cut it off (-1)
    "coordinator, 2 sites, 30 % loss": Config(aggregation="coordinator", agents=4, sites=2, links=LinkConfig(loss=0.3)),
    "coordinator, 3 sites, site 0 cut off for 100 ticks": Config(
        aggregation="coordinator", agents=5, sites=3, links=LinkConfig(site_partitions=(CUT,))),
    "p2p, 3 sites, 0.5 m range, 50 % loss between sites 0 and 2": Config(
        aggregation="p2p", agents=6, sites=3, links=LinkConfig(comm_range=0.5,
                                                                site_loss=({"sites": [0, 2], "loss": 0.5},))),
    "relay, 2 sites, 30 % loss between them and a cut": Config(
        aggregation="relay", agents=4, sites=2, links=LinkConfig(site_loss=({"sites": [0, 1], "loss": 0.3},),
                                                                 site_partitions=(CUT,))),
    # staleness 1: the worlds' ticks carry the rows, each site's through the rosters
    "p2p, 2 sites, staleness 1, 30 % loss between them": Config(
        aggregation="p2p", agents=4, sites=2, links=LinkConfig(staleness=1, site_loss=({"sites": [0, 1], "loss": 0.3},))),
    "relay, 3 sites, staleness 1, 0.5 m range": Config(
        aggregation="relay", agents=6, sites=3, links=LinkConfig(staleness=1, comm_range=0.5, loss=0.2)),
    "coordinator, 2 sites, staleness 1, 30 % loss": Config(
        aggregation="coordinator", agents=4, sites=2, links=LinkConfig(staleness=1, loss=0.3)),
    "relay, 3 sites, 0.5 m range, delay 1": Config(
        aggregation="relay", agents=6, sites=3, links=LinkConfig(comm_range=0.5, delay=1, loss=0.1)),
    # a delay per pair of sites: one tick delivers rows sent at several ticks
    "coordinator in site 0's lab, site 1 two ticks away, 10 % loss": Config(
        aggregation="coordinator", agents=4, sites=2, links=LinkConfig(loss=0.1, site_delay=(
            {"sites": [-1, 1], "delay": 2},))),
    "p2p, 2 sites three ticks apart, 20 % loss between them": Config(
        aggregation="p2p", agents=4, sites=2, links=LinkConfig(site_delay=({"sites": [0, 1], "delay": 3},),
                                                               site_loss=({"sites": [0, 1], "loss": 0.2},))),
    "relay, 3 sites, site 2 two ticks from the others, 0.5 m range": Config(
        aggregation="relay", agents=6, sites=3, links=LinkConfig(comm_range=0.5, loss=0.1, site_delay=(
            {"sites": [0, 2], "delay": 2}, {"sites": [1, 2], "delay": 2}))),
    "p2p, 2 sites, staleness 1, three ticks between them": Config(
        aggregation="p2p", agents=4, sites=2, links=LinkConfig(staleness=1, site_delay=(
            {"sites": [0, 1], "delay": 3},))),
}


@pytest.mark.parametrize("name", RUNS)
def test_a_run_on_several_sites_ends_with_its_in_process_twins_tables_and_success(tmp_path, name):
    cfg = RUNS[name].replace(episodes=1, iterations=240, seed=5)
    summary = bus_run(tmp_path / "bus", cfg)
    reference = train(cfg)
    assert summary["q_local_sha256"] == [rundir.q_swarm_sha256(q) for q in reference.q_local]
    assert summary["q_swarm_sha256"] == rundir.q_swarm_sha256(reference.q_swarm)
    twin = summarize(reference, run_id="twin", engine="inprocess", members=[])
    assert summary["sites"] == twin["sites"] and len(summary["sites"]) == cfg.sites  # each arena moved as in process
    assert summary["success_rate"] == pytest.approx(twin["success_rate"])
    assert not np.array_equal(train(cfg.replace(links=LinkConfig())).q_local, reference.q_local)  # the links mattered
    assert summary["deadline_misses"] == 0 and summary["crashes"] == []
    worlds = sorted(p.name for p in (tmp_path / "bus" / "nodes").glob("world-*.json"))
    assert worlds == [f"world-world-{s}.json" for s in range(cfg.sites)]
    assert all(json.loads((tmp_path / "bus" / "nodes" / w).read_text())["rosters_missed"] == 0 for w in worlds)


def test_a_star_through_the_router_learns_what_the_mesh_learns(tmp_path):
    """--topology star (every node a client of the router, what `auto` picks above MESH_UP_TO processes: 32 agents on 4 sites)
    changes how messages travel, not what is learned: the tables of the in-process twin."""
    from qrts_swarm.bus.session import MESH_UP_TO
    from qrts_swarm.nodes.launcher import node_topology, run_processes

    cfg = Config(aggregation="p2p", agents=4, sites=2, episodes=1, iterations=200, seed=2,
                 links=LinkConfig(site_delay=({"sites": [0, 1], "delay": 1},)))
    summary = bus_run(tmp_path / "star", cfg, "--topology", "star")
    assert summary["q_local_sha256"] == [rundir.q_swarm_sha256(q) for q in train(cfg).q_local]
    assert summary["deadline_misses"] == 0 and summary["crashes"] == []
    big = Config(agents=32, sites=4)
    assert run_processes(big) > MESH_UP_TO >= run_processes(Config(agents=16, sites=2, aggregation="coordinator"))
    assert node_topology(big) == ["--mode", "client"] and node_topology(cfg)[:2] == ["--mode", "peer"]


def test_a_world_refuses_a_site_the_run_does_not_have_in_one_line(tmp_path):
    done = subprocess.run([sys.executable, "-m", "qrts_swarm", "world", "--run", "r", "--sites", "2", "--site", "2",
                           "--out", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and done.stderr.strip().splitlines()[-1].endswith(
        "--site 2: this run has 2 site(s), numbered 0 to 1")


@pytest.mark.timeout(300)
def test_a_sites_world_killed_mid_run_resumes_from_its_snapshot_while_the_other_site_ticks_on(tmp_path):
    """`ctl kill world-1` (a kill -9 the launcher does not restart by itself), 3 s down, `ctl spawn --role world
    --site 1`: site 0 ticks on meanwhile, never stalling past the deadline, and site 1 comes back from its own
    snapshot at the swarm's tick."""
    out = tmp_path / "run"
    live = LiveRun(out, "--agents", "4", "--sites", "2", "--aggregation", "p2p", "--episodes", "1",
                   "--iterations", "4000", "--deadline", "1")
    arrivals: list[tuple[float, int]] = []  # site 0's ticks as they come
    try:
        live.connect().subscribe(keys.tick(live.run_id, 0), "tick",
                                 lambda _key, message: arrivals.append((time.monotonic(), message["tick"])))
        snapshot = out / "site-1" / "world" / "snapshot.json"
        deadline = time.monotonic() + 120
        while not snapshot.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert snapshot.exists(), "site 1's world wrote no snapshot"
        subprocess.run(cli("ctl", "--run", str(out), "kill", "world-1"), check=True, capture_output=True, timeout=30)
        killed_at = time.monotonic()
        time.sleep(3.0)
        spawned = subprocess.run(cli("ctl", "--run", str(out), "spawn", "--role", "world", "--site", "1"),
                                 capture_output=True, text=True, timeout=30)
        assert spawned.returncode == 0 and spawned.stdout.startswith("spawned world world-1 "), spawned
        spawned_at = time.monotonic()
        summary = live.finish(timeout=240)
    finally:
        live.close()
    log = (out / "logs" / "world-1.log").read_text()
    resumed = int(re.search(r"resumed from its snapshot at tick (\d+)", log).group(1))
    joined = int(re.search(r"site 1 joins the other sites at tick (\d+)", log).group(1))
    assert 0 < resumed < joined  # from its own snapshot, then on at the swarm's tick: site 0 never waited
    assert summary["crashes"] == [] and summary["status"] != "failed"
    down = [tick for at, tick in arrivals if killed_at + 1.0 < at < spawned_at]
    assert len(down) > 30 and down == sorted(down)  # site 0 ticked on while site 1's world was down
    ticks = [tick for _, tick in arrivals]
    assert ticks == sorted(ticks) and ticks[-1] == 3999
    gaps = np.diff([at for at, _ in arrivals])
    assert gaps.max() < 1.0 + 2.0, gaps.max()  # no stall past the 1 s deadline (and a loaded machine's margin)
    record = json.loads((out / "site-1" / "world.json").read_text())
    assert record["ticks"] == 4000 and {m["id"] for m in record["members"]} == {"a1", "a3"}
    assert [s["agents"] for s in summary["sites"]] == [2, 2]
