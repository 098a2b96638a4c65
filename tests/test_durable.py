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
from pathlib import Path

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

