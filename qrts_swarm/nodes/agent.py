"""One agent: owns Q_i, learns from the world's ticks, shares the rows it changes, acts.

    qrts-swarm agent --run R --id a5 --connect tcp/127.0.0.1:PORT [--out DIR] [--config FILE]

One tick t, as engine.train does it for every agent at once:
  observe (eq. 2 update with the current Q_sw view) -> `q_rows` t (always one message: the barrier)
  -> coordinator: wait for `qsw_rows` t and apply it | p2p: wait for every live listed peer's
  `q_rows` t and recompute the changed rows of the own view (eq. 3) | independent: no wait
  -> decide -> `act` t (with the recorded reward). A learner that does not decide at t (holding its
  action, or avoiding) does not read the view there: it sends `act` t before that wait, not after.
Missed row messages (a barrier deadline, a fault, a hang): at most once per RESYNC_EVERY_S the agent
re-fetches by query what it missed (Q_sw, or the peers' tables), never otherwise, so a fault-free
lockstep run is unchanged. Metrics carry a digest of the view (view_crc at view_tick, every
DIGEST_EVERY ticks, the same ticks in every agent) for monitors to compare.
Without --config the agent waits (logging) until a world answers on the `config` key.
Start: Q_i from <out>/agents/<id>.npz if it belongs to this run, else the swarm table (coordinator:
`qsw/table`; p2p: eq. 3 over the peers' `q/<peer>/table`), else zeros. Checkpoints every
--checkpoint-every ticks and at exit.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from qrts_swarm.bus import Bus, Inbox, Membership, SessionOptions, keys
from qrts_swarm.core.config import Config
from qrts_swarm.core.learner import Learners
from qrts_swarm.core.qrts import swarm_aggregate
from qrts_swarm.engine import rundir
from qrts_swarm.nodes.common import (DEFAULT_DEADLINE_S, POLL_S, MemberTables, NodeRuntime, agent_index,
                                     WorldStarts, fetch_config, from_member, run_q_bound, table_digest)

log = logging.getLogger("qrts_swarm.nodes.agent")
CHECKPOINT_EVERY = 1000
START_WAIT_S = 10.0  # for the world's / coordinator's token before the warm-start queries (then go on anyway)
NO_ROWS = np.zeros(0, dtype=np.int64)
DIGEST_EVERY = 50  # ticks: agents' view digests are taken at the same ticks, so a monitor can compare them
RESYNC_EVERY_S = 1.0  # p2p anti-entropy: how often peers whose rows were missed are re-queried


def checkpoint_path(out: Path, agent_id: str) -> Path:
    return out / "agents" / f"{agent_id}.npz"


def serve(cfg: Config | None, run_id: str, agent_id: str, opts: SessionOptions, out: Path | None, *,
          deadline_s: float = DEFAULT_DEADLINE_S, checkpoint_every: int = CHECKPOINT_EVERY) -> int:
    """Run until SIGINT/SIGTERM; returns the ticks this agent took part in."""
    bus = Bus.open(opts, run_id, "agent", agent_id, token=False)
    node = NodeRuntime(bus, out)
    ticks_done = 0
    try:
        world_starts = WorldStarts(bus)
        membership = Membership(bus, on_change=world_starts)
        # Tokens are declared after queryables: once the world's (and coordinator's) token is seen,
        # the config and qsw/table queries reach them (a get sent before that finds nobody).
        membership.wait_for("world", 1, timeout=START_WAIT_S)
        if cfg is None:
            cfg = _config_from_world(bus, membership, node, agent_id)
            if cfg is None:  # stopped while waiting
                return 0
        bus.q_bound = run_q_bound(cfg)
        mode = cfg.aggregation
        box = Inbox()
        bus.subscribe(keys.tick(run_id), "tick", box)
        if mode == "coordinator":
            bus.subscribe(keys.qsw(run_id), "qsw_rows", box)
        elif mode == "p2p":
            bus.subscribe(keys.q_rows_all(run_id), "q_rows", box)
        if mode == "coordinator":
            membership.wait_for("coordinator", 1, timeout=START_WAIT_S)

        q_init, source, table_tick, q_swarm, peers = _warm_start(bus, cfg, agent_id, out)
        learners = Learners(cfg, [agent_index(agent_id)], cfg.seed, q_init=q_init)
        q_own = learners.q_local[0]
        state = {"tick": table_tick}
        bus.serve(keys.q_table(run_id, agent_id), "table",
                  lambda: {"tick": state["tick"], "owner": agent_id, "q": q_own.copy()})
        if mode == "coordinator":
            view = np.array(q_swarm if q_swarm is not None else learners.q_local[0])
            swarm = None
        elif mode == "p2p":
            swarm = MemberTables()
            for peer, table in peers.items():
                swarm.add(peer, table)
            swarm.add(agent_id, q_own)
            view = swarm.view
        else:
            swarm, view = None, learners.q_local  # Q' = Q_i: plain Q-learning
        bus.declare_token()

        def save(tick: int, why: str) -> None:
            if out is not None:
                rundir.save_tables(checkpoint_path(out, agent_id), q_own,
                                   {"run_id": run_id, "id": agent_id, "tick": tick, "source": why}, keep_previous=True)

        save(table_tick, source)
        log.info("%s: started from %s (tick %d), aggregation %s", agent_id, source, table_tick, mode)
        act_key, rows_key = keys.act(run_id, agent_id), keys.q_rows(run_id, agent_id)
        bus.publisher(act_key), bus.publisher(rows_key)
        loop = _Loop(box, membership, node, agent_id, deadline_s, world_starts)
        episode = None
        digest = {"view_tick": table_tick, "view_crc": table_digest(view)}
        last_resync = time.monotonic()

        def figures() -> dict:
            return dict(reward=float(learners.rewards[0]), late=loop.late, missed=loop.missed,
                        rows_filled=int(np.count_nonzero(np.any(view.reshape(-1, 3) != 0, axis=1))), resyncs=loop.resyncs, **digest)

        node.loop_started()
        while not node.stop.is_set():
            if mode != "independent" and loop.unheard and time.monotonic() - last_resync >= RESYNC_EVERY_S:
                last_resync = time.monotonic()
                _resync(bus, swarm, view, loop, agent_id)
            message = loop.next_tick()
            if message is None:
                if loop.idle:  # no tick for a while (run over, world gone): keep the view and metrics fresh
                    crc = table_digest(view)
                    if (digest["view_tick"], digest["view_crc"]) != (state["tick"], crc):  # e.g. rows re-synced
                        digest.update(view_tick=state["tick"], view_crc=crc)
                        node.publish_metrics(state["tick"], **figures())
                    node.tick_done(state["tick"], **figures())
                continue
            t = message["tick"]
            try:
                me = message["agents"].index(agent_id)
            except ValueError:
                continue  # not (yet) in the lockstep
            if message["episode"] != episode:
                learners.reset_episode()
                episode = message["episode"]
            in_range = message["in_range"][me] if "in_range" in message else None
            members = message["agents"]

            def apply(m: dict) -> None:  # a row message of this tick or an older one
                if m["kind"] == "qsw_rows":
                    view[m["states"]] = m["values"]
                elif m["agent"] != agent_id and (in_range is None or _in_range(in_range, members, m["agent"])):
                    if not from_member(bus, membership, m["agent"], members, swarm.index):
                        return
                    swarm.set_rows(m["agent"], m["states"], m["values"])

            loop.apply_stashed(t - 1, apply)
            if swarm is not None:
                swarm.refresh()
            sl = slice(me, me + 1)
            changed = learners.observe(message["distances"][sl], message["inside"][sl], message["nearby"][sl], view)
            states = NO_ROWS if changed[0] < 0 else changed
            bus.put(rows_key, "q_rows", tick=t, agent=agent_id, states=states, values=q_own[states])
            if mode == "p2p":
                swarm.set_rows(agent_id, states, q_own[states])

            def barrier(acted: bool) -> None:  # every row message of tick t in: the view is the engine's after t
                if mode == "coordinator":
                    loop.barrier(t, {keys.COORDINATOR_ID}, "coordinator", apply, lambda m: keys.COORDINATOR_ID, acted)
                elif mode == "p2p":
                    loop.barrier(t, set(members) - {agent_id}, "agent", apply, lambda m: m["agent"], acted)
                    swarm.refresh()

            # Only a deciding learner reads the view in decide(): one that holds or avoids acts first and
            # takes the rows after (before its next observe), so the world steps while they travel.
            acts_first = not learners.deciding[0]
            if not acts_first:
                barrier(acted=False)
            actions = learners.decide(view, message["training"])
            bus.put(act_key, "act", tick=t, agent=agent_id, action=int(actions[0]),
                    reward=float(learners.rewards[0]))
            if acts_first:
                barrier(acted=True)
            ticks_done += 1
            state["tick"] = t + 1
            if checkpoint_every and ticks_done % checkpoint_every == 0:
                save(t + 1, "periodic")
            epsilon = cfg.learning.epsilon if message["training"] else cfg.learning.eval_epsilon
            if t % DIGEST_EVERY == 0:  # every agent publishes at the same ticks: views comparable by a monitor
                digest.update(view_tick=t, view_crc=table_digest(view))
                node.publish_metrics(t + 1, epsilon=epsilon, **figures())
            elif node.metrics_due():
                node.publish_metrics(t + 1, epsilon=epsilon, **figures())
        save(state["tick"], "exit")
    finally:
        node.finish({"ticks": ticks_done})
    return ticks_done


def _in_range(in_range_row: np.ndarray, members: list[str], sender: str) -> bool:
    try:
        return bool(in_range_row[members.index(sender)])
    except ValueError:
        return False


def _config_from_world(bus: Bus, membership: Membership, node: NodeRuntime, agent_id: str) -> Config | None:
    """The run's Config from the world's config queryable, waiting until one answers (on another host the
    world, or the routers' link to it, may come up later); None only if the agent is stopped first."""
    while not node.stop.is_set():
        cfg = fetch_config(bus)
        if cfg is not None:
            return cfg
        log.warning("%s: no world answered on %s yet; waiting (or pass --config)", agent_id, keys.config(bus.run_id))
        membership.wait_for("world", 1, timeout=START_WAIT_S)
    return None


def _warm_start(bus: Bus, cfg: Config, agent_id: str, out: Path | None):
    """(q_init (S, 3) or None, source, tick, coordinator's Q_sw or None, peers' tables {id: (S, 3)})."""
    run_id = bus.run_id
    q_swarm, swarm_tick = None, 0
    if cfg.aggregation == "coordinator":
        replies = bus.get(keys.qsw_table(run_id), "table", timeout=2.0)
        if replies:
            q_swarm, swarm_tick = np.array(replies[0][1]["q"]), replies[0][1]["tick"]
    peers = _peer_tables(bus, agent_id, cfg)
    if out is not None and (checkpoint_path(out, agent_id).exists()
                            or rundir.previous_path(checkpoint_path(out, agent_id)).exists()):
        try:  # the current checkpoint, else (logged) the previous one
            q, meta, _, _ = rundir.load_checkpoint(checkpoint_path(out, agent_id))
            if meta.get("run_id") == run_id:
                tick = int(meta.get("tick", 0))
                if cfg.aggregation == "coordinator":
                    q = _catch_up(bus, agent_id, q, tick)
                return q, "checkpoint", tick, q_swarm, peers
            log.info("%s: %s is from run %s, not this one; not resuming", agent_id,
                     checkpoint_path(out, agent_id), meta.get("run_id"))
        except rundir.CheckpointError as exc:
            log.warning("%s: %s; starting from the swarm table", agent_id, exc)
    if q_swarm is not None:
        return q_swarm, "swarm", swarm_tick, q_swarm, peers
    if peers:
        return swarm_aggregate(np.stack(list(peers.values()))), "peers", 0, None, peers
    return None, "zeros", 0, None, peers


def _catch_up(bus: Bus, agent_id: str, q_checkpoint: np.ndarray, checkpoint_tick: int) -> np.ndarray:
    """The checkpoint, or the coordinator's newer copy of this agent's table: after a kill -9 the rows
    published since the last checkpoint live on in the coordinator, and the agent takes them back."""
    replies = bus.get(keys.qsw_member(bus.run_id, agent_id), "table", timeout=1.0)
    if not replies or replies[0][1]["tick"] < checkpoint_tick:
        return q_checkpoint
    q_copy = np.array(replies[0][1]["q"])
    rows = int(np.any(q_copy != q_checkpoint, axis=1).sum())
    if rows:
        log.info("%s: took back %d row(s) published after the checkpoint of tick %d", agent_id, rows, checkpoint_tick)
    return q_copy


def _resync(bus: Bus, swarm: MemberTables | None, view: np.ndarray, loop: "_Loop", agent_id: str) -> None:
    """Anti-entropy after a missed row message: coordinator mode, the whole Q_sw again (`qsw/table`);
    p2p, the whole tables of the peers whose rows were missed (the rows that follow keep them current)."""
    loop.resyncs += 1
    if swarm is None:
        replies = bus.get(keys.qsw_table(bus.run_id), "table", timeout=0.5)
        if replies:
            view[:] = replies[0][1]["q"]
            loop.unheard.clear()
        return
    for _, m in bus.get(keys.q_table_all(bus.run_id), "table", timeout=0.5):
        if m["owner"] in loop.unheard and m["owner"] != agent_id:
            swarm.set_table(m["owner"], m["q"])
            loop.unheard.discard(m["owner"])
    loop.unheard &= set(loop.membership.ids("agent"))  # a departed peer has nothing more to send
    swarm.refresh()


def _peer_tables(bus: Bus, agent_id: str, cfg: Config) -> dict[str, np.ndarray]:
    if cfg.aggregation != "p2p":
        return {}
    replies = bus.get(keys.q_table_all(bus.run_id), "table", timeout=2.0)
    return {m["owner"]: np.array(m["q"]) for _, m in replies if m["owner"] != agent_id}


class _Loop:
    """The agent's inbox: ticks in order, row messages of a tick not yet reached kept aside."""

    def __init__(self, box: Inbox, membership: Membership, node: NodeRuntime, agent_id: str, deadline_s: float,
                 world_starts: WorldStarts):
        self.box, self.membership, self.node = box, membership, node
        self.agent_id, self.deadline_s = agent_id, deadline_s
        self.current = -1
        self.stash: list[dict] = []  # row messages of future ticks
        self.next: dict | None = None  # a tick that arrived while waiting at a barrier
        self.late = self.missed = self.resyncs = 0
        self.unheard: set[str] = set()  # peers with a row message missed (p2p: re-synced by query)
        self.idle = False  # the last wait saw no message
        self._world_starts, self._starts_seen = world_starts, world_starts.count

    def next_tick(self) -> dict | None:
        if self._world_starts.count != self._starts_seen:  # a restarted world counts from its snapshot again
            self._starts_seen = self._world_starts.count
            self.current, self.stash = -1, []
        if self.next is not None:
            message, self.next = self.next, None
        else:
            item = self.box.get(0.25)
            self.idle = item is None
            if item is None:
                return None
            message = item[1]
        if message["kind"] != "tick":
            self.stash.append(message)
            return None
        if message["tick"] <= self.current:
            return None
        self.current = message["tick"]
        return message

    def apply_stashed(self, upto: int, apply) -> None:
        keep = []
        for message in self.stash:
            if message["tick"] <= upto:
                apply(message)
            else:
                keep.append(message)
        self.stash = keep

    def barrier(self, tick: int, senders: set[str], role: str, apply, sender_of, acted: bool = False) -> None:
        """Apply row messages until every live sender's message of `tick` is in (or deadline / newer tick).
        `acted`: this agent's act of `tick` is out, so tick + 1 may come first (kept for next_tick)."""
        keep = []
        for message in self.stash:
            if message["tick"] <= tick:
                apply(message)
                if message["tick"] == tick:
                    senders.discard(sender_of(message))
            else:
                keep.append(message)
        self.stash = keep
        deadline = time.monotonic() + self.deadline_s
        while senders and not self.node.stop.is_set():
            item = self.box.get(POLL_S)
            if item is None:
                senders &= set(self.membership.ids(role))
                if time.monotonic() > deadline:
                    self.missed += 1
                    self.unheard |= senders
                    return
                continue
            message = item[1]
            if message["kind"] == "tick":
                if message["tick"] > tick:
                    self.next = message
                    if message["tick"] > tick + acted:  # the world moved on without us
                        self.missed += 1
                        self.unheard |= senders
                        return
                continue
            if message["tick"] > tick:
                self.stash.append(message)
                continue
            apply(message)
            if message["tick"] == tick:
                senders.discard(sender_of(message))
            else:
                self.late += 1
