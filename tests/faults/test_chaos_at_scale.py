"""Chaos on every role at the size users run (16 agents): the world and the coordinator killed and restarted, the
router stopped, agents killed and stopped; the run reaches its last tick with nothing lost and says so truthfully.

Seeds are chosen so that the first round of the schedule (every role once, `kinds` kill and stop) kills the world
and the coordinator and stops the router; the test checks the report's events for that, so a change of the
schedule's draws shows here first (pick another seed: the first round is a pure function of it).
"""

from __future__ import annotations

import time

import pytest

from qrts_swarm.bus import keys
from qrts_swarm.ops.live.faults import longest_stall

pytestmark = pytest.mark.timeout(600)
AGENTS = 16


# iterations: what the run has left to tick after the chaos; relay's 16 agents tick ~9/s on 2 cores (each message
# forwards rows of every origin), a coordinator's ~50/s
@pytest.mark.parametrize("aggregation, roles, seed, wanted, iterations", [
    ("coordinator", ("agent", "world", "coordinator", "router"), 6,
     {("kill", "world"), ("kill", "coordinator"), ("stop", "router")}, 5000),
    ("relay", ("agent", "world", "router"), 3, {("kill", "world"), ("stop", "router")}, 1500),
])
def test_chaos_on_every_role_at_16_agents_loses_nothing_and_the_run_ends_complete(swarm_factory, aggregation, roles,
                                                                                   seed, wanted, iterations):
    swarm = swarm_factory("--agents", str(AGENTS), "--episodes", "1", "--iterations", str(iterations), "--seed", "9",
                          "--aggregation", aggregation)
    arrivals: list[tuple[float, int]] = []  # every tick this test sees, with its arrival time
    swarm.ops.bus.subscribe(keys.tick(swarm.ops.ref.run_id), "tick",
                            lambda _k, m: arrivals.append((time.time(), m["tick"])))
    swarm.wait_tick(300)
    report = swarm.ops.chaos(duration_s=25, seed=seed, kinds=("kill", "stop"), roles=roles)
    assert wanted <= {(e["kind"], e["role"]) for e in report["faults"] if e["applied"]}, report["faults"]
    assert report["verdict"] == {"ok": True, "problems": []}, report["verdict"]
    assert report["knowledge_lost_rows"] == 0 and report["published_updates"] > 0
    assert not report["stopped"]
    # the heals the chaos makes itself (a stop's end) are on time; a killed router is started again by the launcher
    # at once, and how soon it listens is the machine's load (2.0-2.7 s at 16 relay agents on 2 cores, 0.2 s idle):
    # reported in late_s, checked here only to have come back
    late = [report["faults"][i] for i in report["late_heals"]]
    assert all(e["kind"] == "kill" and e["role"] == "router" and e["late_s"] is not None for e in late), late
    # the report's longest stall is the tick stream's own: this test's timestamps, from the last tick before the
    # chaos's start (a fault at 0 s opens its gap there; the 1.5 s the chaos listens before has no longer one) to
    # the end of its observation
    start, end = report["started_at"], report["started_at"] + report["observed_s"]
    before = [a for a in arrivals if a[0] < start][-1:]
    ours = longest_stall(before + [a for a in arrivals if start <= a[0] <= end], until=end)
    assert abs(report["longest_stall_s"] - ours.seconds) < 0.25, (report["longest_stall_s"], ours)
    assert abs(report["longest_stall_at_s"] - (ours.began - start)) < 0.25
    summary = swarm.finish(timeout=300)
    assert summary["status"] == "completed" and summary["iterations"] == iterations and summary["failure"] is None
    assert summary["crashes"] == []  # every exit was ordered by the chaos: nothing crashed
    members = {m["id"] for m in summary["members"]}
    assert {f"a{i}" for i in range(AGENTS)} <= members
    assert all("joined_tick" in m for m in summary["members"])
