"""The world server: owns the robots, publishes every member agent's observation each tick, applies
their actions, steps the core World (avoidance, certificate, wheel clip, Euler), and records rewards.

    qrts-swarm world --run R --out DIR --config DIR/run.json --connect tcp/127.0.0.1:PORT [--site S]

With sites > 1 (Config.sites) there is one world per site: site S's world ("world-S") drives the robots of the
agents whose index is S modulo the sites (core/sites.py deals them so), in its own arena, track and random stream,
puts its ticks on keys.tick(run, S), keeps its record and snapshots in <out>/site-S/, and agrees with the other
worlds on each tick's whole swarm before putting it (nodes/site_roster.py).

Lockstep: after `tick` t, wait for `act` t from every live member (a token that vanishes drops the
member at once; a silent one is skipped after --deadline, keeping its last command). Realtime: a
fixed 30 Hz; an action that misses its tick applies on the next one (the tick counts as late).
A new agent token joins the lockstep SETTLE_S later (its subscriptions have reached every node by
then), on a robot added at a random free pose (or its old robot if it rejoins).
Snapshots: every --snapshot-every ticks the world writes <out>/world/record-<from>.npz (the record
rows since the last snapshot; equal neighbours are merged, so a run keeps a bounded number of them, and
one when it ends) and then, atomically, <out>/world/snapshot.json (tick, episode, poses,
rng state, robots, members, counters). A world started on a run directory holding a snapshot of the
same run resumes from it: poses and tick of the snapshot, record rows up to it (nodes/world_record.py).
Its ticks then replay tick numbers already seen, so each tick also says which `start` of the world it is of
(counted in <out>/world/starts.json): (start, tick) orders the whole run.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np

from qrts_swarm.bus import Bus, Inbox, Membership, SessionOptions, keys
from qrts_swarm.bus.codec import MAX_AGENTS, MAX_PAYLOAD_BYTES, Rejected
from qrts_swarm.core.config import Config
from qrts_swarm.core.links import in_range
from qrts_swarm.core.sites import site_tracks
from qrts_swarm.core.state import STRAIGHT
from qrts_swarm.core.streams import world_rng
from qrts_swarm.core.world import World
from qrts_swarm.core.streams import agent_index
from qrts_swarm.core.sites import agent_site
from qrts_swarm.nodes.lockstep import DEFAULT_DEADLINE_S, Lockstep
from qrts_swarm.nodes.run_config import CONFIG_REQUEST, config_as_data, run_q_bound
from qrts_swarm.nodes.runtime import NodeRuntime
from qrts_swarm.nodes.sharing import STALE_GRACE_S, carries_rows
from qrts_swarm.nodes.site_roster import SiteRosters
from qrts_swarm.nodes.world_record import Record, chunk_files, count_start, load_snapshot, merge_chunks, \
    save_snapshot, site_out, snapshot_dir

log = logging.getLogger("qrts_swarm.nodes.world")
REALTIME_HZ = 30.0
SETTLE_S = 0.3  # declarations travel in ms; this margin makes "token seen" imply "subscribers known"
START_TIMEOUT_S = 60.0
REFRESH_S = 5.0  # while waiting to start, how often the live tokens are asked for again
REFRESH_GET_S = 2.0  # and how long the replies are waited for (70 processes share 2 cores then)
SNAPSHOT_EVERY = 500
CARRY_BUDGET = MAX_PAYLOAD_BYTES // 2  # bytes of row messages one tick carries at most (the rest: on `carry`)


def serve(cfg: Config, run_id: str, opts: SessionOptions, out: Path | None, *,
          deadline_s: float = DEFAULT_DEADLINE_S, start_timeout_s: float = START_TIMEOUT_S,
          snapshot_every: int = SNAPSHOT_EVERY, site: int = 0) -> int:
    """Run site `site`'s world until cfg.episodes x cfg.iterations ticks or a stop signal; returns the ticks run."""
    bus = Bus.open(opts, run_id, "world", keys.world_id(site, cfg.sites), q_bound=run_q_bound(cfg), token=False)
    node = NodeRuntime(bus, out)
    out = site_out(out, site, cfg.sites)  # the record and snapshots of this site
    sited = cfg.sites > 1
    node.site = site if sited else None
    acts = Inbox()
    carrier = _RowCarrier(cfg, bus, site if sited else None) if carries_rows(cfg) else None
    if carrier is not None and not carrier.coordinator:  # rows and acts through one callback, in sent order
        bus.subscribe(keys.two_chunks_all(run_id), {"act": "act", "q": "q_rows"},
                      carrier.sorter(acts, (lambda agent: agent_site(agent, cfg.sites) == site) if sited else None),
                      keep_payload=True)
    elif sited:  # every agent's act comes on act/*: this world keeps its own site's
        bus.subscribe(keys.act_all(run_id), "act",
                      lambda key, message: acts(key, message) if agent_site(message["agent"], cfg.sites) == site else None)
    else:
        bus.subscribe(keys.act_all(run_id), "act", acts)
    bus.serve(keys.config(run_id), "reply", lambda: {"request_id": CONFIG_REQUEST, "ok": True,
                                                     "result": config_as_data(cfg)})
    roster_changed = threading.Event()  # set by Zenoh's thread on any token change: the loop re-reads the roster
    membership = Membership(bus, on_change=lambda *_: roster_changed.set())
    # before the token: once the other worlds see it they wait for its rosters, and it must hear theirs
    rosters = SiteRosters(cfg, bus, membership, site, node.stop, deadline_s) if sited else None
    bus.declare_token()
    tick_key = keys.tick(run_id, site if sited else None)
    bus.publisher(tick_key)
    record = Record()
    acts_barrier = Lockstep(acts, membership, node.stop, deadline_s, name="world", keep_ahead=0)  # no act is early
    if carrier is not None:
        carrier.start(membership, node.stop, deadline_s)
    tick = 0
    try:
        snapshot = load_snapshot(out, run_id, record) if out is not None else None
        if out is not None and snapshot is None:  # a fresh start: chunks of an unreadable snapshot are not ours
            for _, stale in chunk_files(snapshot_dir(out)):
                stale.unlink()
        start = count_start(out, run_id)  # every tick says which start of the world it is of
        # started again (even before its first snapshot): the other sites' worlds may be done, so not waited for
        if not _wait_to_start(cfg, membership, node, start_timeout_s, site, resuming=snapshot is not None,
                              restarted=start > 0):
            return 0
        swarm = _Robots(cfg, membership, record, snapshot, bus, site)
        if snapshot is not None:
            roster_changed.set()  # members that left while the world was down are dropped at the first tick
        world, tick = swarm.world, swarm.first_tick
        snapshot_from, obs, obs_episode = tick, None, None
        if rosters is not None and start > 0:
            rosters.hear_others(deadline_s + SETTLE_S, node.stop)
        elif rosters is not None:  # the run's first start: every world begins at tick 0 together
            rosters.first_wait_s = start_timeout_s
        if rosters is not None and rosters.ahead[0] > tick:  # the other sites tick on: join them, with their start
            log.info("world: site %d joins the other sites at tick %d (from tick %d)", site, rosters.ahead[0], tick)
            tick, start = rosters.ahead
        period = 1.0 / REALTIME_HZ
        clock_start = time.monotonic() - tick * period
        record.started_at = record.started_at or time.time()  # from the snapshot on a resume: wall_s is the run's
        world.observe()  # loads the compiled sensor kernels before the loop's CPU count starts
        node.loop_started()
        jumped_from = None
        while tick < cfg.episodes * cfg.iterations and not node.stop.is_set():
            if rosters is not None and rosters.ahead[0] > tick:  # this world was stopped or cut off: the others went on
                log.info("world: site %d jumps from tick %d to the other sites' %d", site, tick, rosters.ahead[0])
                jumped_from, tick = tick, rosters.ahead[0]
            episode, iteration = divmod(tick, cfg.iterations)
            if episode != obs_episode:  # a new episode, or the snapshot's poses on resuming
                obs = world.reset(poses=snapshot["poses"] if obs is None and snapshot is not None else None)
                obs_episode = episode
            if out is not None and snapshot_every and tick % snapshot_every == 0 and tick > snapshot_from:
                save_snapshot(out, run_id, record, snapshot_from, tick, episode, iteration, swarm)
                snapshot_from = tick
            if (roster_changed.is_set() or swarm.seen_at) and swarm.update(membership, tick, roster_changed):
                obs = world.observe()  # a robot was added
            everyone = None
            if rosters is not None:  # p2p carried: this site's rows out with the roster, the other sites' in
                everyone, theirs = rosters.exchange(tick, start, swarm.members, carrier.own() if carrier else None)
                if carrier is not None:
                    carrier.payloads.extend(theirs)
            fields, idx = swarm.tick_fields(cfg, obs, tick, episode, everyone)
            fields["start"] = start
            if jumped_from is not None:  # its agents take this tick though it is past their window
                fields["jumped_from"], jumped_from = jumped_from, None
            if carrier is not None:
                fields["carried"] = carrier.take()
            bus.tick_guard.advance(tick)  # acts outside the window around this tick are refused
            _put_tick(bus, tick_key, fields, carrier)
            until = clock_start + (tick + 1) * period if cfg.clock == "realtime" else None
            _collect_acts(acts_barrier, tick, swarm, record, node, until)
            if carrier is not None:
                carrier.collect(tick, until)
            record.observe(tick, idx, obs.inside[idx], obs.nearby[idx], obs.poses)
            obs, tick = world.step(swarm.last_actions), tick + 1
            if node.metrics_due():  # recent_mcr() then averages the rewards since the last metrics
                node.publish_metrics(tick, episode=episode, members=len(swarm.members), mcr=record.recent_mcr(),
                                     late_ticks=record.late_ticks, deadline_misses=record.deadline_misses)
        record.finish(tick)
        if out is not None:
            record.write(out, tick, world, time.time() - record.started_at)
            merge_chunks(snapshot_dir(out), record, snapshot_from)
        node.publish_metrics(tick, done=1, mcr=record.recent_mcr())
        log.info("world: %d ticks, %d late, %d deadline misses", tick, record.late_ticks, record.deadline_misses)
    finally:
        node.finish({"ticks": tick, "late_ticks": record.late_ticks, "deadline_misses": record.deadline_misses,
                     **({"carried_dropped": carrier.dropped} if carrier is not None else {}),
                     **({"site": site, "rosters_missed": rosters.missed} if rosters is not None else {})})
    return tick


def _put_tick(bus: Bus, key: str, fields: dict, carrier: "_RowCarrier | None") -> None:
    """Put the tick; if what it carries makes it too big for the codec, put it without (counted, logged)."""
    try:
        bus.put(key, "tick", **fields)
    except Rejected:
        if carrier is None or not fields.get("carried"):
            raise
        carrier.dropped += len(fields.pop("carried"))
        log.warning("world: tick %d with its carried rows is too big for a message; sent without them", fields["tick"])
        bus.put(key, "tick", **fields)


class _Robots:
    """The world's robots and who drives them: agent id -> robot, the members of the next tick (in robot
    order), every robot's last command, and tokens seen but not yet admitted."""

    def __init__(self, cfg: Config, membership: Membership, record: Record, snapshot: dict | None, bus: Bus,
                 site: int = 0):
        self.record, self.bus, self.site, self.sites = record, bus, site, cfg.sites
        # poses of late robots; leaves the world's stream alone
        self.join_rng = np.random.default_rng([cfg.seed, 7] + ([site] if site else []))
        self.seen_at: dict[str, float] = {}
        track = site_tracks(cfg)[site]
        if snapshot is None:
            initial = sorted(self._ours(membership), key=agent_index)
            self.world = World(cfg, len(initial), world_rng(cfg.seed, site), track=track)
            self.robots = {agent: i for i, agent in enumerate(initial)}
            self.members = list(initial)
            for agent in initial:
                record.join(agent, self.robots[agent], 0)
            self.last_actions = np.full(len(initial), STRAIGHT, dtype=np.int64)
            self.first_tick = 0
            return
        self.world = World(cfg, len(snapshot["robots"]), world_rng(cfg.seed, site), track=track)
        self.world.rng.bit_generator.state = snapshot["rng"]
        self.join_rng.bit_generator.state = snapshot["join_rng"]
        self.world.violations, self.world.avoiding_ticks = snapshot["violations"], snapshot["avoiding_ticks"]
        self.robots, self.members = snapshot["robots"], snapshot["lockstep"]
        self.last_actions, self.first_tick = snapshot["last_actions"], snapshot["tick"]
        log.info("world: resumed from its snapshot at tick %d (episode %d)", self.first_tick, snapshot["episode"])

    def _ours(self, membership: Membership) -> list[str]:
        """The live agents of this world's site."""
        return [a for a in membership.ids("agent") if agent_site(a, self.sites) == self.site]

    def update(self, membership: Membership, tick: int, roster_changed: threading.Event) -> bool:
        """Drop members whose token vanished; add tokens seen SETTLE_S ago (a robot each). True if a robot was added."""
        roster_changed.clear()
        alive = set(self._ours(membership))
        kept = [a for a in self.members if a in alive]
        for agent in set(self.members) - alive:
            self.record.leave(agent, tick)
            log.info("world: %s left at tick %d", agent, tick)
        now = time.monotonic()
        grew = False
        for agent in sorted(alive - set(kept), key=agent_index):
            if now - self.seen_at.setdefault(agent, now) < SETTLE_S:
                continue
            self.seen_at.pop(agent)
            if agent not in self.robots:
                self.robots[agent] = self.world.add_robot(self.join_rng)
                grew = True
            kept.append(agent)
            self.record.join(agent, self.robots[agent], tick)
            log.info("world: %s joined at tick %d on robot %d", agent, tick, self.robots[agent])
        for agent in list(self.seen_at):
            if agent not in alive:
                self.seen_at.pop(agent)
        self.members = sorted(kept, key=lambda a: self.robots[a])
        if grew:
            self.last_actions = np.concatenate((self.last_actions,
                                                np.full(self.world.n - len(self.last_actions), STRAIGHT)))
        return grew

    def take_act(self, message: dict, on_time: bool) -> bool:
        """The barrier's handler of an `act`: its robot's command; on time, the reward of the awaited tick."""
        robot = self.robots.get(message["agent"])
        if robot is None:
            self.bus.reject("unknown_sender", f"act from {message['agent']!r}, not a robot of this run")
            return False
        self.last_actions[robot] = message["action"]
        if on_time:
            self.record.reward(message["tick"], robot, message.get("reward"))
        return True

    def tick_fields(self, cfg: Config, obs, tick: int, episode: int,
                    everyone: list[str] | None = None) -> tuple[dict, np.ndarray]:
        """The `tick` message's fields (the members' observations, in robot order) and their robot indices;
        `everyone`: every site's members (sites > 1), the tick's `swarm`."""
        idx = np.fromiter((self.robots[a] for a in self.members), dtype=np.int64, count=len(self.members))
        fields = dict(tick=tick, episode=episode, training=True, agents=self.members, distances=obs.distances[idx],
                      inside=obs.inside[idx], nearby=obs.nearby[idx], poses=obs.poses[:, idx])
        if everyone is not None:
            fields["swarm"] = everyone
        if cfg.aggregation in ("p2p", "relay") and cfg.links.comm_range > 0:
            near = in_range(fields["poses"], cfg.links.comm_range)  # the in-process engine's rule
            if everyone is not None:  # robots of two sites always hear each other (core/links.in_range)
                column = {agent: j for j, agent in enumerate(self.members)}
                wide = np.ones((len(self.members), len(everyone)), dtype=bool)
                here = [k for k, agent in enumerate(everyone) if agent in column]
                wide[:, here] = near[:, [column[everyone[k]] for k in here]]
                near = wide
            fields["in_range"] = near
        return fields, idx


def _wait_to_start(cfg: Config, membership: Membership, node: NodeRuntime, timeout: float, site: int = 0,
                   resuming: bool = False, restarted: bool = False) -> bool:
    """Every planned agent (one, when resuming), the coordinator and every site's world (not when resuming or started
    again in the run: the others may be done), then SETTLE_S for
    their declarations to spread. With sites, every planned agent of every site: a world's robots are its site's.
    `timeout` bounds a wait in which nobody new joins (64 agents starting on 2 cores take minutes, but join steadily)."""
    needed = [("agent", 1 if resuming else cfg.agents)] + ([("coordinator", 1)] if cfg.aggregation == "coordinator" else []) \
        + ([("world", cfg.sites)] if cfg.sites > 1 and not (resuming or restarted) else [])
    for role, count in needed:
        deadline, present = time.monotonic() + timeout, len(membership.ids(role))
        refresh_at = time.monotonic() + REFRESH_S
        while not membership.wait_for(role, count, timeout=0.2):
            if node.stop.is_set():
                return False
            if time.monotonic() > refresh_at:  # a token the subscriber missed is found by asking
                before = len(membership.ids(role))
                membership.refresh(REFRESH_GET_S)
                if len(membership.ids(role)) > before:
                    log.info("world: asked again, %d more %s(s) found (%d of %d)", len(membership.ids(role)) - before,
                             role, len(membership.ids(role)), count)
                refresh_at = time.monotonic() + REFRESH_S
            if len(membership.ids(role)) > present:  # still joining: the wait goes on
                deadline, present = time.monotonic() + timeout, len(membership.ids(role))
            elif time.monotonic() > deadline:  # an error exit, so the launcher reports it (not a finished run)
                missing = sorted({f"a{i}" for i in range(cfg.agents)} - set(membership.ids(role)), key=agent_index) \
                    if role == "agent" and not resuming else []
                named = f": {', '.join(missing[:8])}{' ...' if len(missing) > 8 else ''} missing" if missing else ""
                raise RuntimeError(f"world: {count} {role}(s) did not join ({present} did{named}), none more within "
                                   f"{timeout:.0f} s")
    node.stop.wait(SETTLE_S)
    return not node.stop.is_set()


def _collect_acts(barrier: Lockstep, tick, swarm: _Robots, record, node, until) -> None:
    """Wait at the barrier for act(tick) from every live member (lockstep) or until `until` (realtime); every
    act received sets its robot's command (a late one applies on the next tick)."""
    late_before = barrier.late
    missing = barrier.barrier(tick, set(swarm.members), "agent", swarm.take_act, until=until)
    record.late_acts += barrier.late - late_before
    if node.stop.is_set():
        return
    if missing:
        record.late_ticks += until is not None
        record.deadline_misses += len(missing) if until is None else 0
    elif until is not None:  # all in early: keep the 30 Hz pace
        node.stop.wait(max(0.0, until - time.monotonic()))


class _RowCarrier:
    """staleness >= 1 (nodes/sharing.carries_rows): the row messages of tick t, as their senders published them,
    go to the agents inside tick t + 1. p2p: every member's `q_rows`, taken through the acts' subscription,
    so once an agent's act of tick t is in, its rows of tick t are too (or were lost): no wait. Coordinator:
    its `qsw_rows`, waited for after the acts at most STALE_GRACE_S. A row not in by then rides a later tick.
    What one tick cannot hold goes on `carry` just before it (take), so no row of tick t misses tick t + 1."""

    def __init__(self, cfg: Config, bus: Bus, site: int | None = None):
        self.coordinator = cfg.aggregation == "coordinator"
        self.bus, self.kind = bus, "qsw_rows" if self.coordinator else "q_rows"
        self.box = Inbox()
        if self.coordinator:
            bus.subscribe(keys.qsw(bus.run_id), "qsw_rows", self.box, keep_payload=True)
        self.carry_key = keys.carry(bus.run_id, site)
        bus.publisher(self.carry_key)  # declared like the tick's, so the two keep the order they are put in
        self.barrier: Lockstep | None = None
        self.payloads: list[bytes] = []
        self.dropped = 0  # payloads left out: a tick too big with them for a message (_put_tick)

    def sorter(self, acts: Inbox, ours=None):
        """The handler of the p2p world's one subscription (acts and rows only): acts to `acts`, rows here; with
        `ours` (sites), only those of the agents it accepts."""
        def sort(key: str, message: dict) -> None:
            if ours is not None and not ours(message["agent"]):
                return
            if message["kind"] == "act":
                acts(key, message)
            else:
                self.box(key, message)
        return sort

    def start(self, membership: Membership, stop: threading.Event, deadline_s: float) -> None:
        self.barrier = Lockstep(self.box, membership, stop, deadline_s, name="world")

    def collect(self, tick: int, until: float | None) -> None:
        if self.coordinator and (until is None or time.monotonic() < until):
            self.barrier.barrier(tick, {keys.COORDINATOR_ID}, "coordinator", self._take, until=until,
                                 grace_s=STALE_GRACE_S)
        else:  # p2p, or the realtime tick is over: what is in, without a wait
            self.barrier.apply_kept(tick, self._take)
            self.payloads.extend(message["payload"] for _, message in self.box.drain())

    def _take(self, message: dict, on_time: bool) -> bool:
        self.payloads.append(message["payload"])
        return True

    def own(self) -> list[bytes] | None:
        """p2p with sites: the rows this world took (its site's), for its roster, as many as one message holds (the
        rest are dropped, counted); the coordinator's rows every world takes itself (None)."""
        if self.coordinator:
            return None
        kept, size = [], 0
        for payload in self.payloads:
            if size + len(payload) > CARRY_BUDGET or len(kept) == MAX_AGENTS:
                break
            kept.append(payload)
            size += len(payload)
        if len(kept) < len(self.payloads):
            self.dropped += len(self.payloads) - len(kept)
            log.warning("world: %d row message(s) too many for one roster; the other sites miss them",
                        len(self.payloads) - len(kept))
        return kept

    def take(self) -> list[bytes]:
        """The payloads taken since the last call: as many as CARRY_BUDGET bytes (and the codec's count) hold ride the
        next tick (its `carried`: a tick must stay under MAX_PAYLOAD_BYTES); the rest are put now on `carry`, each as
        it came, so they reach the agents before that tick does (keys.tick_all: one subscription, the world's order)."""
        size = count = 0
        for payload in self.payloads:
            if size + len(payload) > CARRY_BUDGET or count == MAX_AGENTS:  # the codec's bounds of `carried`
                break
            size, count = size + len(payload), count + 1
        taken, rest = self.payloads[:count], self.payloads[count:]
        for payload in rest:  # a relay swarm's rows grow as agents squared: past ~80 agents they outgrow one tick
            self.bus.put_payload(self.carry_key, self.kind, payload)
        self.payloads = []
        return taken
