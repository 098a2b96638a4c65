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
STARTS_FILE = "starts.json"  # how many times the run's world started (count_start)
TICK_ARRAYS = ("rewards", "inside", "avoiding", "present")  # the record's per-tick, per-robot arrays
MAX_CHUNK_TICKS = 65_536  # no merge beyond: a merge is a pause of the loop, so it stays a few MB
BLOCK_TICKS = 400 * POSE_EVERY  # the record grows by blocks of this many ticks (whole pose samples), never the run
RECORD_ARRAYS = TICK_ARRAYS + ("poses",)  # poses: every robot's pose every POSE_EVERY-th tick, float32, as in process
_FILL = {"rewards": (np.float64, np.nan), "inside": (bool, False), "avoiding": (bool, False), "present": (bool, False),
         "poses": (np.float32, np.nan)}  # dtype and value of a row never written


def _per_block(name: str) -> int:
    return BLOCK_TICKS // POSE_EVERY if name == "poses" else BLOCK_TICKS


def _blank(name: str, rows: int, width: int) -> np.ndarray:
    dtype, fill = _FILL[name]
    return np.full((rows, 3, width) if name == "poses" else (rows, width), fill, dtype=dtype)


def _widen(name: str, array: np.ndarray, width: int) -> np.ndarray:
    """`array` with robot columns up to `width`, the new ones blank (itself if wide enough)."""
    if array.shape[-1] >= width:
        return array
    wide = _blank(name, len(array), width)
    wide[..., :array.shape[-1]] = array
    return wide


def snapshot_dir(out: Path) -> Path:
    return out / "world"


def site_out(out: Path | None, site: int, sites: int) -> Path | None:
    """Where site `site`'s world keeps its record and snapshots: the run directory itself when the run has one
    site (as before sites), else <out>/site-<site>/."""
    return out if out is None or sites == 1 else out / f"site-{site}"


def count_start(out: Path | None, run_id: str) -> int:
    """This world's start number in the run (0: the first), counted in <out>/world/starts.json before the world
    ticks: a restarted world counts its ticks from its snapshot again, so (start, tick) orders the whole run
    where the tick alone does not. Without a run directory a world cannot resume: always 0."""
    if out is None:
        return 0
    path = snapshot_dir(out) / STARTS_FILE
    before = 0
    try:
        state = json.loads(path.read_bytes())
        before = int(state["starts"]) if state.get("run_id") == run_id else 0
    except FileNotFoundError:
        pass
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:  # written atomically: not expected
        log.warning("world: cannot read %s (%s); counting this start as the first", path, exc)
    path.parent.mkdir(parents=True, exist_ok=True)
    rundir.atomic_write_bytes(path, json.dumps({"run_id": run_id, "starts": before + 1}).encode())
    return before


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
                                                                     record.deadline_misses],
             "started_at": record.started_at}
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
        started_at = None if state.get("started_at") is None else float(state["started_at"])  # older snapshots have none
    except (OSError, ValueError, KeyError, TypeError, EOFError) as exc:
        if not isinstance(exc, FileNotFoundError):
            log.warning("world: cannot resume from %s (%s); starting the run from tick 0", path, exc)
        return None
    record.members, record.robot_ids = members, robot_ids
    record.late_ticks, record.late_acts, record.deadline_misses = late_ticks, late_acts, deadline_misses
    record.started_at = started_at
    return state


class Record:
    """Per-tick, per-robot figures (rewards from the agents' acts) and who was a member when. It holds the ticks
    written so far, in blocks of BLOCK_TICKS, and any number of robots (columns double from MEMBER_CAPACITY), so
    memory follows the ticks run x the robots seen; rows never written read as NaN / False, as before."""

    def __init__(self):
        self.width = MEMBER_CAPACITY  # robot columns of every row handed out; doubles when a robot needs more
        self._blocks: list[dict[str, np.ndarray]] = []  # BLOCK_TICKS ticks of rows each, made when first written
        self.robot_ids: dict[int, str] = {}
        self.members: list[dict] = []
        self.late_ticks = self.late_acts = self.deadline_misses = 0
        self.started_at: float | None = None  # Unix time of the run's first tick, kept across world restarts
        self._recent: list[float] = []

    def _fit(self, robot: int) -> None:
        while robot >= self.width:  # no copy here: a block is widened when next written, padded when read
            self.width *= 2

    def _block(self, b: int) -> dict[str, np.ndarray]:
        """Block b, to be written: made if new, widened to the record's width if narrower."""
        while len(self._blocks) <= b:
            self._blocks.append({name: _blank(name, _per_block(name), self.width) for name in RECORD_ARRAYS})
        block = self._blocks[b]
        if block["rewards"].shape[1] < self.width:
            block = self._blocks[b] = {name: _widen(name, array, self.width) for name, array in block.items()}
        return block

    def _span(self, name: str, start: int, stop: int) -> np.ndarray:
        """Rows [start, stop) of `name` (ticks; pose samples for "poses"), at the record's width."""
        per = _per_block(name)
        parts = [_widen(name, self._blocks[b][name][max(start - b * per, 0):stop - b * per], self.width)
                 if b < len(self._blocks) else _blank(name, min(stop, (b + 1) * per) - max(start, b * per), self.width)
                 for b in range(start // per, -(-stop // per))]
        return np.concatenate(parts) if parts else _blank(name, 0, self.width)

    def _put_span(self, name: str, start: int, values: np.ndarray) -> None:
        """`values` as rows start, start + 1, ... of `name`, in its first values.shape[-1] robot columns."""
        per, stop = _per_block(name), start + len(values)
        for b in range(start // per, -(-stop // per)):
            lo, hi = max(start, b * per), min(stop, (b + 1) * per)
            self._block(b)[name][lo - b * per:hi - b * per, ..., :values.shape[-1]] = values[lo - start:hi - start]

    def chunk(self, since: int, until: int) -> dict[str, np.ndarray]:
        """The rows of ticks [since, until): per-tick arrays, and the pose samples taken in those ticks."""
        first, last = -(-since // POSE_EVERY), -(-until // POSE_EVERY)
        return {**{name: self._span(name, since, until) for name in TICK_ARRAYS}, "poses": self._span("poses", first, last)}

    def put_chunk(self, since: int, data, until: int) -> None:
        """Rows of a chunk written by chunk(since, ...) back in place (resume), none at or after `until` (the
        snapshot's tick); a chunk of version 0.2.0 has no poses."""
        self._fit(data["rewards"].shape[1] - 1)
        rows = min(data["rewards"].shape[0], until - since)
        for name in TICK_ARRAYS:
            self._put_span(name, since, data[name][:rows])
        if "poses" in data:
            first, last = -(-since // POSE_EVERY), -(-(since + rows) // POSE_EVERY)
            self._put_span("poses", first, data["poses"][:last - first])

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
            self._block(tick // BLOCK_TICKS)["rewards"][tick % BLOCK_TICKS, robot] = value
            self._recent.append(value)

    def observe(self, tick: int, idx: np.ndarray, inside: np.ndarray, nearby: np.ndarray, poses: np.ndarray) -> None:
        """The members' (idx) flags of this tick; poses (3, N) of every robot, kept every POSE_EVERY-th tick."""
        if tick % POSE_EVERY == 0:
            self._fit(poses.shape[1] - 1)
        block, row = self._block(tick // BLOCK_TICKS), tick % BLOCK_TICKS
        block["present"][row, idx] = True
        block["inside"][row, idx] = inside
        block["avoiding"][row, idx] = nearby
        if tick % POSE_EVERY == 0:
            block["poses"][row // POSE_EVERY, :, :poses.shape[1]] = poses

    def recent_mcr(self) -> float | None:
        value = float(np.mean(self._recent)) if self._recent else None
        self._recent.clear()
        return value

    def files(self, ticks: int, violations: dict, certificate: dict, wall_s: float | None) -> tuple[dict, dict]:
        """world.json's fields and world.npz's arrays of the record's ticks [0, ticks) (wall_s None: unknown)."""
        n = len(self.robot_ids)
        arrays = {name: array[..., :n] for name, array in self.chunk(0, ticks).items()}
        meta = {"ticks": ticks, **({} if wall_s is None else {"wall_s": round(wall_s, 3)}),
                "robot_ids": [self.robot_ids[i] for i in range(n)], "members": self.members, "violations": violations,
                "certificate": certificate, "late_ticks": self.late_ticks, "late_acts": self.late_acts,
                "deadline_misses": self.deadline_misses}
        return meta, {**arrays, "pose_every": np.int64(POSE_EVERY)}

    def write(self, out: Path, ticks: int, world: World, wall_s: float) -> None:
        meta, arrays = self.files(ticks, world.violations.to_dict(), world.avoidance.stats.to_dict(), wall_s)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        rundir.atomic_write_bytes(out / "world.npz", buf.getvalue())
        rundir.write_json(out / "world.json", meta)


def load_record(out: Path, run_id: str) -> tuple[dict, dict[str, np.ndarray]] | None:
    """The run's record as (world.json fields, world.npz arrays), meta "record" saying whence: "world", the files
    a world wrote when its loop ended; else "snapshot", the durable record up to the last snapshot tick (no
    world ended its loop after it: one was killed, or stopped while starting again); None if there is neither."""
    final = _load_final(out)
    if final is not None and final[0]["ticks"] >= _snapshot_tick(out, run_id):
        return final
    record = Record()
    state = load_snapshot(out, run_id, record)
    if state is None:
        return final
    record.finish(state["tick"])
    meta, arrays = record.files(state["tick"], state["violations"].to_dict(), {}, None)
    return {**meta, "record": "snapshot"}, arrays


def load_site_records(out: Path, run_id: str, sites: int) -> tuple[dict, dict[str, np.ndarray]] | None:
    """Every site's record (load_record of <out>/site-<s>/) as one over all robots, site after site: the ticks of
    the longest, a shorter one's rows blank (absent); counters summed; "record" is "world" if every site's is."""
    if sites == 1:
        return load_record(out, run_id)
    parts = [part for s in range(sites) if (part := load_record(site_out(out, s, sites), run_id)) is not None]
    if not parts:
        return None
    ticks = max(meta["ticks"] for meta, _ in parts)
    samples = max((arrays["poses"].shape[0] for _, arrays in parts if "poses" in arrays), default=0)
    joined: dict[str, list[np.ndarray]] = {name: [] for name in RECORD_ARRAYS}
    for meta, arrays in parts:
        width = len(meta["robot_ids"])
        for name in RECORD_ARRAYS:
            rows = samples if name == "poses" else ticks
            array = _blank(name, rows, width)
            if name in arrays:
                array[:len(arrays[name])] = arrays[name][:rows]
            joined[name].append(array)
    meta = {"ticks": ticks, "robot_ids": [a for m, _ in parts for a in m["robot_ids"]],
            "members": [member for m, _ in parts for member in m["members"]],
            "record": "world" if all(m["record"] == "world" for m, _ in parts) else "snapshot",
            **{name: _summed([m.get(name, {}) for m, _ in parts]) for name in ("violations", "certificate")},
            **{name: sum(m.get(name, 0) for m, _ in parts) for name in ("late_ticks", "late_acts", "deadline_misses")}}
    walls = [m["wall_s"] for m, _ in parts if "wall_s" in m]
    if walls:
        meta["wall_s"] = max(walls)
    arrays = {name: np.concatenate(joined[name], axis=-1) for name in RECORD_ARRAYS}
    return meta, {**arrays, "pose_every": np.int64(POSE_EVERY)}


def _summed(counts: list[dict]) -> dict:
    """Counter dicts (violations, certificate outcomes) added key by key."""
    total: dict = {}
    for count in counts:
        for key, value in count.items():
            total[key] = total.get(key, 0) + value
    return total


def _load_final(out: Path) -> tuple[dict, dict[str, np.ndarray]] | None:
    try:
        meta = json.loads((out / "world.json").read_text())
        meta["ticks"] = int(meta["ticks"])
        with np.load(out / "world.npz") as data:
            return {**meta, "record": "world"}, {k: np.array(data[k]) for k in data.files}
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _snapshot_tick(out: Path, run_id: str) -> int:
    """The tick of this run's snapshot on disk, 0 if none (it is read whole, and checked, only when needed)."""
    try:
        state = json.loads((snapshot_dir(out) / SNAPSHOT_FILE).read_bytes())
        return int(state["tick"]) if isinstance(state, dict) and state.get("run_id") == run_id else 0
    except (OSError, ValueError, KeyError, TypeError):
        return 0
