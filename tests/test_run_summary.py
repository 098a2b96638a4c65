"""summary.json covers the whole run whatever restarted: ticks, episodes, members with their join and leave ticks,
MCR and SRP from the world's durable record, and a `status`. Real `qrts-swarm run` processes on a real Zenoh bus on
127.0.0.1, the world SIGKILLed and spawned again through the ctl API; plus write_run / load_record on files."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from qrts_swarm.bus import Inbox, keys
from qrts_swarm.core.metrics import final_mcr
from qrts_swarm.engine import rundir
from qrts_swarm.ops.live.control import Control, OpsError
from processes import kill_processes_with  # tests/processes.py

pytestmark = pytest.mark.timeout(150)
AGENTS, EPISODES, ITERATIONS = 2, 4, 1500  # 6,000 ticks; the snapshots are every 500


def wait_until(condition, timeout: float, what: str, every: float = 0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


class Run:
    """`qrts-swarm run --engine bus` in the background, driven through the ctl API (ops.live.control.Control)."""

    def __init__(self, out: Path):
        self.out = out
        self.proc = subprocess.Popen([sys.executable, "-m", "qrts_swarm", "run", "--out", str(out), "--quiet",
                                      "--agents", str(AGENTS), "--episodes", str(EPISODES), "--iterations",
                                      str(ITERATIONS), "--seed", "11"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        self.ctl: Control | None = None
        wait_until(lambda: (out / "run.json").exists(), 20, "run.json")
        self.ctl = wait_until(self._connect, 30, "the launcher on the bus", every=0.2)
        self.ticks = Inbox()
        self.ctl.bus.subscribe(keys.metrics(self.ctl.ref.run_id, "world", keys.WORLD_ID), "metrics",
                               lambda _key, message: self.ticks(_key, message["tick"]))

    def _connect(self) -> Control | None:
        try:
            return Control(self.out, timeout=5.0)
        except OpsError:
            return None

    def wait_tick(self, at_least: int, timeout: float = 60) -> int:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            item = self.ticks.get(0.2)
            if item is not None and item[1] >= at_least:
                return item[1]
        raise AssertionError(f"the world did not reach tick {at_least} within {timeout} s")

    def kill(self, node: str, role: str) -> None:
        self.ctl.kill(node)
        assert self.ctl.membership.wait_gone(role, node, timeout=2.0), f"{node} still on the bus"

    def resumed_tick(self) -> int:
        log = (self.out / "logs" / "world.log").read_text(errors="replace")
        lines = [line for line in log.splitlines() if "resumed from its snapshot at tick" in line]
        return int(lines[-1].split("at tick ")[1].split()[0]) if lines else 0

    def finish(self, interrupt: bool) -> dict:
        self.ctl.close()
        self.ctl = None
        if interrupt:
            self.proc.send_signal(signal.SIGINT)
        output, _ = self.proc.communicate(timeout=90)
        assert self.proc.returncode == 0, output.decode()[-3000:]
        return json.loads((self.out / "summary.json").read_text())

    def close(self) -> None:
        if self.ctl is not None:
            self.ctl.close()
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)
        kill_processes_with(str(self.out))


@pytest.fixture
def live(tmp_path):
    runs: list[Run] = []
    try:
        yield lambda: runs.append(Run(tmp_path / "run")) or runs[-1]
    finally:
        for run in runs:
            run.close()


def npz_rows(path: Path) -> dict[str, np.ndarray]:
    """The rewards, inside and present flags of world.npz, the record the world wrote at its end (numpy alone)."""
    with np.load(path) as data:
        return {name: np.array(data[name]) for name in ("rewards", "inside", "present")}


def chunk_rows(out: Path, ticks: int) -> dict[str, np.ndarray]:
    """The rewards and inside flags of ticks [0, ticks) as the world's chunk files on disk hold them (read here
    with numpy alone, not through the code under test)."""
    rows = {"rewards": np.full((ticks, AGENTS), np.nan), "inside": np.zeros((ticks, AGENTS), dtype=bool),
            "present": np.zeros((ticks, AGENTS), dtype=bool)}
    for path in (out / "world").glob("record-*.npz"):
        since = int(path.stem.split("-")[1])
        with np.load(path) as data:
            for name, array in rows.items():
                part = data[name][:max(0, ticks - since), :AGENTS]
                array[since:since + len(part)] = part
    return rows


def assert_covers_the_record(summary: dict, out: Path, ticks: int, rows: dict[str, np.ndarray]) -> None:
    """Ticks, episodes, members (both agents from tick 0 to the end of the record), MCR and SRP of the record."""
    assert summary["iterations"] == ticks and summary["episodes_completed"] == ticks // ITERATIONS
    assert [(m["id"], m["joined_tick"], m["left_tick"]) for m in summary["members"]] == \
        [(f"a{i}", 0, ticks) for i in range(AGENTS)]
    acted = rows["present"][:, :AGENTS] & np.isfinite(rows["rewards"][:, :AGENTS])  # an interrupt may cut a last act
    assert acted.mean() > 0.99
    count = np.maximum(acted.sum(axis=1), 1)
    curve = np.where(acted, rows["rewards"][:, :AGENTS], 0).sum(axis=1) / count  # eq. 4 over the agents that acted
    inside = np.where(acted, rows["inside"][:, :AGENTS], False).sum(axis=1) / count
    assert summary["mcr_final"] == pytest.approx(final_mcr(curve, summary["mcr_window"]), abs=1e-12)
    assert summary["success_rate"] == pytest.approx(100.0 * inside.mean(), abs=1e-9)
    rewards = np.load(out / "rewards.npz")["rewards"]
    np.testing.assert_array_equal(rewards[acted], rows["rewards"][:, :AGENTS][acted])


def assert_kept_before(out: Path, resumed: int, rows: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The final record's rows before the resume tick are the killed world's, as its chunks on disk hold them."""
    before = chunk_rows(out, resumed)
    for name, array in before.items():
        np.testing.assert_array_equal(rows[name][:resumed, :AGENTS], array, err_msg=name)
    return rows


@pytest.mark.parametrize("world_at_interrupt", ["down", "restarting"])
def test_a_run_interrupted_while_its_killed_world_is_not_ticking_summarizes_the_durable_record(live, world_at_interrupt):
    """Ctrl-C while the world is dead ("down"), or spawned again but not yet in its loop ("restarting": it resumed
    its snapshot and waits for the coordinator, killed too, so it never ticks): no world writes world.json, and the
    summary is the record up to the snapshot tick, not `iterations: 0, members: []`."""
    run = live()
    run.wait_tick(1100)  # past the snapshot at tick 1000
    run.kill("world", "world")
    if world_at_interrupt == "restarting":
        run.kill("coordinator", "coordinator")
        run.ctl.spawn(role="world")
        assert run.ctl.membership.wait_for("world", 1, timeout=30), "the respawned world's token"
        time.sleep(1.0)  # it reads its snapshot, then waits for a coordinator that never comes
    snapshot_tick = json.loads((run.out / "world" / "snapshot.json").read_text())["tick"]
    rows = chunk_rows(run.out, snapshot_tick)
    summary = run.finish(interrupt=True)
    assert not (run.out / "world.json").exists(), "the test means a world that never wrote its end"
    assert snapshot_tick >= 1000 and snapshot_tick % 500 == 0
    assert summary["status"] == "interrupted" and summary["interrupted"] and not summary["completed"]
    assert summary["record"] == "snapshot"
    assert_covers_the_record(summary, run.out, snapshot_tick, rows)
    assert all(m["left"] == "end" for m in summary["members"])


def test_a_run_interrupted_after_its_world_restarted_and_ticked_again_covers_both_worlds(live):
    run = live()
    run.wait_tick(1100)
    run.kill("world", "world")
    run.ctl.spawn(role="world")
    resumed = wait_until(run.resumed_tick, 30, "the world's resume")
    run.wait_tick(resumed + 600)  # past the resumed world's own next snapshot
    summary = run.finish(interrupt=True)
    ticks = json.loads((run.out / "world.json").read_text())["ticks"]
    assert resumed >= 1000 and resumed + 600 <= ticks < EPISODES * ITERATIONS
    assert summary["status"] == "interrupted" and summary["record"] == "world"
    assert_covers_the_record(summary, run.out, ticks, assert_kept_before(run.out, resumed, npz_rows(run.out / "world.npz")))
    # the world's wall time is the run's (from its first tick), not its own plus resumed ticks / 30 Hz
    assert 0 < summary["wall_s"] <= summary["launcher_wall_s"]


def test_a_run_whose_world_restarted_and_then_completed_summarizes_every_tick(live):
    run = live()
    run.wait_tick(1100)
    run.kill("world", "world")
    run.ctl.spawn(role="world")
    resumed = wait_until(run.resumed_tick, 30, "the world's resume")
    summary = run.finish(interrupt=False)
    assert resumed >= 1000
    assert summary["status"] == "completed" and summary["completed"] and not summary["interrupted"]
    assert summary["record"] == "world" and summary["episodes_completed"] == EPISODES
    assert_covers_the_record(summary, run.out, EPISODES * ITERATIONS,
                             assert_kept_before(run.out, resumed, npz_rows(run.out / "world.npz")))
    assert 0 < summary["wall_s"] <= summary["launcher_wall_s"]
    assert [f["op"] for f in summary["faults"]] == ["kill", "spawn"]


# write_run and load_record on files, no processes


def _record(ticks: int):
    """A world's record of `ticks` ticks of two agents (the same rows for any `ticks`), and its World."""
    from qrts_swarm.core.config import Config
    from qrts_swarm.core.streams import world_rng
    from qrts_swarm.core.world import World
    from qrts_swarm.nodes.world_record import Record
    world = World(Config(agents=AGENTS), AGENTS, world_rng(1))
    world.reset()
    record, rng = Record(), np.random.default_rng(5)
    for i in range(AGENTS):
        record.join(f"a{i}", i, 0)
    for tick in range(ticks):
        for robot in range(AGENTS):
            record.reward(tick, robot, float(rng.normal()))
        record.observe(tick, np.arange(AGENTS), rng.random(AGENTS) < 0.5, np.zeros(AGENTS, bool), world.poses)
    return record, world


def _record_files(out: Path, ticks: int, snapshot_tick: int | None, run_id: str = "run1") -> None:
    """A world's files: world.json / world.npz of a world that ended at `ticks`, and a snapshot at `snapshot_tick`."""
    import types

    from qrts_swarm.nodes.world_record import save_snapshot
    if snapshot_tick is not None:
        record, world = _record(snapshot_tick)
        save_snapshot(out, run_id, record, 0, snapshot_tick, 0, snapshot_tick, types.SimpleNamespace(
            world=world, join_rng=np.random.default_rng(0), robots={f"a{i}": i for i in range(AGENTS)},
            members=[f"a{i}" for i in range(AGENTS)], last_actions=np.zeros(AGENTS, dtype=np.int64)))
    record, world = _record(ticks)
    record.finish(ticks)
    record.write(out, ticks, world, 2.0)


def test_load_record_takes_whichever_of_world_json_and_the_snapshot_reaches_further(tmp_path):
    from qrts_swarm.nodes.world_record import load_record
    _record_files(tmp_path / "ended", 700, 500)
    meta, arrays = load_record(tmp_path / "ended", "run1")
    assert (meta["record"], meta["ticks"], meta["wall_s"], arrays["rewards"].shape) == ("world", 700, 2.0, (700, AGENTS))
    _record_files(tmp_path / "stale", 300, 500)  # a world.json older than the snapshot: the snapshot's record wins
    meta, arrays = load_record(tmp_path / "stale", "run1")
    assert (meta["record"], meta["ticks"], arrays["rewards"].shape) == ("snapshot", 500, (500, AGENTS))
    assert [(m["joined_tick"], m["left_tick"], m["left"]) for m in meta["members"]] == [(0, 500, "end")] * AGENTS
    assert "wall_s" not in meta and np.isfinite(arrays["rewards"]).all()
    assert load_record(tmp_path / "stale", "another-run")[0]["record"] == "world"  # another run's snapshot is not ours
    assert load_record(tmp_path / "nothing", "run1") is None


@pytest.mark.parametrize("interrupted, supervision, status", [
    (False, None, "completed"), (True, None, "interrupted"),
    (True, {"crashes": [{"id": "a1", "tick": 400}], "restarts": [{"id": "a1"}], "status": "failed",
            "failure": "a1 crashed 4 times"}, "failed")])
def test_write_run_status_and_the_supervision_fields_as_given(tmp_path, interrupted, supervision, status):
    from qrts_swarm.core.config import Config
    from qrts_swarm.core.state import N_ACTIONS, N_STATES
    from qrts_swarm.nodes.run_summary import write_run
    cfg = Config(agents=AGENTS, episodes=1, iterations=600, aggregation="p2p")
    _record_files(tmp_path, 600, 500)
    tables = {"agents": {f"a{i}": np.full((N_STATES, N_ACTIONS), float(i)) for i in range(AGENTS)}, "q_swarm": None}
    summary = write_run(cfg, tmp_path, "run1", "tcp/127.0.0.1:1", tables, 3.0, interrupted, [], supervision=supervision)
    assert summary["status"] == status and summary["interrupted"] == interrupted
    assert summary["completed"] and summary["iterations"] == 600 and summary["record"] == "world"
    for key, value in (supervision or {}).items():
        assert summary[key] == value
    assert json.loads((tmp_path / "summary.json").read_text())["status"] == status
    assert rundir.load_tables(tmp_path / "tables.npz")[2].shape == (AGENTS, N_STATES, N_ACTIONS)


def test_a_run_that_ended_short_by_itself_is_failed(tmp_path):
    from qrts_swarm.core.config import Config
    from qrts_swarm.nodes.run_summary import write_run
    _record_files(tmp_path, 600, None)
    cfg = Config(agents=AGENTS, episodes=2, iterations=600, aggregation="p2p")
    summary = write_run(cfg, tmp_path, "run1", "tcp/127.0.0.1:1", {"agents": {}, "q_swarm": None}, 3.0, False, [])
    assert (summary["status"], summary["completed"], summary["iterations"], summary["episodes_completed"]) == \
        ("failed", False, 600, 1)
