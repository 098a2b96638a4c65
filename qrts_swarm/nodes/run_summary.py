"""The end of a bus run: every table by query (else the checkpoints), the world's record, the nodes' bus
stats -> summary.json and the run directory, through engine.run.summarize / write_results like the
in-process engine."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from qrts_swarm.bus import Bus, keys
from qrts_swarm.core.config import Config
from qrts_swarm.core.qrts import swarm_aggregate
from qrts_swarm.core.state import N_ACTIONS, N_STATES
from qrts_swarm.core.streams import agent_index
from qrts_swarm.core.sites import agent_site
from qrts_swarm.engine import rundir
from qrts_swarm.engine.run import summarize, write_results
from qrts_swarm.engine.train import TrainResult
from qrts_swarm.nodes.agent import checkpoint_path
from qrts_swarm.nodes.world_record import load_site_records


def collect_tables(bus: Bus, cfg: Config) -> dict[str, Any]:
    """Every live agent's Q_i and the coordinator's Q_sw, by query."""
    agents = {m["owner"]: np.array(m["q"]) for _, m in bus.get(keys.q_table_all(bus.run_id), "table", timeout=3.0)}
    q_swarm = None
    if cfg.aggregation == "coordinator":
        replies = bus.get(keys.qsw_table(bus.run_id), "table", timeout=3.0)
        q_swarm = np.array(replies[0][1]["q"]) if replies else None
    return {"agents": agents, "q_swarm": q_swarm}


def write_run(cfg: Config, out: Path, run_id: str, endpoint: str, tables: dict[str, Any], wall_s: float,
           interrupted: bool, faults: list[dict[str, Any]] | None = None,
           supervision: dict[str, Any] | None = None) -> dict:
    """summary.json and the run directory of a bus run, from the world's record of the whole run (world.json, else
    the durable record of its snapshots: nodes/world_record.load_record; with sites, every site's, joined); `supervision`'s keys (the launcher's
    crashes, restarts, status, failure) go into the summary as given, its "status" over the computed one."""
    record = load_site_records(out, run_id, cfg.sites)
    meta, arrays = record if record is not None else ({"ticks": 0, "robot_ids": [], "members": [], "record": None}, {})
    ids = sorted(set(meta["robot_ids"]) | set(tables["agents"]), key=agent_index)
    q_local, table_source = [], {}
    for agent in ids:  # queried, else the agent's last checkpoint, else zeros
        if agent in tables["agents"]:
            q_local.append(tables["agents"][agent]); table_source[agent] = "query"
            continue
        try:
            q_local.append(rundir.load_checkpoint(checkpoint_path(out, agent))[0]); table_source[agent] = "checkpoint"
        except rundir.CheckpointError:
            q_local.append(np.zeros((N_STATES, N_ACTIONS))); table_source[agent] = "none"
    q_local = np.array(q_local).reshape(len(ids), N_STATES, N_ACTIONS)
    q_swarm = tables["q_swarm"]
    if q_swarm is None and cfg.aggregation == "coordinator" and (out / "coordinator.npz").exists():
        try:
            q_swarm = rundir.load_checkpoint(out / "coordinator.npz")[0]
        except rundir.CheckpointError:
            q_swarm = None
    global_table = swarm_aggregate(q_local) if len(ids) else np.zeros((N_STATES, N_ACTIONS))
    if q_swarm is None:  # p2p / independent: eq. 3 over every member's final table, as the engine hashes
        q_swarm = global_table
    ticks = int(meta["ticks"])
    columns = [ids.index(a) for a in meta["robot_ids"]]
    rewards, inside, avoiding = _per_agent(arrays, ticks, len(ids), columns)
    pose_samples, pose_every = _poses_by_agent(arrays, len(ids), columns)
    result = TrainResult(config=cfg, q_local=q_local, q_swarm=q_swarm, rewards=rewards, inside=inside,
                         avoiding=avoiding, violations=meta.get("violations", {}),
                         certificate=meta.get("certificate", {}), wall_s=meta.get("wall_s", wall_s), ticks=ticks,
                         pose_samples=pose_samples, pose_every=pose_every,
                         site=np.array([agent_site(a, cfg.sites) for a in ids], dtype=np.int64) if cfg.sites > 1 else None)
    summary = summarize(result, run_id=run_id, engine="bus", members=meta["members"], bus=_bus_stats(out),
                        faults=faults, interrupted=interrupted)
    summary.update(record=meta["record"], launcher_wall_s=round(wall_s, 3), endpoint=endpoint, agent_ids=ids, table_source=table_source,
                   q_swarm_matches_members=bool(np.array_equal(q_swarm, global_table)),
                   late_ticks=meta.get("late_ticks", 0), deadline_misses=meta.get("deadline_misses", 0))
    summary.update(supervision or {})  # the launcher's crashes, restarts and failure (nodes/supervisor.py)
    write_results(out, result, summary)
    return summary


def _poses_by_agent(arrays: dict[str, np.ndarray], n: int, columns: list[int]) -> tuple[np.ndarray | None, int]:
    """The world's pose samples (P, 3, robots) as (P, 3, agents) float32, NaN where an agent had no robot,
    and their interval; (None, 0) for a record without poses."""
    if "poses" not in arrays:
        return None, 0
    poses = np.full(arrays["poses"].shape[:2] + (n,), np.nan, dtype=np.float32)
    for robot, column in enumerate(columns):
        poses[:, :, column] = arrays["poses"][:, :, robot]
    return poses, int(arrays["pose_every"])


def _per_agent(arrays: dict[str, np.ndarray], ticks: int, n: int, columns: list[int]):
    """(T, A) rewards / inside / avoiding by agent. A tick an agent was absent counts as the mean of the
    agents present then, so MCR (a mean over axis 1) and SRP are over the agents present."""
    rewards, inside, avoiding = np.zeros((ticks, n)), np.zeros((ticks, n)), np.zeros((ticks, n), dtype=bool)
    if not ticks or not arrays:
        return rewards, inside.astype(bool), avoiding
    present = arrays["present"] & np.isfinite(arrays["rewards"])
    count = np.maximum(present.sum(axis=1), 1)
    mean_reward = np.where(present, arrays["rewards"], 0.0).sum(axis=1) / count
    mean_inside = np.where(present, arrays["inside"], False).sum(axis=1) / count
    rewards[:] = mean_reward[:, None]
    inside[:] = mean_inside[:, None]
    for robot, column in enumerate(columns):
        rewards[present[:, robot], column] = arrays["rewards"][present[:, robot], robot]
        inside[present[:, robot], column] = arrays["inside"][present[:, robot], robot]
        avoiding[:, column] = arrays["avoiding"][:, robot]
    if present.all():
        inside = inside.astype(bool)
    return rewards, inside, avoiding


def _bus_stats(out: Path) -> dict[str, Any]:
    """Messages and bytes by kind (sent, received), rejections by reason, summed over the nodes' stats files."""
    total: dict[str, Any] = {"out": {}, "in": {}, "rejected": {}, "nodes": {}}
    for path in sorted((out / "nodes").glob("*.json")):
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        stats = record.get("stats", {})
        total["nodes"][path.stem] = {d: sum(v["messages"] for v in stats.get(d, {}).values()) for d in ("in", "out")}
        for direction in ("out", "in"):
            for kind, figures in stats.get(direction, {}).items():
                entry = total[direction].setdefault(kind, {"messages": 0, "bytes": 0})
                entry["messages"] += figures["messages"]
                entry["bytes"] += figures["bytes"]
        for reason, count in stats.get("rejected", {}).items():
            total["rejected"][reason] = total["rejected"].get(reason, 0) + count
    return total
