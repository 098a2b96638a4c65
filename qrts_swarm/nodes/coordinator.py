"""The coordinator (centralised Q-RTS): every member's latest rows, Q_sw by eq. 3 on the rows that change.

    qrts-swarm coordinator --run R --out DIR --config DIR/run.json --connect tcp/127.0.0.1:PORT

Tick t: wait for `q_rows` t from every live agent listed in `tick` t (deadline), recompute the
changed Q_sw rows, publish `qsw_rows` t (always one message: the agents' barrier). A departed
agent's rows stay in Q_sw. Answers `qsw/table` (warm start of a late agent; `tick` = ticks folded
in) and checkpoints Q_sw and the member tables to <out>/coordinator.npz.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from qrts_swarm.bus import Bus, Inbox, Membership, SessionOptions, keys
from qrts_swarm.core.config import Config
from qrts_swarm.engine import rundir
from qrts_swarm.nodes.common import (DEFAULT_DEADLINE_S, POLL_S, MemberTables, NodeRuntime, WorldStarts,
                                     from_member, run_q_bound, table_digest)

log = logging.getLogger("qrts_swarm.nodes.coordinator")
CHECKPOINT_EVERY = 1000


def serve(cfg: Config, run_id: str, opts: SessionOptions, out: Path | None, *,
          deadline_s: float = DEFAULT_DEADLINE_S, checkpoint_every: int = CHECKPOINT_EVERY) -> int:
    bus = Bus.open(opts, run_id, "coordinator", keys.COORDINATOR_ID, q_bound=run_q_bound(cfg), token=False)
    node = NodeRuntime(bus, out)
    swarm = MemberTables()
    state = {"tick": 0}
    ticks = 0
    try:
        box = Inbox()
        bus.subscribe(keys.tick(run_id), "tick", box)
        bus.subscribe(keys.q_rows_all(run_id), "q_rows", box)

        def whole_table() -> dict:
            with swarm.lock:
                return {"tick": state["tick"], "owner": keys.COORDINATOR_ID, "q": swarm.view.copy()}

        bus.serve(keys.qsw_table(run_id), "table", whole_table)

        def member_table(query_key: str) -> tuple[str, dict] | None:
            """A restarted agent gets back the rows it published after its last checkpoint."""
            try:
                agent = keys.parse(query_key).node_id  # a wildcard query names no one: no reply
            except keys.BadKey:
                return None
            with swarm.lock:
                table = swarm.table_of(agent)
                if table is None:
                    return None
                return keys.qsw_member(run_id, agent), {"tick": state["tick"], "owner": agent, "q": table.copy()}

        bus.serve_each(keys.qsw_member_all(run_id), "table", member_table)
        world_starts = WorldStarts(bus)  # a restarted world replays ticks from its snapshot: count them again
        membership = Membership(bus, on_change=world_starts)
        starts_seen = world_starts.count
        restored = _from_checkpoint(bus, swarm, out)
        first_tick = True
        bus.declare_token()
        qsw_key = keys.qsw(run_id)
        bus.publisher(qsw_key)

        def save(why: str) -> None:
            if out is not None:
                with swarm.lock:
                    rundir.save_tables(out / "coordinator.npz", swarm.view, {
                        "run_id": run_id, "tick": state["tick"], "members": list(swarm.ids), "source": why},
                        q_local=swarm.members().copy(), keep_previous=True)

        stash: list[dict] = []  # q_rows of ticks not reached yet
        pending_tick: dict | None = None
        current = -1
        node.loop_started()
        while not node.stop.is_set():
            if world_starts.count != starts_seen:
                starts_seen, current, stash = world_starts.count, -1, []
            if pending_tick is None:
                item = box.get(0.25)
                if item is None:
                    continue
                message = item[1]
            else:
                message, pending_tick = pending_tick, None
            if message["kind"] == "q_rows":
                if not from_member(bus, membership, message["agent"], swarm.index):
                    continue
                if message["tick"] > current:
                    stash.append(message)
                else:  # late rows still count: folded into the next tick's refresh
                    swarm.set_rows(message["agent"], message["states"], message["values"])
                continue
            if message["tick"] <= current:
                continue
            t = current = message["tick"]
            ask = list(message["agents"]) if first_tick else [a for a in message["agents"] if a not in swarm.index]
            for agent in message["agents"]:
                swarm.add(agent)
            waiting = set(message["agents"])
            keep = []
            for rows in stash:
                if rows["tick"] <= t:
                    swarm.set_rows(rows["agent"], rows["states"], rows["values"])
                    if rows["tick"] == t:
                        waiting.discard(rows["agent"])
                else:
                    keep.append(rows)
            stash = keep
            if t > 0 and ask:  # after the stashed rows: a member's own table is newer than any row of it
                answered = _adopt(bus, swarm, ask)  # mid-run: a (re)started coordinator or a late member
                if first_tick:
                    restored["query"] = answered
            if first_tick and restored:
                log.info("coordinator: rebuilt Q_sw from %s", restored)
            first_tick = False
            deadline = time.monotonic() + deadline_s
            while waiting and not node.stop.is_set():
                item = box.get(POLL_S)
                if item is None:
                    waiting &= set(membership.ids("agent"))
                    if waiting and time.monotonic() > deadline:
                        log.warning("coordinator: tick %d: no rows from %s within %.1f s", t, sorted(waiting), deadline_s)
                        break
                    continue
                rows = item[1]
                if rows["kind"] == "tick":
                    if rows["tick"] > t:  # t + 1 is normal: agents that do not decide at t act before our rows
                        pending_tick = rows
                        if rows["tick"] > t + 1:  # the world moved on: publish what we have
                            break
                    continue
                if not from_member(bus, membership, rows["agent"], swarm.index):
                    continue
                if rows["tick"] > t:
                    stash.append(rows)
                    continue
                swarm.set_rows(rows["agent"], rows["states"], rows["values"])  # a late row still counts
                waiting.discard(rows["agent"])
            with swarm.lock:
                changed = swarm.refresh()
                state["tick"] = t + 1
            bus.put(qsw_key, "qsw_rows", tick=t, states=changed, values=swarm.view[changed], members=swarm.ids)
            ticks += 1
            if checkpoint_every and ticks % checkpoint_every == 0:
                save("periodic")
            if node.metrics_due():  # a digest and a row count are not worth taking every tick
                node.publish_metrics(t + 1, members=len(message["agents"]), rows=int(changed.size), view_tick=t,
                                     view_crc=table_digest(swarm.view),
                                     rows_filled=int((swarm.view != 0).any(axis=1).sum()))
        save("exit")
    finally:
        node.finish({"ticks": ticks, "members": list(swarm.ids)})
    return ticks


def _from_checkpoint(bus: Bus, swarm: MemberTables, out: Path | None) -> dict[str, list[str]] | None:
    """Member tables from coordinator.npz (this run's; else, logged, the previous one). Returns the sources
    found so far, to which the first tick adds the live members' own tables (`_adopt`)."""
    sources: dict[str, list[str]] = {}
    if out is not None and ((out / "coordinator.npz").exists() or rundir.previous_path(out / "coordinator.npz").exists()):
        try:
            _, meta, tables, _ = rundir.load_checkpoint(out / "coordinator.npz")
            if meta.get("run_id") == bus.run_id and tables is not None:
                for member, table in zip(meta.get("members", []), tables):
                    swarm.set_table(member, table)
                sources["checkpoint"] = list(meta.get("members", []))
        except rundir.CheckpointError as exc:
            log.warning("coordinator: %s; rebuilding from the members' tables only", exc)
    return sources


def _adopt(bus: Bus, swarm: MemberTables, agents: list[str]) -> list[str]:
    """Take the whole tables of `agents` (the members a tick lists that this process holds no current table
    of) from their `q_table` queryables; returns who answered. Asked at a tick, not at start-up: the
    tick names the members for certain, where a fresh liveliness view may still be empty."""
    if not agents:
        return []
    wanted = set(agents)
    answered = []
    for _, m in bus.get(keys.q_table_all(bus.run_id), "table", timeout=2.0):
        if m["owner"] in wanted:
            swarm.set_table(m["owner"], m["q"])
            answered.append(m["owner"])
    return sorted(answered)
