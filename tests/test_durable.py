"""Durable checkpoints: a writer SIGKILLed at random moments never leaves a corrupt file under the final name,
and a corrupt or truncated checkpoint falls back to `<name>.prev.npz` with a one-line error naming the file."""

from __future__ import annotations

import logging
import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from qrts_swarm.core.state import N_ACTIONS, N_STATES
from qrts_swarm.engine import rundir

pytestmark = pytest.mark.timeout(120)
KILLS = 25
# A child that checkpoints large tables (400 member tables, ~1.6 MB a file) as fast as it can, counting up.
WRITER = """
import sys, numpy as np
from qrts_swarm.engine import rundir
path = sys.argv[1]
q_local = np.random.default_rng(0).random((400, {S}, {A}))
n = int(sys.argv[2])
print("ready", flush=True)
while True:
    n += 1
    rundir.save_tables(path, np.full(({S}, {A}), float(n)), {{"tick": n}}, q_local=q_local, keep_previous=True)
""".format(S=N_STATES, A=N_ACTIONS)


def test_sigkill_during_checkpointing_never_leaves_a_corrupt_file(tmp_path):
    path = tmp_path / "agents" / "a0.npz"
    rng = random.Random(5)
    last_tick = 0
    used_previous = 0
    for _ in range(KILLS):
        child = subprocess.Popen([sys.executable, "-c", WRITER, str(path), str(last_tick)],
                                 stdout=subprocess.PIPE, text=True)
        try:
            assert child.stdout.readline().strip() == "ready"
            time.sleep(rng.uniform(0.05, 0.4))  # lands anywhere in a write, a rotation or between them
            child.send_signal(signal.SIGKILL)
            child.wait(timeout=10)
        finally:
            if child.poll() is None:
                child.kill()
                child.wait(timeout=10)
        if path.exists():  # the final name only ever holds a complete file
            q, meta, q_local = rundir.load_tables(path)
            assert q[0, 0] == meta["tick"] and q_local.shape == (400, N_STATES, N_ACTIONS)
        q, meta, _, used = rundir.load_checkpoint(path)
        used_previous += used != path
        assert meta["tick"] >= last_tick, "a restart must never go back before the last checkpoint it loaded"
        assert np.all(q == meta["tick"])
        prev = rundir.previous_path(path)
        if prev.exists():
            assert rundir.load_tables(prev)[1]["tick"] <= meta["tick"]  # equal: killed between rotation and write
        last_tick = meta["tick"]
    assert last_tick > KILLS, "the writer must have written checkpoints between kills"
    assert used_previous == 0, "with atomic writes the current file is always readable"


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty"])
def test_a_damaged_checkpoint_falls_back_to_the_previous_one(tmp_path, caplog, damage):
    path = tmp_path / "coordinator.npz"
    for tick in (10, 20):
        rundir.save_tables(path, np.full((N_STATES, N_ACTIONS), float(tick)), {"tick": tick}, keep_previous=True)
    assert rundir.load_tables(rundir.previous_path(path))[1]["tick"] == 10
    data = path.read_bytes()
    path.write_bytes({"truncate": data[: len(data) // 2], "garbage": os.urandom(len(data)), "empty": b""}[damage])
    with caplog.at_level(logging.ERROR, logger="qrts_swarm.engine.rundir"):
        q, meta, _, used = rundir.load_checkpoint(path)
    assert used == rundir.previous_path(path) and meta["tick"] == 10 and np.all(q == 10.0)
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "\n" not in errors[0]
    assert str(path) in errors[0] and str(rundir.previous_path(path)) in errors[0]


def test_both_checkpoints_damaged_is_one_error_naming_both(tmp_path):
    path = tmp_path / "a1.npz"
    for tick in (1, 2):
        rundir.save_tables(path, np.zeros((N_STATES, N_ACTIONS)), {"tick": tick}, keep_previous=True)
    path.write_bytes(b"PK\x03\x04 truncated")
    rundir.previous_path(path).write_bytes(b"")
    with pytest.raises(rundir.CheckpointError) as info:
        rundir.load_checkpoint(path)
    message = str(info.value)
    assert "\n" not in message and str(path) in message and str(rundir.previous_path(path)) in message



def _world_state(n_robots: int = 3):
    from qrts_swarm.core.config import Config
    from qrts_swarm.core.streams import world_rng
    from qrts_swarm.core.world import World
    from qrts_swarm.nodes.world_record import Record
    world = World(Config(agents=n_robots), n_robots, world_rng(4))
    world.reset()
    world.step(np.array([0, 1, 2][:n_robots]))
    record = Record()
    for i in range(n_robots):
        record.join(f"a{i}", i, 0)
    record.late_ticks, record.late_acts, record.deadline_misses = 2, 3, 1
    return world, record


def _robots(world, join_rng, robots, members, last_actions):
    """The world node's robot state (nodes.world._Robots) as save_snapshot reads it."""
    import types
    return types.SimpleNamespace(world=world, join_rng=join_rng, robots=robots, members=members,
                                 last_actions=last_actions)


def test_world_snapshot_round_trips_exactly_as_json(tmp_path):
    from qrts_swarm.nodes import world_record
    world, record = _world_state()
    join_rng = np.random.default_rng([0, 7])
    join_rng.random(5)
    robots = {"a0": 0, "a1": 1, "a2": 2}
    world_record.save_snapshot(tmp_path, "run1", record, 0, 40, 0, 40,
                              _robots(world, join_rng, robots, ["a0", "a1", "a2"], np.array([2, 0, 1])))
    assert not list(tmp_path.rglob("*.pkl"))
    fresh = world_record.Record()
    state = world_record.load_snapshot(tmp_path, "run1", fresh)
    assert np.array_equal(state["poses"], world.poses) and state["poses"].dtype == np.float64
    assert state["rng"] == world.rng.bit_generator.state and state["join_rng"] == join_rng.bit_generator.state
    assert state["violations"] == world.violations and np.array_equal(state["avoiding_ticks"], world.avoiding_ticks)
    assert state["last_actions"].tolist() == [2, 0, 1] and state["robots"] == robots and state["tick"] == 40
    assert fresh.members == record.members and fresh.robot_ids == record.robot_ids
    assert (fresh.late_ticks, fresh.late_acts, fresh.deadline_misses) == (2, 3, 1)
    assert world_record.load_snapshot(tmp_path, "another-run", world_record.Record()) is None


def test_each_start_of_the_world_is_counted_on_disk_per_run(tmp_path, caplog):
    """A restarted world replays tick numbers: its start number, counted before it ticks, orders the run's rows."""
    from qrts_swarm.nodes import world_record
    assert [world_record.count_start(tmp_path, "run1") for _ in range(3)] == [0, 1, 2]
    assert world_record.count_start(tmp_path, "run2") == 0  # another run's count is not this one's
    assert world_record.count_start(None, "run1") == 0  # no run directory: the world cannot resume
    (world_record.snapshot_dir(tmp_path) / world_record.STARTS_FILE).write_bytes(b"[1, 2")
    with caplog.at_level(logging.WARNING):
        assert world_record.count_start(tmp_path, "run1") == 0
    assert "cannot read" in caplog.text and world_record.count_start(tmp_path, "run1") == 1


@pytest.mark.parametrize("content", [b"\x80\x04pickled", "wrong-typed poses", b'{"schema": "qrts-swarm/world-snapshot/2"',
                                     b"[1, 2]"], ids=["pickle", "wrong-typed", "truncated", "not-a-map"])
def test_a_corrupt_world_snapshot_is_one_warning_and_a_fresh_start(tmp_path, caplog, content):
    from qrts_swarm.nodes import world_record
    world, record = _world_state()
    world_record.save_snapshot(tmp_path, "run1", record, 0, 40, 0, 40,
                              _robots(world, np.random.default_rng(1), {"a0": 0, "a1": 1, "a2": 2}, ["a0", "a1", "a2"],
                                      np.array([2, 0, 1])))
    snapshot = world_record.snapshot_dir(tmp_path) / world_record.SNAPSHOT_FILE
    good = snapshot.read_bytes()
    damaged = good.replace(b'"poses": [[', b'"poses": [["x", ') if content == "wrong-typed poses" else content
    snapshot.write_bytes(damaged)
    with caplog.at_level(logging.WARNING):
        assert world_record.load_snapshot(tmp_path, "run1", world_record.Record()) is None
    if content != b"[1, 2]":  # a JSON list is not a snapshot of this run: ignored like another run's
        assert len(caplog.records) == 1 and "cannot resume from" in caplog.text and str(snapshot) in caplog.text


def test_the_world_record_keeps_logarithmically_many_chunks_and_resumes_from_them(tmp_path):
    from qrts_swarm.nodes import world_record
    world, _ = _world_state()
    every, ticks = 50, 3000
    record = world_record.Record()
    for i in range(3):
        record.join(f"a{i}", i, 0)
    rng = np.random.default_rng(2)
    counts = []
    for tick in range(ticks):
        record.reward(tick, 0, float(rng.normal()))
        record.observe(tick, np.arange(3), rng.random(3) < 0.5, rng.random(3) < 0.1, rng.normal(size=(3, 3)))
        if (tick + 1) % every == 0:
            world_record.save_snapshot(tmp_path, "run1", record, max(0, tick + 1 - every), tick + 1, 0, tick + 1,
                                      _robots(world, np.random.default_rng(1), {"a0": 0, "a1": 1, "a2": 2},
                                              ["a0", "a1", "a2"], np.array([2, 0, 1])))
            counts.append(len(world_record.chunk_files(world_record.snapshot_dir(tmp_path))))
    assert max(counts) <= int(np.log2(ticks // every)) + 1 and counts[-1] == bin(ticks // every).count("1")
    fresh = world_record.Record()
    assert world_record.load_snapshot(tmp_path, "run1", fresh)["tick"] == ticks
    for name, array in record.chunk(0, ticks).items():
        np.testing.assert_array_equal(fresh.chunk(0, ticks)[name], array, err_msg=name)
    world_record.merge_chunks(world_record.snapshot_dir(tmp_path), record, ticks)
    assert len(world_record.chunk_files(world_record.snapshot_dir(tmp_path))) == 1
    merged = world_record.Record()
    world_record.load_snapshot(tmp_path, "run1", merged)
    np.testing.assert_array_equal(merged.chunk(0, ticks)["rewards"], fresh.chunk(0, ticks)["rewards"])


def test_a_record_of_40_robots_joining_over_time_round_trips_through_write_load_and_a_resume(tmp_path):
    """No fixed capacity and no run-long preallocation: 40 robots join, one every 200 ticks, over 9,100 ticks
    (three blocks of rows, 8 -> 64 columns); world.npz / world.json and a resume from the snapshot chunks hold
    exactly what was recorded, and rows never written read NaN / False."""
    from qrts_swarm.core.config import Config
    from qrts_swarm.core.streams import world_rng
    from qrts_swarm.core.world import World
    from qrts_swarm.engine.run import POSE_EVERY
    from qrts_swarm.nodes import world_record
    robots, ticks, every = 40, 9100, 500
    world = World(Config(agents=robots), robots, world_rng(4))
    world.reset()
    record = world_record.Record()
    expected = {"rewards": np.full((ticks, robots), np.nan), "inside": np.zeros((ticks, robots), dtype=bool),
                "avoiding": np.zeros((ticks, robots), dtype=bool), "present": np.zeros((ticks, robots), dtype=bool),
                "poses": np.full((-(-ticks // POSE_EVERY), 3, robots), np.nan, dtype=np.float32)}
    rng = np.random.default_rng(8)
    joined, since = 0, 0
    state = _robots(world, np.random.default_rng(1), {f"a{i}": i for i in range(robots)},
                    [f"a{i}" for i in range(robots)], np.zeros(robots, dtype=np.int64))
    for tick in range(ticks):
        if joined < robots and tick == 200 * joined:
            record.join(f"a{joined}", joined, tick)
            joined += 1
        idx = np.arange(joined)
        rewards, acted = rng.normal(size=joined), rng.random(joined) < 0.9  # a missing act leaves NaN
        for robot in idx[acted]:
            record.reward(tick, int(robot), float(rewards[robot]))
        inside, nearby, poses = rng.random(joined) < 0.5, rng.random(joined) < 0.1, rng.normal(size=(3, joined))
        record.observe(tick, idx, inside, nearby, poses)
        expected["rewards"][tick, idx[acted]] = rewards[acted]
        expected["inside"][tick, idx], expected["avoiding"][tick, idx], expected["present"][tick, idx] = inside, nearby, True
        if tick % POSE_EVERY == 0:
            expected["poses"][tick // POSE_EVERY, :, :joined] = poses
        if (tick + 1) % every == 0:
            world_record.save_snapshot(tmp_path, "run1", record, since, tick + 1, 0, tick + 1, state)
            since = tick + 1
    assert len(record._blocks) == -(-ticks // world_record.BLOCK_TICKS)  # rows of the ticks run, not of a planned run
    record.finish(ticks)
    record.write(tmp_path, ticks, world, 1.0)
    meta, arrays = world_record.load_record(tmp_path, "run1")
    assert meta["record"] == "world" and meta["ticks"] == ticks and meta["robot_ids"] == [f"a{i}" for i in range(robots)]
    assert [(m["joined_tick"], m["left_tick"]) for m in meta["members"]] == [(200 * i, ticks) for i in range(robots)]
    for name, array in expected.items():
        np.testing.assert_array_equal(arrays[name], array, err_msg=name)
    fresh = world_record.Record()
    snapshot_tick = world_record.load_snapshot(tmp_path, "run1", fresh)["tick"]
    assert snapshot_tick == ticks // every * every and fresh.width == 64
    resumed = fresh.chunk(0, snapshot_tick)
    for name, array in expected.items():
        kept = array[:-(-snapshot_tick // POSE_EVERY)] if name == "poses" else array[:snapshot_tick]
        np.testing.assert_array_equal(resumed[name][..., :robots], kept, err_msg=name)
        blank = resumed[name][..., robots:]
        assert (np.isnan(blank).all() if blank.dtype.kind == "f" else not blank.any()), name
    assert [(m["id"], m["joined_tick"], m["left_tick"]) for m in fresh.members] == [(f"a{i}", 200 * i, None)
                                                                                   for i in range(robots)]
