"""The distributed swarm on REAL processes and a real Zenoh bus on 127.0.0.1 (`qrts-swarm run --engine bus`).

Every process a test starts is killed in a `finally` (found by scanning /proc for the run's markers).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from qrts_swarm.bus import Bus, BusError, Inbox, SessionOptions, keys
from qrts_swarm.core.config import Config
from qrts_swarm.core.qrts import swarm_aggregate
from qrts_swarm.engine import rundir
from qrts_swarm.engine.train import train
from processes import kill_processes_with, processes_with  # tests/processes.py

pytestmark = pytest.mark.timeout(90)
SUMMARY_FIELDS = ("schema", "run_id", "engine", "aggregation", "clock", "seed", "agents", "iterations", "wall_s",
                  "ticks_per_s", "mcr_final", "success_rate", "q_swarm_sha256", "members", "faults", "bus")


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "qrts_swarm", *args]


class LiveRun:
    """`qrts-swarm run` in the background, with a client Bus of the test's own on the run's endpoint."""

    def __init__(self, out: Path, *args: str):
        self.out = out
        self.proc = subprocess.Popen(cli("run", "--out", str(out), "--quiet", *args),
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        self.run = self._wait_for(lambda: json.loads((out / "run.json").read_text()), 20)
        self.run_id, self.endpoint = self.run["run_id"], self.run["endpoint"]
        self.bus: Bus | None = None

    def _wait_for(self, read, timeout: float):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                return read()
            except (OSError, ValueError, KeyError, BusError):
                time.sleep(0.05)
        raise AssertionError(f"timed out after {timeout} s")

    def connect(self) -> Bus:
        def open_bus():
            return Bus.open(SessionOptions(mode="client", connect=[self.endpoint]), self.run_id, "monitor", "test")

        self.bus = self._wait_for(open_bus, 20)
        return self.bus

    def wait_tick(self, at_least: int, timeout: float = 30) -> int:
        """Block until the world reports tick >= at_least in its metrics."""
        inbox = Inbox()
        self.bus.subscribe(keys.metrics(self.run_id, "world", "world"), "metrics", inbox)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            item = inbox.get(0.2)
            if item is not None and item[1]["tick"] >= at_least:
                return item[1]["tick"]
        raise AssertionError(f"the world did not reach tick {at_least} within {timeout} s")

    def agent(self, agent_id: str, *extra: str) -> subprocess.Popen:
        return subprocess.Popen(cli("agent", "--run", self.run_id, "--id", agent_id,  # default --mode peer, as a user types it
                                    "--connect", self.endpoint, "--out", str(self.out), *extra),
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT)

    def pid_of(self, agent_id: str) -> int:
        pids = [pid for pid, cmd in processes_with(str(self.out)).items() if f"--id {agent_id} " in cmd + " "]
        assert len(pids) == 1, pids
        return pids[0]

    def finish(self, timeout: float = 60) -> dict:
        output, _ = self.proc.communicate(timeout=timeout)
        assert self.proc.returncode == 0, output.decode()[-2000:]
        return json.loads((self.out / "summary.json").read_text())

    def close(self) -> None:
        if self.bus is not None:
            self.bus.close()
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)
        kill_processes_with(str(self.out), self.endpoint)


def checkpoint(out: Path, agent_id: str, source: str, timeout: float = 20) -> tuple[np.ndarray, dict]:
    """The agent's checkpoint once its meta says `source` (the file is replaced atomically)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            q, meta, _ = rundir.load_tables(out / "agents" / f"{agent_id}.npz")
            if meta.get("source") == source:
                return q, meta
        except rundir.CheckpointError:
            pass
        time.sleep(0.05)
    raise AssertionError(f"no {source} checkpoint of {agent_id} within {timeout} s")


@pytest.mark.parametrize("aggregation, agents", [("coordinator", 3), ("p2p", 3)] +
                         [(mode, 16) for mode in ("coordinator", "p2p", "relay", "independent")])
def test_bus_run_ends_with_the_same_tables_as_the_in_process_engine(tmp_path, aggregation, agents):
    episodes, iterations = (2, 150) if agents == 3 else (1, 120)  # 16 agents: 16 processes on the cores, fewer ticks
    cfg = Config(agents=agents, episodes=episodes, iterations=iterations, aggregation=aggregation, seed=11)
    out = tmp_path / "bus"
    try:
        done = subprocess.run(cli("run", "--engine", "bus", "--agents", str(agents), "--episodes", str(episodes),
                                  "--iterations", str(iterations), "--aggregation", aggregation, "--seed", "11",
                                  "--out", str(out), "--quiet"), capture_output=True, timeout=80)
        assert done.returncode == 0, done.stdout.decode()[-2000:] + done.stderr.decode()[-2000:]
    finally:
        kill_processes_with(str(out))
    summary = json.loads((out / "summary.json").read_text())
    reference = train(cfg)
    assert summary["iterations"] == reference.ticks == episodes * iterations
    assert summary["q_swarm_sha256"] == rundir.q_swarm_sha256(reference.q_swarm)
    assert summary["q_local_sha256"] == [rundir.q_swarm_sha256(q) for q in reference.q_local]
    window = rundir.smoothing_window(agents, reference.ticks)  # the last value of the MCR curve's moving mean
    assert summary["mcr_final"] == pytest.approx(float(reference.rewards.mean(axis=1)[-window:].mean()))
    assert np.abs(reference.q_swarm).max() > 0  # the runs learned something, so equal hashes mean something
    saved = np.load(out / "tables.npz")
    np.testing.assert_array_equal(saved["q_local"], reference.q_local)


def test_run_starts_one_process_per_agent_and_writes_the_run_directory(tmp_path):
    out = tmp_path / "run"
    live = LiveRun(out, "--agents", "4", "--episodes", "1", "--iterations", "600")
    try:
        seen: set[str] = set()
        deadline = time.monotonic() + 30
        while len(seen) < 4 and time.monotonic() < deadline and live.proc.poll() is None:
            seen |= {cmd.split("--id ")[1].split()[0] for cmd in processes_with(str(out)).values()
                     if " agent " in cmd and "--id " in cmd}
            time.sleep(0.1)
        assert seen == {"a0", "a1", "a2", "a3"}
        summary = live.finish()
    finally:
        live.close()
    run = json.loads((out / "run.json").read_text())
    assert run["run_id"] == summary["run_id"] and run["endpoint"].startswith("tcp/127.0.0.1:")
    assert Config.from_dict(run["config"]).agents == 4
    missing = [f for f in SUMMARY_FIELDS if f not in summary]
    assert not missing
    assert summary["engine"] == "bus" and summary["iterations"] == 600 and summary["completed"]
    assert [m["id"] for m in summary["members"]] == ["a0", "a1", "a2", "a3"]
    assert all(m["joined_tick"] == 0 and m["left_tick"] == 600 for m in summary["members"])
    assert summary["bus"]["out"]["tick"]["messages"] == 600
    assert summary["bus"]["out"]["act"]["messages"] == 4 * 600
    assert summary["bus"]["rejected"] == {}
    for name in ("rewards.npz", "tables.npz", "mcr.png"):
        assert (out / name).stat().st_size > 0


def test_a_late_agent_starts_from_the_swarm_table_at_join(tmp_path):
    out = tmp_path / "late"
    live = LiveRun(out, "--agents", "2", "--episodes", "1", "--iterations", "2500")
    late = None
    try:
        bus = live.connect()
        rows = Inbox()
        bus.subscribe(keys.qsw(live.run_id), "qsw_rows", rows)
        live.wait_tick(200)
        late = live.agent("a7")  # no --config: it asks the world for it
        q_first, meta = checkpoint(out, "a7", "swarm")
        join_tick = meta["tick"]
        replay, first_seen = np.zeros_like(q_first), None
        for _, message in rows.drain():
            first_seen = message["tick"] if first_seen is None else first_seen
            if message["tick"] < join_tick:
                replay[message["states"]] = message["values"]
        assert first_seen == 0, "the test subscribed after the run began"
        assert join_tick >= 200
        np.testing.assert_array_equal(q_first, replay)  # Q_sw after join_tick ticks, rebuilt from qsw_rows
        assert np.abs(q_first).max() > 0
        summary = live.finish()
    finally:
        if late is not None:
            late.kill()
        live.close()
    joined = [m for m in summary["members"] if m["id"] == "a7"]
    assert len(joined) == 1 and joined[0]["joined_tick"] > join_tick - 1
    assert "a7" in summary["agent_ids"]


def test_kill_9_of_an_agent_does_not_stop_the_run_and_its_rows_stay(tmp_path):
    out = tmp_path / "kill"
    live = LiveRun(out, "--agents", "3", "--episodes", "1", "--iterations", "1500")
    try:
        live.connect()
        live.wait_tick(300)
        os.kill(live.pid_of("a1"), signal.SIGKILL)
        summary = live.finish()
    finally:
        live.close()
    assert summary["completed"] and summary["iterations"] == 1500
    assert summary["deadline_misses"] == 0  # dropped at once on its token, not after the deadline
    a1 = next(m for m in summary["members"] if m["id"] == "a1")
    assert 300 <= a1["left_tick"] < 1500 and a1["left"] == "token gone"
    q_sw, meta, member_tables = rundir.load_tables(out / "coordinator.npz")
    assert meta["members"] == ["a0", "a1", "a2"]
    assert np.abs(member_tables[1]).max() > 0  # a1's last rows are still held ...
    np.testing.assert_array_equal(q_sw, swarm_aggregate(member_tables))  # ... and Q_sw aggregates them
    tables = np.load(out / "tables.npz")
    assert rundir.q_swarm_sha256(tables["q"]) == summary["q_swarm_sha256"]


def test_an_agent_restarted_with_the_same_id_resumes_from_its_checkpoint(tmp_path):
    out = tmp_path / "restart"
    live = LiveRun(out, "--agents", "2", "--episodes", "1", "--iterations", "2500")
    again = corrupt = None
    try:
        live.connect()
        live.wait_tick(200)
        os.kill(live.pid_of("a1"), signal.SIGTERM)  # it checkpoints at exit
        q_exit, meta_exit = checkpoint(out, "a1", "exit")
        assert np.abs(q_exit).max() > 0
        again = live.agent("a1", "--config", str(out / "run.json"))
        q_resumed, meta_resumed = checkpoint(out, "a1", "checkpoint")
        np.testing.assert_array_equal(q_resumed, q_exit)
        assert meta_resumed["tick"] == meta_exit["tick"]
        (out / "agents" / "a9.npz").write_bytes(b"not a table")  # a corrupt checkpoint: start from Q_sw
        corrupt = live.agent("a9", "--config", str(out / "run.json"))
        q_a9, _ = checkpoint(out, "a9", "swarm")
        assert np.abs(q_a9).max() > 0
        summary = live.finish()
    finally:
        for proc in (again, corrupt):
            if proc is not None:
                proc.kill()
        live.close()
    log = corrupt.stdout.read().decode()
    assert "not a readable table file" in log and log.count("\n") < 20
    records = [m for m in summary["members"] if m["id"] == "a1"]
    assert len(records) == 2 and records[0]["left"] == "token gone" and records[1]["joined_tick"] > 200


def test_sigint_to_run_stops_everything_and_writes_the_run_directory(tmp_path):
    out = tmp_path / "sigint"
    live = LiveRun(out, "--agents", "3", "--episodes", "20", "--iterations", "5000")
    try:
        live.connect()
        live.wait_tick(100)
        live.bus.close()
        live.bus = None
        started = time.monotonic()
        live.proc.send_signal(signal.SIGINT)
        live.proc.wait(timeout=10)
        stopped_in = time.monotonic() - started
        assert live.proc.returncode == 0
        assert stopped_in < 5.0
        assert processes_with(str(out)) == {} and processes_with(live.endpoint) == {}
    finally:
        live.close()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and not summary["completed"]
    assert 100 <= summary["iterations"] < 100_000
    tables = np.load(out / "tables.npz")
    assert tables["q_local"].shape[0] == 3 and np.abs(tables["q"]).max() > 0


def test_a_bus_run_records_the_same_poses_as_its_in_process_twin(tmp_path):
    from qrts_swarm.engine.run import POSE_EVERY
    cfg = Config(agents=3, episodes=2, iterations=155, aggregation="coordinator", seed=4)
    out = tmp_path / "bus"
    try:
        done = subprocess.run(cli("run", "--engine", "bus", "--agents", "3", "--episodes", "2", "--iterations", "155",
                                  "--seed", "4", "--out", str(out), "--quiet"), capture_output=True, timeout=80)
        assert done.returncode == 0, done.stdout.decode()[-2000:] + done.stderr.decode()[-2000:]
    finally:
        kill_processes_with(str(out))
    reference = train(cfg, pose_every=POSE_EVERY)
    twin = tmp_path / "twin.npz"
    rundir.write_poses(twin, reference.pose_samples, POSE_EVERY, reference.avoiding)
    poses, every, avoiding = rundir.load_poses(out / "poses.npz")
    expected = rundir.load_poses(twin)
    assert every == POSE_EVERY and poses.shape == (31, 3, 3)  # ticks 0, 10, ..., 300 of 310
    np.testing.assert_array_equal(poses, expected[0])
    np.testing.assert_array_equal(avoiding, expected[2])
    assert (out / "trajectories.png").stat().st_size > 0  # `run` draws it for a bus run too
