"""The coordinator (centralised Q-RTS): every member's latest rows, Q_sw by eq. 3 on the rows that change.

    qrts-swarm coordinator --run R --out DIR --config DIR/run.json --connect tcp/127.0.0.1:PORT

Tick t: wait at the barrier for `q_rows` t - delay from every live agent listed in `tick` t - delay whose
message the link model delivers (the delay of its link: `links.site_delay` gives each site its own) (core/links.py; a dropped one is ignored and never waited for), recompute
the changed Q_sw rows, publish `qsw_rows` t (always one message: the agents' barrier). A
departed agent's rows stay in Q_sw; late rows still count, folded into the next tick's refresh; the
whole tables of agents whose rows were missed are fetched again at most once per RESYNC_EVERY_S.
Answers `qsw/table` (warm start of a late agent; `tick` = ticks folded in) and `qsw/member/<id>`
(a restarted agent's rows published after its checkpoint), and checkpoints Q_sw and the member
tables to <out>/coordinator.npz.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from qrts_swarm.bus import Bus, Inbox, Membership, SessionOptions, keys
from qrts_swarm.core.config import Config
from qrts_swarm.core.links import COORDINATOR, LinkModel
from qrts_swarm.core.qrts import MemberTables
from qrts_swarm.core.sites import agent_site
from qrts_swarm.core.state import N_STATES
from qrts_swarm.core.streams import agent_index
from qrts_swarm.engine import rundir
from qrts_swarm.nodes.lockstep import DEFAULT_DEADLINE_S, Lockstep, WorldStarts
from qrts_swarm.nodes.run_config import from_member, run_q_bound
from qrts_swarm.nodes.runtime import CHECKPOINT_EVERY, NodeRuntime, table_digest
from qrts_swarm.nodes.sharing import RESYNC_EVERY_S, STALE_GRACE_S

log = logging.getLogger("qrts_swarm.nodes.coordinator")


def serve(cfg: Config, run_id: str, opts: SessionOptions, out: Path | None, *,
          deadline_s: float = DEFAULT_DEADLINE_S, checkpoint_every: int = CHECKPOINT_EVERY) -> int:
    bus = Bus.open(opts, run_id, "coordinator", keys.COORDINATOR_ID, q_bound=run_q_bound(cfg), token=False)
    node = NodeRuntime(bus, out)
    swarm = MemberTables()
    folded = {"tick": 0}  # ticks folded into Q_sw, as `qsw/table` answers
    ticks = resyncs = 0
    try:
        box = Inbox()
        # with sites, every site's tick (the first of each tick number lists the whole swarm; the others are skipped)
        bus.subscribe(keys.tick(run_id) if cfg.sites == 1 else keys.site_ticks_all(run_id), "tick", box)
        bus.subscribe(keys.q_rows_all(run_id), "q_rows", box)
        _serve_tables(bus, swarm, folded)
        world_starts = WorldStarts(bus)  # a restarted world replays ticks from its snapshot: count them again
        membership = world_starts.membership = Membership(bus, on_change=world_starts)
        restored = _from_checkpoint(bus, swarm, out)
        bus.declare_token()
        qsw_key = keys.qsw(run_id)
        bus.publisher(qsw_key)

        def save(why: str) -> None:
            if out is not None:
                with swarm.lock:
                    rundir.save_tables(out / "coordinator.npz", swarm.view, {
                        "run_id": run_id, "tick": folded["tick"], "members": list(swarm.ids), "source": why},
                        q_local=swarm.members().copy(), keep_previous=True)

        row_ticks: dict[str, np.ndarray] = {}  # agent -> the tick of each row held (-1: a whole table's)
        links = LinkModel(cfg.links, cfg.seed, cfg.sites)
        site_delays = links.delay_from(np.arange(cfg.sites), COORDINATOR)  # each site's rows to the coordinator
        delays = sorted(set(site_delays.tolist()))
        delay = delays[-1]

        def delay_of(agent: str) -> int:
            return int(site_delays[agent_site(agent, cfg.sites)])
        heard: dict[int, dict[str, bool]] = {}  # tick -> whether each listed agent's rows of it get through (a memo)

        def delivered(agent: str, tick: int) -> bool:
            if links.lossless:
                return True
            known = heard.get(tick, {}).get(agent)
            if known is None:  # a tick not listed (a late row): asked singly
                known = bool(links.delivered(agent_index(agent), COORDINATOR, "q_rows", tick)[0])
            return known

        def hear(tick: int, agents: list[str]) -> None:
            """Every listed agent's link of `tick` in one call: a message costs a look-up, not a link-model call."""
            if not links.lossless and agents:
                senders = np.fromiter((agent_index(a) for a in agents), dtype=np.int64, count=len(agents))
                heard[tick] = dict(zip(agents, links.delivered(senders, COORDINATOR, "q_rows", tick).tolist()))

        def apply(rows: dict, on_time: bool) -> bool:  # a late row still counts, unless a newer one is in
            agent = rows["agent"]
            if not delivered(agent, rows["tick"]):
                return True  # lost on its link: heard, not used
            if not from_member(bus, membership, agent, swarm.index):
                return False
            held = row_ticks.get(agent)
            if held is None:  # not setdefault: its default would be built for every message
                held = row_ticks[agent] = np.full(N_STATES, -1, dtype=np.int64)
            newer = rows["tick"] >= held[rows["states"]]  # a delayed old row must not undo a newer one
            states = rows["states"][newer]
            held[states] = rows["tick"]
            swarm.set_rows(agent, states, rows["values"][newer])
            return True

        lockstep = Lockstep(box, membership, node.stop, deadline_s, world_starts, name="coordinator", lag=delay,
                            lag_of=delay_of if len(delays) > 1 else None)
        last_resync = time.monotonic()
        grace = STALE_GRACE_S if cfg.links.staleness else None
        listed: dict[int, list[str]] = {}  # tick -> its members, for the rows of tick - delay
        first_tick = True
        node.loop_started()
        restarts = 0
        while not node.stop.is_set():
            if lockstep.restarts != restarts:  # a restarted world replays ticks: every held row may be replaced
                restarts = lockstep.restarts
                row_ticks.clear()
            if lockstep.unheard and time.monotonic() - last_resync >= RESYNC_EVERY_S:
                last_resync = time.monotonic()  # anti-entropy: the whole tables of agents whose rows were missed
                # every live member, not only the silent ones: a fault seldom takes one message alone (a delay
                # reorders, a stopped router drops queues); the members not alive are asked once they are back
                alive = (lockstep.unheard | set(swarm.ids)) & set(membership.ids("agent"))
                if alive:
                    resyncs += 1  # counted: an adopted table may hold rows the lockstep had not reached
                    log.info("coordinator: re-fetching the tables of %s (rows missed)", sorted(alive))
                lockstep.unheard -= set(_adopt(bus, swarm, sorted(alive), row_ticks))
                lockstep.unheard &= set(swarm.ids)
            message = lockstep.next_tick(apply)
            if message is None:
                continue
            t = message["tick"]
            listed[t] = message.get("swarm", message["agents"])
            hear(t, listed[t])
            listed.pop(t - delay - 1, None)
            heard.pop(t - delay - 1, None)  # a pure function's memo: a later row of that tick is asked singly
            waiting = {a for d in delays for a in listed.get(t - d, [])
                       if (len(delays) == 1 or delay_of(a) == d) and delivered(a, t - d)}
            _start_tick(bus, swarm, lockstep, message, apply, waiting, restored if first_tick else None, row_ticks)
            first_tick = False
            # slack 1: agents that do not decide at t act before our rows, so tick t + 1 may come first;
            # with staleness the agents do not wait for these rows, so a lost row is not waited for long either
            lockstep.wait(t, waiting, "agent", apply, slack=1, grace_s=grace)
            with swarm.lock:
                changed = swarm.refresh()
                folded["tick"] = t + 1
            bus.put(qsw_key, "qsw_rows", tick=t, states=changed, values=swarm.view[changed], members=swarm.ids)
            ticks += 1
            if checkpoint_every and ticks % checkpoint_every == 0:
                save("periodic")
            if node.metrics_due():  # a digest and a row count are not worth taking every tick
                node.publish_metrics(t + 1, members=len(listed[t]), rows=int(changed.size), view_tick=t,
                                     view_crc=table_digest(swarm.view),
                                     rows_filled=int((swarm.view != 0).any(axis=1).sum()))
        save("exit")
    finally:
        node.finish({"ticks": ticks, "members": list(swarm.ids), "resyncs": resyncs})
    return ticks


def _serve_tables(bus: Bus, swarm: MemberTables, folded: dict[str, int]) -> None:
    """`qsw/table` (Q_sw, for a late agent's warm start) and `qsw/member/<id>` (a restarted agent gets back the
    rows it published after its last checkpoint)."""
    run_id = bus.run_id

    def whole_table() -> dict:
        with swarm.lock:
            return {"tick": folded["tick"], "owner": keys.COORDINATOR_ID, "q": swarm.view.copy()}

    def member_table(query_key: str) -> tuple[str, dict] | None:
        try:
            agent = keys.parse(query_key).node_id  # a wildcard query names no one: no reply
        except keys.BadKey:
            return None
        with swarm.lock:
            table = swarm.table_of(agent)
            if table is None:
                return None
            return keys.qsw_member(run_id, agent), {"tick": folded["tick"], "owner": agent, "q": table.copy()}

    bus.serve(keys.qsw_table(run_id), "table", whole_table)
    bus.serve_each(keys.qsw_member_all(run_id), "table", member_table)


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


def _start_tick(bus: Bus, swarm: MemberTables, lockstep: Lockstep, message: dict, apply,
                waiting: set[str], restored: dict[str, list[str]] | None, row_ticks: dict[str, np.ndarray]) -> None:
    """Tick t begins: every listed agent is a member, the rows kept that are due at t (of t - delay) are in (ticking
    their senders off `waiting`); a member this process holds no table of (every member, on the first tick:
    `restored` is given then) is adopted whole."""
    t, members = message["tick"], message.get("swarm", message["agents"])
    newcomers = [a for a in members if restored is not None or a not in swarm.index]
    for agent in members:
        swarm.add(agent)
    lockstep.apply_kept(t, apply, waiting)
    if t > 0 and newcomers:  # after the kept rows: a member's own table is newer than any row of it
        answered = _adopt(bus, swarm, newcomers, row_ticks)  # mid-run: a (re)started coordinator or a late member
        if restored is not None:
            restored["query"] = answered
    if restored:
        log.info("coordinator: rebuilt Q_sw from %s", restored)


def _adopt(bus: Bus, swarm: MemberTables, agents: list[str], row_ticks: dict[str, np.ndarray]) -> list[str]:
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
            # rows up to the table's tick are in: older late rows lose
            row_ticks.setdefault(m["owner"], np.full(N_STATES, -1, dtype=np.int64))[:] = m["tick"] - 1
            answered.append(m["owner"])
    return sorted(answered)
