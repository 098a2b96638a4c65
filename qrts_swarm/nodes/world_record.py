"""The world's durable record: per-tick, per-robot rewards and flags, pose samples and who was a member
when (`Record`), its snapshots (<out>/world/snapshot.json and the record-<from>.npz chunks they name,
compacted to a bounded number) and the end-of-run files world.json / world.npz (`load_record`).
nodes/world.py writes them from its loop; a restarted world resumes from them."""

from __future__ import annotations

import io
import json
import logging
from pathlib import Path

import numpy as np

from qrts_swarm.core.dynamics import Violations
from qrts_swarm.core.qrts import MEMBER_CAPACITY
from qrts_swarm.core.streams import world_rng
from qrts_swarm.core.world import World
from qrts_swarm.engine import rundir
from qrts_swarm.engine.run import POSE_EVERY

log = logging.getLogger("qrts_swarm.nodes.world_record")
SNAPSHOT_SCHEMA = "qrts-swarm/world-snapshot/2"
SNAPSHOT_FILE = "snapshot.json"
TICK_ARRAYS = ("rewards", "inside", "avoiding", "present")  # the record's per-tick, per-robot arrays
MAX_CHUNK_TICKS = 65_536  # no merge beyond: a merge is a pause of the loop, so it stays a few MB


def snapshot_dir(out: Path) -> Path:
    return out / "world"


def save_snapshot(out, run_id, record, since, tick, episode, iteration, swarm) -> None:
    """The record rows [since, tick) as a chunk, then the state (atomically, naming the chunks it needs);
    `swarm` is the world node's robots (nodes.world._Robots)."""
    folder = snapshot_dir(out)
    _write_chunk(folder / f"record-{since}.npz", record.chunk(since, tick))
    state = {"schema": SNAPSHOT_SCHEMA, "run_id": run_id, "tick": tick, "episode": episode, "iteration": iteration,
             "poses": swarm.world.poses.tolist(), "rng": swarm.world.rng.bit_generator.state,
             "join_rng": swarm.join_rng.bit_generator.state, "violations": swarm.world.violations.to_dict(),
             "avoiding_ticks": swarm.world.avoiding_ticks.tolist(), "robots": dict(swarm.robots),
             "lockstep": list(swarm.members), "last_actions": swarm.last_actions.tolist(), "members": [dict(m) for m in record.members],
             "robot_ids": sorted(record.robot_ids.items()), "late": [record.late_ticks, record.late_acts,
                                                                     record.deadline_misses]}
    # JSON, not pickle: loading a run directory must never run code from it (floats round-trip exactly)
    rundir.atomic_write_bytes(folder / SNAPSHOT_FILE, json.dumps(state).encode())
    _compact(folder, record, tick)  # after the state: a merged chunk never reaches past the snapshot on disk


def _write_chunk(path: Path, arrays: dict[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    rundir.atomic_write_bytes(path, buf.getvalue())


def chunk_files(folder: Path) -> list[tuple[int, Path]]:
    """(first tick, path) of every record chunk, in tick order."""
    return sorted((int(p.stem.split("-")[1]), p) for p in folder.glob("record-*.npz"))


def merge_chunks(folder: Path, record: Record, tick: int) -> None:
    """At the end of the run: every chunk before the last snapshot as one file (the snapshot still resumes)."""
    chunks = chunk_files(folder)
    if len(chunks) > 1:
        _write_chunk(chunks[0][1], record.chunk(chunks[0][0], tick))
        for _, path in chunks[1:]:
            path.unlink()


def _compact(folder: Path, record: Record, tick: int) -> None:
    """Merge the two newest chunks while they cover equally many ticks (a binary counter) and the merged one
    stays within MAX_CHUNK_TICKS, so a run of T ticks keeps at most T / MAX_CHUNK_TICKS + log2 of that many
    snapshots + 1 chunks (a 1M-tick run with the default 500: 23). The merged file replaces the older one atomically,
    then the newer is removed: a crash between the two leaves overlapping chunks of equal rows."""
    chunks = chunk_files(folder)
    while len(chunks) >= 2:
        (older, older_path), (newer, newer_path) = chunks[-2], chunks[-1]
        if newer - older != tick - newer or tick - older > MAX_CHUNK_TICKS:
            return
        _write_chunk(older_path, record.chunk(older, tick))
        newer_path.unlink()
        chunks = chunks[:-1]


def load_snapshot(out: Path, run_id: str, record: Record) -> dict | None:
    """This run's snapshot (and its record rows put back into `record`), or None (logged if unreadable)."""
    path = snapshot_dir(out) / SNAPSHOT_FILE
    try:
        state = json.loads(path.read_bytes())
        if not isinstance(state, dict) or state.get("schema") != SNAPSHOT_SCHEMA or state.get("run_id") != run_id:
            return None
        n_robots = len(state["robots"])
        state["poses"] = np.array(state["poses"], dtype=float).reshape(3, n_robots)
        state["avoiding_ticks"] = np.array(state["avoiding_ticks"], dtype=np.int64).reshape(n_robots)
        state["last_actions"] = np.array(state["last_actions"], dtype=np.int64).reshape(n_robots)
        state["violations"] = Violations(**state["violations"])
        for name in ("rng", "join_rng"):  # a malformed state fails here, not mid-resume
            world_rng(0).bit_generator.state = state[name]
        for since, chunk in chunk_files(snapshot_dir(out)):
            if since >= state["tick"]:
                continue
            with np.load(chunk, allow_pickle=False) as data:
                record.put_chunk(since, data, state["tick"])
        members, robot_ids = list(state["members"]), {int(robot): str(agent) for robot, agent in state["robot_ids"]}
        late_ticks, late_acts, deadline_misses = (int(v) for v in state["late"])
    except (OSError, ValueError, KeyError, TypeError, EOFError) as exc:
        if not isinstance(exc, FileNotFoundError):
            log.warning("world: cannot resume from %s (%s); starting the run from tick 0", path, exc)
        return None
    record.members, record.robot_ids = members, robot_ids
    record.late_ticks, record.late_acts, record.deadline_misses = late_ticks, late_acts, deadline_misses
    return state



class Record:
    """Per-tick, per-robot figures (rewards from the agents' acts) and who was a member when."""

    def __init__(self, ticks: int):
        self.ticks = ticks
        self.rewards = np.full((ticks, MEMBER_CAPACITY), np.nan)
        self.inside = np.zeros((ticks, MEMBER_CAPACITY), dtype=bool)
        self.avoiding = np.zeros((ticks, MEMBER_CAPACITY), dtype=bool)
        self.present = np.zeros((ticks, MEMBER_CAPACITY), dtype=bool)
        # every robot's pose every POSE_EVERY-th tick, float32, as the in-process engine samples them
        self.poses = np.full((-(-ticks // POSE_EVERY), 3, MEMBER_CAPACITY), np.nan, dtype=np.float32)
        self.robot_ids: dict[int, str] = {}
        self.members: list[dict] = []
        self.late_ticks = self.late_acts = self.deadline_misses = 0
        self._recent: list[float] = []

    def _fit(self, robot: int) -> None:
        while robot >= self.rewards.shape[1]:
            grow = self.rewards.shape[1]
            self.rewards = np.hstack((self.rewards, np.full((self.ticks, grow), np.nan)))
            for name in ("inside", "avoiding", "present"):
                setattr(self, name, np.hstack((getattr(self, name), np.zeros((self.ticks, grow), dtype=bool))))
            self.poses = np.concatenate((self.poses, np.full_like(self.poses[:, :, :grow], np.nan)), axis=2)

    def chunk(self, since: int, until: int) -> dict[str, np.ndarray]:
        """The rows of ticks [since, until): per-tick arrays, and the pose samples taken in those ticks."""
        first, last = -(-since // POSE_EVERY), -(-until // POSE_EVERY)
        return {**{name: getattr(self, name)[since:until] for name in TICK_ARRAYS}, "poses": self.poses[first:last]}

    def put_chunk(self, since: int, data, until: int) -> None:
        """Rows of a chunk written by chunk(since, ...) back in place (resume), none at or after `until` (the
        snapshot's tick); a chunk of version 0.2.0 has no poses."""
        width = data["rewards"].shape[1]
        self._fit(width - 1)
        rows = min(data["rewards"].shape[0], until - since)
        for name in TICK_ARRAYS:
            getattr(self, name)[since:since + rows, :width] = data[name][:rows]
        if "poses" in data:
            first, last = -(-since // POSE_EVERY), -(-(since + rows) // POSE_EVERY)
            self.poses[first:last, :, :width] = data["poses"][:last - first]

    def join(self, agent: str, robot: int, tick: int) -> None:
        self._fit(robot)
        self.robot_ids[robot] = agent
        self.members.append({"id": agent, "robot": robot, "joined_tick": tick, "left_tick": None})

    def leave(self, agent: str, tick: int) -> None:
        for member in self.members:
            if member["id"] == agent and member["left_tick"] is None:
                member["left_tick"], member["left"] = tick, "token gone"

    def finish(self, tick: int) -> None:
        for member in self.members:
            if member["left_tick"] is None:
                member["left_tick"], member["left"] = tick, "end"

    def reward(self, tick: int, robot: int, value: float | None) -> None:
        if value is not None:
            self.rewards[tick, robot] = value
            self._recent.append(value)

    def observe(self, tick: int, idx: np.ndarray, inside: np.ndarray, nearby: np.ndarray, poses: np.ndarray) -> None:
        """The members' (idx) flags of this tick; poses (3, N) of every robot, kept every POSE_EVERY-th tick."""
        self.present[tick, idx] = True
        self.inside[tick, idx] = inside
        self.avoiding[tick, idx] = nearby
        if tick % POSE_EVERY == 0:
            self._fit(poses.shape[1] - 1)
            self.poses[tick // POSE_EVERY, :, :poses.shape[1]] = poses

    def recent_mcr(self) -> float | None:
        value = float(np.mean(self._recent)) if self._recent else None
        self._recent.clear()
        return value

    def write(self, out: Path, ticks: int, world: World, wall_s: float) -> None:
        n = len(self.robot_ids)
        buf = io.BytesIO()
        np.savez(buf, **{name: array[..., :n] for name, array in self.chunk(0, ticks).items()},
                 pose_every=np.int64(POSE_EVERY))
        rundir.atomic_write_bytes(out / "world.npz", buf.getvalue())
        rundir.write_json(out / "world.json", {
            "ticks": ticks, "wall_s": round(wall_s, 3), "robot_ids": [self.robot_ids[i] for i in range(n)],
            "members": self.members, "violations": world.violations.to_dict(),
            "certificate": world.avoidance.stats.to_dict(), "late_ticks": self.late_ticks,
            "late_acts": self.late_acts, "deadline_misses": self.deadline_misses})


def load_record(out: Path) -> tuple[dict, dict[str, np.ndarray]] | None:
    """(world.json, world.npz arrays) of a run directory, or None if the world wrote none."""
    try:
        meta = json.loads((out / "world.json").read_text())
        with np.load(out / "world.npz") as data:
            return meta, {k: np.array(data[k]) for k in data.files}
    except (OSError, ValueError):
        return None
