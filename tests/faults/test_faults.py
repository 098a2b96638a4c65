"""The fault-injection suite: real processes, a real Zenoh bus on 127.0.0.1, faults through the ops API.

Each test states a measured claim; `pytest -s tests/faults` prints the figures (FIGURE lines) that
docs/operations.md quotes.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from qrts_swarm.bus import keys
from qrts_swarm.core.qrts import swarm_aggregate
from qrts_swarm.engine import rundir

from .conftest import figure, wait_until

pytestmark = pytest.mark.timeout(100)


def shadow_of(swarm, agent: str) -> np.ndarray:
    """Every row `agent` publishes, as it publishes it (subscribed from the start of the test)."""
    table = np.zeros((162, 3))

    def on_rows(_key, message):
        table[message["states"]] = message["values"]

    swarm.ops.bus.subscribe(keys.q_rows(swarm.ops.ref.run_id, agent), "q_rows", on_rows)
    return table


def test_kill_9_of_an_agent_others_learn_on_its_rows_stay_and_it_is_gone_within_1_s(swarm_factory):
    # long enough to outlast the checks below on a fast machine (at 700 ticks/s 2000 ticks ended before them)
    swarm = swarm_factory("--agents", "3", "--episodes", "1", "--iterations", "8000", "--seed", "3")
    published_by_a1 = shadow_of(swarm, "a1")
    swarm.wait_tick(300)
    killed_at = time.monotonic()
    swarm.ops.kill("a1")
    assert swarm.membership.wait_gone("agent", "a1", timeout=1.0)
    gone_after = time.monotonic() - killed_at
    figure("agent_kill_gone_from_membership", gone_after)
    rows_then = swarm.member("a0").get("rows_filled", 0)
    tick_then = swarm.tick()
    swarm.wait_tick(tick_then + 300)  # the others keep ticking ...
    wait_until(lambda: swarm.member("a0").get("rows_filled", 0) > rows_then, 20, "a0 filling new rows")  # ... and learning
    assert not swarm.member("a1")["alive"]
    summary = swarm.finish()
    assert summary["completed"] and summary["iterations"] == 8000
    _, meta, member_tables = rundir.load_tables(swarm.out / "coordinator.npz")
    held = member_tables[meta["members"].index("a1")]
    assert np.abs(published_by_a1).max() > 0
    np.testing.assert_array_equal(held, published_by_a1)  # every row a1 published is still held: none lost
    q_sw, _, _ = rundir.load_tables(swarm.out / "coordinator.npz")
    np.testing.assert_array_equal(q_sw, swarm_aggregate(member_tables))


def test_an_agent_killed_and_spawned_again_with_its_id_resumes_from_its_checkpoint(swarm_factory):
    swarm = swarm_factory("--agents", "2", "--episodes", "1", "--iterations", "3000", "--seed", "4")
    swarm.wait_tick(1100)  # past the first periodic checkpoint (every 1000 ticks)
    swarm.ops.kill("a1")
    assert swarm.membership.wait_gone("agent", "a1", timeout=1.0)
    q_saved, meta_saved, _ = rundir.load_tables(swarm.out / "agents" / "a1.npz")
    assert meta_saved["source"] == "periodic" and meta_saved["tick"] >= 1000 and np.abs(q_saved).max() > 0
    spawned_at = time.monotonic()
    swarm.ops.spawn("a1")

    def resumed():
        try:
            q, meta, _ = rundir.load_tables(swarm.out / "agents" / "a1.npz")
        except rundir.CheckpointError:
            return None
        return (q, meta) if meta["source"] == "checkpoint" else None

    q_resumed, meta_resumed = wait_until(resumed, 30, "a1's resumed checkpoint")
    figure("agent_restart_to_resumed_checkpoint", time.monotonic() - spawned_at)
    assert meta_resumed["tick"] == meta_saved["tick"]
    # it resumed from the checkpoint and took back the rows it published after it (they lived on in
    # the coordinator): every row it had then is there, or a newer one it published
    assert np.count_nonzero(q_resumed) >= np.count_nonzero(q_saved)
    assert swarm.membership.wait_for("agent", 2, timeout=10)
    summary = swarm.finish()
    assert summary["q_swarm_matches_members"], "Q_sw is eq. 3 over the members' final tables"
    records = [m for m in summary["members"] if m["id"] == "a1"]
    assert len(records) == 2 and records[0]["left"] == "token gone"
    assert [f["op"] for f in summary["faults"]] == ["kill", "spawn"]


def test_sigstop_is_noticed_within_2_s_lockstep_goes_on_and_sigcont_rejoins(swarm_factory):
    swarm = swarm_factory("--agents", "3", "--episodes", "1", "--iterations", "4000", "--seed", "5")
    swarm.wait_tick(300)
    stopped_at = time.monotonic()
    swarm.ops.stop("a2")
    assert swarm.membership.wait_gone("agent", "a2", timeout=2.0)
    figure("sigstop_noticed_as_hung", time.monotonic() - stopped_at)
    tick_hung = swarm.tick()
    swarm.wait_tick(tick_hung + 200, timeout=20)  # lockstep goes on without it
    continued_at = time.monotonic()
    swarm.ops.cont("a2")
    wait_until(lambda: "a2" in swarm.membership.ids("agent"), 15, "a2's token back after SIGCONT")
    figure("sigcont_token_back", time.monotonic() - continued_at)
    tick_cont = swarm.tick()
    wait_until(lambda: swarm.member("a2").get("tick", 0) > tick_cont, 20, "a2 acting on live ticks again")
    summary = swarm.finish()
    records = [m for m in summary["members"] if m["id"] == "a2"]
    assert len(records) == 2 and records[1]["joined_tick"] > records[0]["left_tick"] >= 300


def test_coordinator_killed_agents_keep_acting_and_restarted_it_rebuilds_q_sw_by_eq_3(swarm_factory):
    swarm = swarm_factory("--agents", "3", "--episodes", "1", "--iterations", "2500", "--seed", "6")
    swarm.wait_tick(400)
    rows_before = swarm.member("coordinator")["rows_filled"]
    swarm.ops.kill("coordinator")
    assert swarm.membership.wait_gone("coordinator", "coordinator", timeout=1.0)
    tick_dead = swarm.tick()
    swarm.wait_tick(tick_dead + 100, timeout=20)  # the agents act with their last Q_sw view meanwhile
    respawned_at = time.monotonic()
    swarm.ops.spawn(role="coordinator")
    wait_until(lambda: swarm.member("coordinator")["alive"] and swarm.member("coordinator").get("tick", 0) > tick_dead,
               30, "the restarted coordinator at work")
    figure("coordinator_restart_to_first_qsw", time.monotonic() - respawned_at)
    assert swarm.member("coordinator")["rows_filled"] >= rows_before  # rebuilt, not restarted from zeros
    summary = swarm.finish()
    assert summary["completed"]
    assert summary["q_swarm_matches_members"]  # Q_sw == eq. 3 over every member's final table (hash compared)
    assert "rebuilt Q_sw from" in swarm.log("coordinator") and "'query': ['a0', 'a1', 'a2']" in swarm.log("coordinator")


def test_world_killed_and_restarted_resumes_from_its_last_snapshot_tick(swarm_factory):
    swarm = swarm_factory("--agents", "2", "--episodes", "1", "--iterations", "2000", "--seed", "7")
    swarm.wait_tick(1100)  # past the snapshot at tick 1000 (every 500)
    swarm.ops.kill("world")
    assert swarm.membership.wait_gone("world", "world", timeout=1.0)
    respawned_at = time.monotonic()
    swarm.ops.spawn(role="world")
    wait_until(lambda: "resumed from its snapshot" in swarm.log("world"), 30, "the world's resume")
    line = next(l for l in swarm.log("world").splitlines() if "resumed from its snapshot" in l)
    resumed_tick = int(line.split("at tick ")[1].split()[0])
    swarm.wait_tick(resumed_tick + 50, timeout=30)
    figure("world_restart_to_ticking", time.monotonic() - respawned_at)
    assert resumed_tick % 500 == 0 and resumed_tick >= 1000
    summary = swarm.finish()
    assert summary["completed"] and summary["iterations"] == 2000
    assert np.isfinite(np.load(swarm.out / "rewards.npz")["rewards"][:resumed_tick]).all()  # the record up to it kept


def agreement_after(swarm, since: float, tick_after: int, timeout: float) -> float:
    """Seconds from `since` until every live agent's view digest agrees at a digest tick >= tick_after."""
    def agreed():
        swarm.monitor.poll(timeout=0.1)
        view = swarm.monitor.view()
        s = view["swarm"]
        return s["agreement"] == 1.0 and s["agreement_tick"] >= tick_after and time.monotonic()

    return wait_until(agreed, timeout, "the agents' swarm tables to agree") - since


@pytest.mark.parametrize("staleness", ["0", "1"])
def test_p2p_with_30_percent_of_rows_dropped_completes_and_tables_agree_after_healing(swarm_factory, staleness):
    """Losses the link model does not know (a real network): exact lockstep waits out the deadline for each,
    --staleness 1 decides without the missing rows and re-fetches them."""
    swarm = swarm_factory("--agents", "3", "--episodes", "1", "--iterations", "1500", "--aggregation", "p2p",
                          "--seed", "8", "--deadline", "0.1", "--staleness", staleness)
    swarm.wait_tick(200)
    swarm.ops.link(src="*", dst="*", rate=0.3, channel="q")  # every node drops 30 % of the Q-row messages
    tick_faulted, faulted_at = swarm.tick(), time.monotonic()
    tick_later = swarm.wait_tick(tick_faulted + 150, timeout=40)
    figure(f"p2p_loss30_staleness{staleness}_ticks_per_s", (tick_later - tick_faulted) / (time.monotonic() - faulted_at),
           "ticks/s")
    # the rows' receivers drop them: the agents (staleness 0), or the world that carries them (staleness 1)
    dropped = sum(m.get("dropped_in", 0) for m in swarm.view()["members"] if m["role"] in ("agent", "world"))
    assert dropped > 0
    healed_at = time.monotonic()
    swarm.ops.heal()
    if staleness == "0":  # with staleness an agent's own rows lead its peers' by a tick: views agree only by chance
        converged = agreement_after(swarm, healed_at, swarm.tick(), timeout=30)
        figure("p2p_loss30_agreement_after_heal", converged)
    else:
        agents = [m for m in swarm.view()["members"] if m["role"] == "agent"]
        assert all(m.get("resyncs", 0) > 0 for m in agents)  # what stayed missing was fetched again
    summary = swarm.finish()
    assert summary["completed"] and summary["iterations"] == 1500
    assert [f["op"] for f in summary["faults"]] == ["link", "heal"]


def test_partition_in_two_groups_then_heal_merges_the_tables(swarm_factory):
    swarm = swarm_factory("--agents", "4", "--episodes", "1", "--iterations", "1500", "--aggregation", "p2p",
                          "--seed", "9", "--deadline", "0.1")
    swarm.wait_tick(200)
    replies = swarm.ops.partition([["a0", "a1"], ["a2", "a3"]])
    assert {r["node"] for r in replies if r["applied"]} == {"a0", "a1", "a2", "a3"}
    tick_split = swarm.tick()
    wait_until(lambda: (s := swarm.view()["swarm"])["agreement"] is not None and s["agreement"] <= 0.5
               and s["agreement_tick"] > tick_split, 30, "the two sides' tables to differ")
    healed_at = time.monotonic()
    swarm.ops.heal()
    converged = agreement_after(swarm, healed_at, swarm.tick(), timeout=30)
    figure("partition_merge_after_heal", converged)
    summary = swarm.finish()
    assert summary["completed"]


def test_chaos_report_and_the_cli_see_every_node_including_one_started_by_hand(swarm_factory):
    import json
    import subprocess
    import sys

    swarm = swarm_factory("--agents", "3", "--episodes", "1", "--iterations", "6000", "--seed", "10")
    run_json = json.loads((swarm.out / "run.json").read_text())
    by_hand = subprocess.Popen([sys.executable, "-m", "qrts_swarm", "agent", "--run", run_json["run_id"], "--id", "a9",
                                "--connect", run_json["endpoint"], "--out", str(swarm.out)],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_until(lambda: "a9" in swarm.membership.ids("agent"), 20, "the hand-started agent's token")
        cli = [sys.executable, "-m", "qrts_swarm"]
        listed = wait_until(lambda: [m for m in json.loads(subprocess.run(
            cli + ["ctl", "--run", str(swarm.out), "list", "--json"], capture_output=True, timeout=30).stdout)
            if m["id"] == "a9" and m["pid"]], 20, "a9 listed with its pid")
        assert listed[0]["pid"] == by_hand.pid and listed[0]["started_by"] == "external" and listed[0]["alive"]
        once = json.loads(subprocess.run(cli + ["monitor", "--run", str(swarm.out), "--once", "--json"],
                                         capture_output=True, timeout=30).stdout)
        assert {"time", "run_id", "tick", "members"} <= set(once) and once["run_id"] == run_json["run_id"]
        assert {"a0", "a1", "a2", "a9", "world", "coordinator"} <= {m["id"] for m in once["members"]}
        assert all({"id", "role", "pid", "host", "alive", "last_seen_s"} <= set(m) for m in once["members"])
        bad = subprocess.run(cli + ["fault", "--run", str(swarm.out), "partition", "a0,a1"], capture_output=True, timeout=30)
        assert bad.returncode == 2 and bad.stderr.decode().count("\n") == 1
        report = swarm.ops.chaos(duration_s=8, seed=2, kinds=("drop", "delay", "partition", "stop", "kill"),
                                 roles=("agent",))
        assert report["faults_applied"] >= 2
        assert report["knowledge_lost_rows"] == 0 and report["published_updates"] > 0
        assert report["longest_stall_s"] > 0
        figure("chaos_longest_stall", report["longest_stall_s"])
        if report["recovery_s_median"] is not None:
            figure("chaos_recovery_median", report["recovery_s_median"])
        swarm.ops.kill("a9")  # an external agent on this host is signalled by the pid from its metrics
        assert swarm.membership.wait_gone("agent", "a9", timeout=2.0)
        assert by_hand.wait(timeout=5) == -9
    finally:
        if by_hand.poll() is None:
            by_hand.kill()
    summary = swarm.finish()
    recorded = [f["op"] for f in summary["faults"]]
    assert recorded.count("heal") >= report["faults_applied"] - sum(e["kind"] in ("stop", "kill") for e in report["faults"])
    assert recorded[-1] == "kill"


@pytest.mark.parametrize("aggregation, roles", [("coordinator", ("agent", "world", "coordinator", "router")),
                                                ("relay", ("agent", "world", "router"))])
def test_chaos_on_every_role_loses_no_update(swarm_factory, aggregation, roles):
    """Kills, stops and partitions of the world, the coordinator and the router as well as the agents; then
    the set of (agent, state, action, tick) updates that did not reach the swarm table is empty."""
    swarm = swarm_factory("--agents", "3", "--episodes", "1", "--iterations", "20000", "--seed", "12",
                          "--aggregation", aggregation)
    swarm.wait_tick(200)
    report = swarm.ops.chaos(duration_s=20, seed=3, roles=roles)
    assert set(report["roles_hit"]) == set(roles)
    assert report["published_updates"] > 0 and report["knowledge_checked_against"] == (
        "coordinator" if aggregation == "coordinator" else "views")
    assert report["knowledge_lost_rows"] == 0, (report["knowledge_lost"], report["faults"])
    figure(f"chaos_every_role_{aggregation}_longest_stall", report["longest_stall_s"])


def test_the_knowledge_check_finds_an_update_the_swarm_table_lacks():
    from qrts_swarm.ops.live.faults import PublishedRows

    rows = PublishedRows()
    rows.start_table("a0", 10, np.zeros((162, 3)))
    rows.take("q/a0", {"agent": "a0", "tick": 12, "states": np.array([5]), "values": np.array([[1.0, 2.0, 3.0]])})
    table = rows.tables["a0"].copy()
    assert rows.missing_from_members({"a0": table}, {"a0": table}) == set()
    stale = table.copy()
    stale[5, 1] = 0.0
    assert rows.missing_from_members({"a0": stale}, {"a0": table}) == {("a0", 5, 1, 12)}
    other = np.zeros((162, 3))
    assert rows.missing_from_views([np.maximum(table, other)], {"a0": table, "a1": other}) == set()
    assert rows.missing_from_views([stale], {"a0": table, "a1": other}) == {("a0", 5, 1, 12)}
