"""One agent: owns Q_i, learns from the world's ticks, shares the rows it changes, acts.

    qrts-swarm agent --run R --id a5 --connect tcp/127.0.0.1:PORT [--out DIR] [--config FILE]

One tick t, as engine.train does it for every agent at once: observe (eq. 2 update with the current
Q_sw view) -> `q_rows` t -> wait at the barrier for the rows of tick t (nodes/sharing.py: the
coordinator's `qsw_rows`, or every live listed peer's `q_rows`, or nothing when independent; rows of
tick t - lag under the link model's delay or staleness) ->
decide -> `act` t (with the recorded reward). A learner that does not decide at t (holding its
action, or avoiding) does not read the view there: it sends `act` t before that wait, not after.
Metrics carry a digest of the view (view_crc at view_tick, every DIGEST_EVERY ticks, the same ticks
in every agent) for monitors to compare.
Without --config the agent waits (logging) until a world answers on the `config` key.
Start: Q_i from <out>/agents/<id>.npz if it belongs to this run, else the swarm table (coordinator:
`qsw/table`; p2p: eq. 3 over the peers' `q/<peer>/table`), else zeros. Checkpoints every
--checkpoint-every ticks and at exit.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from qrts_swarm.bus import Bus, Inbox, Membership, SessionOptions, keys
from qrts_swarm.core.config import Config
from qrts_swarm.core.learner import Learners
from qrts_swarm.core.qrts import swarm_aggregate
from qrts_swarm.core.streams import agent_index
from qrts_swarm.core.sites import agent_site
from qrts_swarm.engine import rundir
from qrts_swarm.nodes.lockstep import DEFAULT_DEADLINE_S, Lockstep, WorldStarts
from qrts_swarm.nodes.run_config import fetch_config, run_q_bound
from qrts_swarm.nodes.runtime import CHECKPOINT_EVERY, NodeRuntime, table_digest
from qrts_swarm.nodes.sharing import EVERY_ROW, NO_ROWS, create_share, subscribe_ticks_and_rows

log = logging.getLogger("qrts_swarm.nodes.agent")
START_WAIT_S = 10.0  # for the world's / coordinator's token before the warm-start queries (then go on anyway)
DIGEST_EVERY = 50  # ticks: agents' view digests are taken at the same ticks, so a monitor can compare them


def checkpoint_path(out: Path, agent_id: str) -> Path:
    return out / "agents" / f"{agent_id}.npz"


def serve(cfg: Config | None, run_id: str, agent_id: str, opts: SessionOptions, out: Path | None, *,
          deadline_s: float = DEFAULT_DEADLINE_S, checkpoint_every: int = CHECKPOINT_EVERY) -> int:
    """Run until SIGINT/SIGTERM; returns the ticks this agent took part in."""
    bus = Bus.open(opts, run_id, "agent", agent_id, token=False)
    node = NodeRuntime(bus, out)
    ticks_done, barrier = 0, {}
    try:
        world_starts = WorldStarts(bus)
        membership = Membership(bus, on_change=world_starts)
        # Tokens are declared after queryables: once the world's (and coordinator's) token is seen,
        # the config and qsw/table queries reach them (a get sent before that finds nobody).
        membership.wait_for("world", 1, timeout=START_WAIT_S)
        cfg = cfg or _config_from_world(bus, membership, node, agent_id)
        if cfg is None:  # stopped while waiting
            return 0
        bus.q_bound = run_q_bound(cfg)
        world_starts.world = keys.world_id(agent_site(agent_id, cfg.sites), cfg.sites)  # its own site's world
        node.site = agent_site(agent_id, cfg.sites) if cfg.sites > 1 else None
        box = Inbox()
        subscribe_ticks_and_rows(cfg, bus, box)
        if cfg.aggregation == "coordinator":
            membership.wait_for("coordinator", 1, timeout=START_WAIT_S)
        q_init, source, table_tick, q_swarm, peers = _warm_start(bus, cfg, agent_id, out)
        learners = Learners(cfg, [agent_index(agent_id)], cfg.seed, q_init=q_init)
        q_own, position = learners.q_local[0], {"tick": table_tick, "start": 0}  # start: the world's (bus.md)
        bus.serve(keys.q_table(run_id, agent_id), "table",
                  lambda: {**position, "owner": agent_id, "q": q_own.copy()})
        share = create_share(cfg, bus, membership, agent_id, learners.q_local, q_swarm, peers)
        bus.serve(keys.q_view(run_id, agent_id), "table",
                  lambda: {**position, "owner": agent_id, "q": np.array(share.view).reshape(-1, 3)})
        bus.declare_token()

        def save(tick: int, why: str) -> None:
            if out is not None:
                rundir.save_tables(checkpoint_path(out, agent_id), q_own,
                                   {"run_id": run_id, "id": agent_id, "tick": tick, "source": why}, keep_previous=True)

        save(table_tick, source)
        log.info("%s: started from %s (tick %d), aggregation %s", agent_id, source, table_tick, cfg.aggregation)
        act_key = keys.act(run_id, agent_id)
        bus.publisher(act_key)
        lockstep = Lockstep(box, membership, node.stop, deadline_s, world_starts, name=agent_id, lag=share.lag,
                            lag_of=share.lag_of)
        slot = agent_index(agent_id)
        metrics = _Metrics(node, cfg, learners, share, lockstep, table_tick)
        episode = None
        node.loop_started()
        while not node.stop.is_set():
            share.resync_if_due(lockstep)
            message = lockstep.next_tick(share.apply)
            if message is not None:  # staleness >= 1: the rows of the tick before come inside this one
                lockstep.hold(message.get("carried", []), share.apply)
            if message is None or agent_id not in message["agents"]:  # no tick yet, or not (yet) in the lockstep
                if message is None and lockstep.idle:  # no tick for a while (run over, world gone)
                    metrics.idle(position["tick"])
                continue
            t, me = message["tick"], message["agents"].index(agent_id)
            if message["episode"] != episode:
                learners.reset_episode()
                episode = message["episode"]
            share.begin(message, lockstep)
            if slot in share.links.replaced(t, cfg.agents):  # churn: a new learner takes this robot
                learners.replace(np.arange(1))
                log.info("%s: replaced by a new learner at tick %d (churn)", agent_id, t)
            changed = learners.observe(message["distances"][me:me + 1], message["inside"][me:me + 1],
                                       message["nearby"][me:me + 1], share.view)
            # after skipped ticks, every row: e.g. the rows sent just before its world jumped were refused as stale
            share.send_own(t, EVERY_ROW if lockstep.gap else NO_ROWS if changed[0] < 0 else changed)
            lockstep.gap = False
            acts_first = not learners.deciding[0]  # it holds or avoids: act now, take the rows while the world steps
            if not acts_first:
                share.wait_rows(lockstep, t, acted=False)
            action = int(learners.decide(share.view, message["training"])[0])
            bus.put(act_key, "act", tick=t, agent=agent_id, action=action, reward=float(learners.rewards[0]))
            if acts_first:
                share.wait_rows(lockstep, t, acted=True)
            ticks_done, position = ticks_done + 1, {"tick": t + 1, "start": share.start}  # one swap: queries read it
            if checkpoint_every and ticks_done % checkpoint_every == 0:
                save(t + 1, "periodic")
            metrics.tick(t, message["training"])
        save(position["tick"], "exit")
        barrier = {"missed": lockstep.missed, "late": lockstep.late, "skipped": share.skipped, "resyncs": share.resyncs}
    finally:
        node.finish({"ticks": ticks_done, **barrier})
    return ticks_done


class _Metrics:
    """The agent's `metrics`: reward, barrier counters, filled rows and a digest of the view taken at the
    same ticks in every agent (so a monitor can compare views)."""

    def __init__(self, node: NodeRuntime, cfg: Config, learners: Learners, share, lockstep: Lockstep, tick: int):
        self.node, self.cfg, self.learners, self.share, self.lockstep = node, cfg, learners, share, lockstep
        self.digest = {"view_tick": tick, "view_crc": table_digest(share.view)}

    def figures(self) -> dict:
        view = self.share.view
        return dict(reward=float(self.learners.rewards[0]), late=self.lockstep.late, missed=self.lockstep.missed,
                    rows_filled=int(np.count_nonzero(np.any(view.reshape(-1, 3) != 0, axis=1))),
                    resyncs=self.share.resyncs, **self.digest)

    def idle(self, tick: int) -> None:
        """Between runs or without a world: publish a changed view (e.g. rows re-synced) and the usual metrics."""
        crc = table_digest(self.share.view)
        if (self.digest["view_tick"], self.digest["view_crc"]) != (tick, crc):
            self.digest.update(view_tick=tick, view_crc=crc)
            self.node.publish_metrics(tick, **self.figures())
        self.node.tick_done(tick, **self.figures())

    def tick(self, t: int, training: bool) -> None:
        epsilon = self.cfg.learning.epsilon if training else self.cfg.learning.eval_epsilon
        if t % DIGEST_EVERY == 0:
            self.digest.update(view_tick=t, view_crc=table_digest(self.share.view))
            self.node.publish_metrics(t + 1, epsilon=epsilon, **self.figures())
        elif self.node.metrics_due():
            self.node.publish_metrics(t + 1, epsilon=epsilon, **self.figures())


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


def _peer_tables(bus: Bus, agent_id: str, cfg: Config) -> dict[str, np.ndarray]:
    if cfg.aggregation not in ("p2p", "relay"):
        return {}
    replies = bus.get(keys.q_table_all(bus.run_id), "table", timeout=2.0)
    return {m["owner"]: np.array(m["q"]) for _, m in replies if m["owner"] != agent_id}
