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
from qrts_swarm.nodes.common import DEFAULT_DEADLINE_S, POLL_S, MemberTables, NodeRuntime, run_q_bound

log = logging.getLogger("qrts_swarm.nodes.coordinator")
COORDINATOR_ID = "coordinator"
CHECKPOINT_EVERY = 1000


def serve(cfg: Config, run_id: str, opts: SessionOptions, out: Path | None, *,
          deadline_s: float = DEFAULT_DEADLINE_S, checkpoint_every: int = CHECKPOINT_EVERY) -> int:
    bus = Bus.open(opts, run_id, "coordinator", COORDINATOR_ID, q_bound=run_q_bound(cfg), token=False)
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
                return {"tick": state["tick"], "owner": COORDINATOR_ID, "q": swarm.view.copy()}

        bus.serve(keys.qsw_table(run_id), "table", whole_table)
        membership = Membership(bus)
        bus.declare_token()
        qsw_key = keys.qsw(run_id)
        bus.publisher(qsw_key)

        def save(why: str) -> None:
            if out is not None:
                with swarm.lock:
                    rundir.save_tables(out / "coordinator.npz", swarm.view, {
                        "run_id": run_id, "tick": state["tick"], "members": list(swarm.ids), "source": why},
                        q_local=swarm.members().copy())

        stash: list[dict] = []  # q_rows of ticks not reached yet
        pending_tick: dict | None = None
        current = -1
        while not node.stop.is_set():
            if pending_tick is None:
                item = box.get(0.25)
                if item is None:
                    continue
                message = item[1]
            else:
                message, pending_tick = pending_tick, None
            if message["kind"] == "q_rows":
                if message["tick"] > current:
                    stash.append(message)
                else:  # late rows still count: folded into the next tick's refresh
                    swarm.set_rows(message["agent"], message["states"], message["values"])
                continue
            if message["tick"] <= current:
                continue
            t = current = message["tick"]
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
                    if rows["tick"] > t:  # the world moved on: publish what we have
                        pending_tick = rows
                        break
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
            node.tick_done(t + 1, members=len(message["agents"]), rows=int(changed.size))
        save("exit")
    finally:
        node.finish({"ticks": ticks, "members": list(swarm.ids)})
    return ticks
