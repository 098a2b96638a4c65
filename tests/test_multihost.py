"""A swarm across three "hosts" (network namespaces joined by veth links, deploy/netns.sh): a router on each,
the world and the coordinator on h1, agent a0 on h2, agent a1 on h3, every node a client of its host's router.
The h1-h3 link goes down (a real partition) and up again:
- the world's side learns on: ticks keep coming with a0 while a1 is cut off;
- a1 is dropped from the lockstep within lease + deadline and rejoins after the link is back;
- a1's learning after the rejoin reaches the coordinator: its member table equals a1's final Q_i, and
  Q_sw is eq. 3 over the member tables.
Skipped (with the reason) where namespaces cannot be made: not root, no `ip`, no netns support."""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from qrts_swarm.core.config import Config
from qrts_swarm.core.qrts import swarm_aggregate
from qrts_swarm.engine import rundir

pytestmark = pytest.mark.timeout(150)
REPO = Path(__file__).resolve().parents[1]
NETNS = REPO / "deploy" / "netns.sh"
RUN = "multihost"
LEASE_MS = 1000
DEADLINE_S = 2.0
PORT = 7447


def namespaces_or_skip(prefix: str) -> None:
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command (apt-get install -y iproute2)")
    made = subprocess.run(["bash", str(NETNS), "up", prefix], capture_output=True, text=True, timeout=30)
    if made.returncode != 0:
        subprocess.run(["bash", str(NETNS), "down", prefix], capture_output=True, timeout=30)
        pytest.skip(f"cannot make network namespaces here: {made.stderr.strip()[:200]}")


class Hosts:
    """The processes the test starts in the namespaces, by name; killed by PID in `close`."""

    def __init__(self, prefix: str, logs: Path):
        self.prefix, self.logs = prefix, logs
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, host: str, name: str, *args: str) -> None:
        log = open(self.logs / f"{name}.log", "wb")
        self.procs[name] = subprocess.Popen(
            ["ip", "netns", "exec", f"{self.prefix}{host}", sys.executable, "-m", "qrts_swarm", *args],
            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=REPO)
        log.close()

    def log(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text(errors="replace")

    def stop(self, *names: str, timeout: float = 15.0) -> None:
        for name in names:
            if self.procs[name].poll() is None:
                self.procs[name].send_signal(signal.SIGTERM)
        for name in names:
            try:
                self.procs[name].wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.procs[name].kill()
                self.procs[name].wait(timeout=5)

    def close(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.kill()
        for proc in self.procs.values():
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass


def wait_for(predicate, timeout: float, what: str) -> float:
    """Seconds until predicate() held; fails after `timeout`."""
    start = time.monotonic()
    while not predicate():
        assert time.monotonic() - start < timeout, f"{what} did not happen within {timeout} s"
        time.sleep(0.05)
    return time.monotonic() - start


def test_partition_and_heal_across_three_hosts(tmp_path):
    prefix = f"q{random.randrange(10**4):04d}"
    namespaces_or_skip(prefix)
    out, logs = tmp_path / "run", tmp_path / "logs"
    out.mkdir(), logs.mkdir()
    cfg = Config(agents=2, iterations=200_000, episodes=1, aggregation="coordinator", seed=3)
    (out / "config.json").write_text(json.dumps(cfg.to_dict()))
    hosts = Hosts(prefix, logs)
    local = f"tcp/127.0.0.1:{PORT}"
    timing = ["--lease-ms", str(LEASE_MS)]
    node = ["--run", RUN, "--mode", "client", "--connect", local, "--out", str(out), "--deadline", str(DEADLINE_S), *timing]
    try:
        # The deploy/ router configs; the world host's LAN addresses are this topology's, given as options.
        hosts.start("h1", "router-h1", "router", "--zenoh-config", str(REPO / "deploy" / "router-world-host.json5"),
                    "--listen", local, "--listen", f"tcp/10.77.12.1:{PORT}", "--listen", f"tcp/10.77.13.1:{PORT}", *timing)
        for host, link in (("h2", "12"), ("h3", "13")):  # listens on 127.0.0.1:7447 as the file says
            hosts.start(host, f"router-{host}", "router", "--zenoh-config", str(REPO / "deploy" / "router-agent-host.json5"),
                        "--connect", f"tcp/10.77.{link}.1:{PORT}", *timing)
        for name in ("router-h1", "router-h2", "router-h3"):
            wait_for(lambda: "router listening" in hosts.log(name), 20, f"{name} up")
        hosts.start("h1", "coordinator", "coordinator", *node, "--config", str(out / "config.json"),
                    "--checkpoint-every", "0")
        hosts.start("h2", "a0", "agent", *node, "--id", "a0", "--checkpoint-every", "0")
        hosts.start("h3", "a1", "agent", *node, "--id", "a1", "--checkpoint-every", "0")
        hosts.start("h1", "world", "world", *node, "--config", str(out / "config.json"))
        wait_for(lambda: all((out / "agents" / f"{a}.npz").exists() for a in ("a0", "a1")), 30, "both agents started")
        time.sleep(3.0)  # learning across the three hosts

        subprocess.run(["bash", str(NETNS), "link", prefix, "13", "down"], check=True, timeout=10)
        dropped_s = wait_for(lambda: "a1 left at tick" in hosts.log("world"), 15, "a1 dropped by the world")
        time.sleep(2.0)  # the world's side goes on without a1
        subprocess.run(["bash", str(NETNS), "link", prefix, "13", "up"], check=True, timeout=10)
        rejoin_s = wait_for(lambda: "a1 joined at tick" in hosts.log("world").split("a1 left at tick", 1)[1], 30,
                            "a1 rejoining")
        time.sleep(3.0)  # a1 learns again and its rows reach the coordinator
        hosts.stop("world")
        hosts.stop("coordinator", "a0", "a1")
        hosts.stop("router-h2", "router-h3", "router-h1")
    finally:
        hosts.close()
        subprocess.run(["bash", str(NETNS), "down", prefix], capture_output=True, timeout=30)
    assert not any(name.startswith(prefix) for name in subprocess.run(
        ["ip", "netns", "list"], capture_output=True, text=True).stdout.split()), "namespaces left behind"

    world = json.loads((out / "world.json").read_text())
    with np.load(out / "world.npz") as data:
        present, rewards = data["present"], data["rewards"]
    robot = {agent: i for i, agent in enumerate(world["robot_ids"])}
    a1_records = [m for m in world["members"] if m["id"] == "a1"]
    assert len(a1_records) == 2, world["members"]
    left, rejoined = a1_records[0]["left_tick"], a1_records[1]["joined_tick"]
    partition_ticks = rejoined - left
    assert partition_ticks > 0 and present[left:rejoined, robot["a0"]].all(), "ticks kept coming with a0"
    assert not present[left:rejoined, robot["a1"]].any()
    assert dropped_s < (LEASE_MS / 1000 + DEADLINE_S) * 2, f"a1 dropped after {dropped_s:.1f} s"
    after = np.isfinite(rewards[rejoined:, robot["a1"]]).sum()
    assert after > 0, "a1 acted again after rejoining"

    q_sw, meta, member_tables = rundir.load_tables(out / "coordinator.npz")
    a1_final, a1_meta, _ = rundir.load_tables(out / "agents" / "a1.npz")
    assert a1_meta["tick"] > rejoined, "a1's final table is from after the rejoin"
    np.testing.assert_array_equal(member_tables[meta["members"].index("a1")], a1_final)
    np.testing.assert_array_equal(q_sw, swarm_aggregate(member_tables))
    print(json.dumps({"dropped_s": round(dropped_s, 2), "rejoin_s": round(rejoin_s, 2), "left_tick": left,
                      "rejoined_tick": rejoined, "partition_ticks": partition_ticks, "ticks": world["ticks"],
                      "a1_acts_after_rejoin": int(after), "deadline_misses": world["deadline_misses"]}))


def test_two_sites_on_two_hosts_learn_on_through_a_cut_and_rejoin(tmp_path):
    """Site 0 (its world, a0, a2) on h2, site 1 (its world, a1, a3) on h3, the coordinator on h1. The h1-h3 link goes
    down: site 0 keeps ticking and learning with the coordinator, site 1 ticks on alone; up again, the two worlds
    are in lockstep once more and site 1's learning reaches the coordinator."""
    prefix = f"q{random.randrange(10**4):04d}"
    namespaces_or_skip(prefix)
    out, logs = tmp_path / "run", tmp_path / "logs"
    out.mkdir(), logs.mkdir()
    cfg = Config(agents=4, sites=2, iterations=200_000, episodes=1, aggregation="coordinator", seed=3)
    (out / "config.json").write_text(json.dumps(cfg.to_dict()))
    hosts = Hosts(prefix, logs)
    local = f"tcp/127.0.0.1:{PORT}"
    timing = ["--lease-ms", str(LEASE_MS)]
    node = ["--run", RUN, "--mode", "client", "--connect", local, "--out", str(out), "--deadline", str(DEADLINE_S),
            "--config", str(out / "config.json"), *timing]
    try:
        hosts.start("h1", "router-h1", "router", "--zenoh-config", str(REPO / "deploy" / "router-world-host.json5"),
                    "--listen", local, "--listen", f"tcp/10.77.12.1:{PORT}", "--listen", f"tcp/10.77.13.1:{PORT}", *timing)
        for host, link in (("h2", "12"), ("h3", "13")):
            hosts.start(host, f"router-{host}", "router", "--zenoh-config", str(REPO / "deploy" / "router-agent-host.json5"),
                        "--connect", f"tcp/10.77.{link}.1:{PORT}", *timing)
        for name in ("router-h1", "router-h2", "router-h3"):
            wait_for(lambda: "router listening" in hosts.log(name), 20, f"{name} up")
        hosts.start("h1", "coordinator", "coordinator", *node, "--checkpoint-every", "0")
        for agent, host in (("a0", "h2"), ("a2", "h2"), ("a1", "h3"), ("a3", "h3")):
            hosts.start(host, agent, "agent", *node, "--id", agent, "--checkpoint-every", "0")
        hosts.start("h2", "world-0", "world", *node, "--site", "0")
        hosts.start("h3", "world-1", "world", *node, "--site", "1")
        wait_for(lambda: "in lockstep with world-1" in hosts.log("world-0"), 40, "the two sites in lockstep")
        time.sleep(3.0)  # learning across the hosts

        subprocess.run(["bash", str(NETNS), "link", prefix, "13", "down"], check=True, timeout=10)
        wait_for(lambda: "in lockstep with no other site" in hosts.log("world-0"), 15, "site 0 going on alone")
        wait_for(lambda: "in lockstep with no other site" in hosts.log("world-1"), 15, "site 1 going on alone")
        time.sleep(3.0)
        subprocess.run(["bash", str(NETNS), "link", prefix, "13", "up"], check=True, timeout=10)
        wait_for(lambda: hosts.log("world-0").count("in lockstep with world-1") >= 2, 40, "site 1 back in lockstep")
        time.sleep(2 * DEADLINE_S + 1.0)  # site 1 jumps to site 0's tick within a deadline; its rows reach the coordinator
        hosts.stop("world-0", "world-1")
        hosts.stop("coordinator", "a0", "a1", "a2", "a3")
        hosts.stop("router-h2", "router-h3", "router-h1")
    finally:
        hosts.close()
        subprocess.run(["bash", str(NETNS), "down", prefix], capture_output=True, timeout=30)

    def lockstep_ticks(world: str) -> list[tuple[int, str]]:  # (tick, with whom) at each change
        return [(int(line.split(" at tick ")[1].split()[0]), line.split(" in lockstep with ")[1].strip())
                for line in hosts.log(world).splitlines() if " in lockstep with " in line]

    changes = lockstep_ticks("world-0")
    cut, back = next(t for t, w in changes if w == "no other site"), [t for t, w in changes if w == "world-1"][-1]
    assert cut < back, changes
    with np.load(out / "site-0" / "world.npz") as data:  # site 0 never stopped: a0 and a2 on every tick
        present = data["present"]
    assert present[cut:back].all() and back - cut > 50, (cut, back)
    with np.load(out / "site-1" / "world.npz") as data:
        site1_rewards, site1_present = data["rewards"], data["present"]
    site1 = json.loads((out / "site-1" / "world.json").read_text())
    assert site1_present[max(back, 0):].any() and np.isfinite(site1_rewards[back:]).any(), "site 1 acted after the rejoin"
    assert site1["ticks"] >= back  # site 1 is at the swarm's tick again
    q_sw, meta, member_tables = rundir.load_tables(out / "coordinator.npz")
    for agent in ("a0", "a1"):  # each site's learning reached the coordinator, site 1's after the rejoin
        final, agent_meta, _ = rundir.load_tables(out / "agents" / f"{agent}.npz")
        np.testing.assert_array_equal(member_tables[meta["members"].index(agent)], final)
    assert rundir.load_tables(out / "agents" / "a1.npz")[1]["tick"] > back
    np.testing.assert_array_equal(q_sw, swarm_aggregate(member_tables))
    print(json.dumps({"cut_tick": cut, "back_tick": back, "site0_ticks": int(present.shape[0]),
                      "site1_ticks": site1["ticks"], "lockstep_changes": changes}))
