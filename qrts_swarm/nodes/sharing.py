"""How an agent process keeps its swarm view Q_sw: one small object per aggregation mode.

    subscribe_ticks_and_rows(cfg, bus, box)   # before the warm start: no row published after it is missed
    share = create_share(cfg, bus, membership, agent_id, learners.q_local, q_swarm, peers)
    share.begin(tick_message, lockstep)    # this tick's members; rows of earlier ticks kept aside
    share.send_own(t, states)              # `q_rows` t: the rows eq. 2 changed (always one message)
    share.wait_rows(lockstep, t, acted)    # the barrier: the view is the engine's after tick t
    share.resync_if_due(lockstep)          # anti-entropy after a missed row message
    share.view                             # (S, 3) what decide() reads (independent: (1, S, 3) = Q_i)

coordinator: the view is Q_sw as the coordinator's `qsw_rows` set it. p2p: eq. 3 over every live
listed peer's `q_rows` (within comm_range when the tick carries `in_range`). relay: p2p whose `q_rows`
also forward rows of other agents' tables, each with its origin and the world start and tick its origin made
it at (the newest per origin and state is kept: a later start of the world, then a later tick, since a
restarted world replays tick numbers). independent: Q' = Q_i, plain Q-learning, nothing to wait for.
The link model (core/links.py) is the in-process engine's (engine/swarm_views.py): a row message it
drops is ignored when it arrives and never waited for, and rows of tick u are used at tick u + lag, the lag of
their link (`links.site_delay`: one per pair of sites).
With links.staleness K > 0 the rows of tick t come carried inside the world's tick t + 1 (`carries_rows`:
no delivery per row message and agent; those the tick cannot hold come on `carry` just before it, through the
same subscription); a row the world did not have then is decided without, applied when
it comes, and its sender's table re-fetched K ticks later. Missed row messages are
otherwise re-fetched by query at most once per RESYNC_EVERY_S, so a fault-free lockstep run is unchanged.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from qrts_swarm.bus import Bus, Inbox, Membership, keys
from qrts_swarm.core.config import Config
from qrts_swarm.core.links import COORDINATOR, LinkModel
from qrts_swarm.core.qrts import MemberTables
from qrts_swarm.core.state import N_STATES
from qrts_swarm.core.streams import agent_index
from qrts_swarm.core.sites import agent_site
from qrts_swarm.nodes.lockstep import KEEP_AHEAD, Lockstep
from qrts_swarm.nodes.run_config import from_member

RESYNC_EVERY_S = 1.0  # how often the rows of missed row messages are re-fetched by query
STALE_GRACE_S = 0.1  # staleness K > 0: how long a row may be late after its K ticks before it is skipped
NO_ROWS = np.zeros(0, dtype=np.int64)
EVERY_ROW = np.arange(N_STATES, dtype=np.int64)  # sent once after skipped ticks: what was sent meanwhile may be lost
RELAY_FIELDS = ("relay_origins", "relay_states", "relay_values", "relay_starts", "relay_ticks")
TICK_SPAN = 2**32  # a row's stamp is start * TICK_SPAN + tick (a run has fewer ticks), so one int orders them


def row_stamp(start, tick):
    """The order of rows over the whole run: a later start of the world first (it replays tick numbers), then a later
    tick. Scalars or arrays (int64: a decoded `relay_starts` is int32)."""
    return np.asarray(start, dtype=np.int64) * TICK_SPAN + np.asarray(tick, dtype=np.int64)


class _Share:
    """The part every mode shares: sending own rows, the link model, the barrier's tick, the resync timer."""

    def __init__(self, cfg: Config, bus: Bus, agent_id: str, q_own: np.ndarray):
        self.bus, self.agent_id, self.q_own = bus, agent_id, q_own
        self.links, self.me = LinkModel(cfg.links, cfg.seed, cfg.sites), agent_index(agent_id)
        self.lag, self.staleness, self.carried = self.links.lag, cfg.links.staleness, carries_rows(cfg)
        self.lag_of = None  # the Lockstep's lag per sender, where this agent's links differ in lag
        self.rows_key = keys.q_rows(bus.run_id, agent_id)
        bus.publisher(self.rows_key)
        self.resyncs = self.skipped = 0
        self.start = 0  # the world's start this agent ticks in (the tick's `start`)
        self._last_resync = time.monotonic()
        self._skipped_at: int | None = None  # the tick of the oldest row skipped since the last resync

    def send_own(self, tick: int, states: np.ndarray) -> None:
        self.bus.put(self.rows_key, "q_rows", tick=tick, start=self.start, agent=self.agent_id, states=states,
                     values=self.q_own[states])

    def resync_if_due(self, lockstep: Lockstep) -> None:
        now = time.monotonic()
        stale_due = self._skipped_at is not None and lockstep.current - self._skipped_at >= self.staleness
        if lockstep.unheard and (stale_due or now - self._last_resync >= RESYNC_EVERY_S) \
                and now - self._last_resync >= STALE_GRACE_S:  # at most one blocking query per grace
            self._last_resync, self._skipped_at = now, None
            self.resyncs += 1
            self._resync(lockstep)

    def begin(self, message: dict[str, Any], lockstep: Lockstep) -> None:
        self.start = message.get("start", 0)
        lockstep.apply_kept(message["tick"] - 1, self.apply)

    def apply(self, message: dict[str, Any], on_time: bool) -> bool:
        return True

    def wait_rows(self, lockstep: Lockstep, tick: int, acted: bool) -> None:
        pass

    def _barrier(self, lockstep: Lockstep, tick: int, waiting: set[str], role: str, acted: bool) -> None:
        """Wait for the rows due at `tick` from `waiting` (the senders whose message of tick - lag the link model
        delivers)."""
        if self.carried:  # what the world's ticks carried is all there is
            missing = lockstep.settle(tick, waiting, self.apply)
        else:
            missing = lockstep.barrier(tick, waiting, role, self.apply, slack=int(acted),
                                       grace_s=STALE_GRACE_S if self.staleness else None)
        if missing and self.staleness:
            self.skipped += len(missing)
            self._skipped_at = tick if self._skipped_at is None else self._skipped_at  # re-fetched K ticks on

    def _resync(self, lockstep: Lockstep) -> None:
        pass


class CoordinatorShare(_Share):
    """The view is the coordinator's Q_sw: its `qsw_rows` t are the barrier of tick t + lag."""

    def __init__(self, cfg: Config, bus: Bus, agent_id: str, q_own: np.ndarray, q_swarm: np.ndarray | None):
        super().__init__(cfg, bus, agent_id, q_own)
        self.lag = int(self.links.lag_from(COORDINATOR, self.me))  # its one link: from the coordinator
        self.view = np.array(q_swarm if q_swarm is not None else q_own)

    def _delivered(self, tick: int) -> bool:
        return bool(self.links.delivered(COORDINATOR, self.me, "qsw_rows", tick)[0])


    def apply(self, message: dict[str, Any], on_time: bool) -> bool:
        if self.links.lossless or self._delivered(message["tick"]):
            self.view[message["states"]] = message["values"]
        return True

    def wait_rows(self, lockstep: Lockstep, tick: int, acted: bool) -> None:
        sent = tick - self.lag
        heard = sent >= 0 and (self.links.lossless or self._delivered(sent))
        self._barrier(lockstep, tick, {keys.COORDINATOR_ID} if heard else set(), "coordinator", acted)

    def _resync(self, lockstep: Lockstep) -> None:
        """The whole Q_sw again (`qsw/table`)."""
        replies = self.bus.get(keys.qsw_table(self.bus.run_id), "table", timeout=0.5)
        if replies:
            self.view[:] = replies[0][1]["q"]
            lockstep.unheard.clear()


class _TickPeers:
    """One tick's members as this agent saw them: where each stands in the list, this agent's in_range row,
    and (computed once, when first asked) which of their row messages the link model delivers to it, so
    a message costs dictionary look-ups, not a scan of the member list or a link-model call of its own."""

    def __init__(self, members: list[str], row: np.ndarray | None):
        self.members, self.row = members, row
        self.position = {member: i for i, member in enumerate(members)}
        self.delivered: np.ndarray | None = None


class PeerShare(_Share):
    """The view is eq. 3 over the rows heard of every agent's table (and this agent's own); `relay`: the
    messages also forward rows heard of others, and the newest row per (origin, state) is kept
    (`swarm.stamps`: the row_stamp of each row held, -1 for a start table)."""

    def __init__(self, cfg: Config, bus: Bus, membership: Membership, agent_id: str, q_own: np.ndarray,
                 peers: dict[str, np.ndarray]):
        super().__init__(cfg, bus, agent_id, q_own)
        self.membership, self.relay = membership, cfg.aggregation == "relay"
        self.swarm = MemberTables()
        for peer, table in peers.items():
            self.swarm.add(peer, table)
        self.swarm.add(agent_id, q_own)
        self.view = self.swarm.view
        self.listed: dict[str, int] = {}  # this tick's members (their positions in its list)
        self.at_tick: dict[int, _TickPeers] = {}
        self.accepted: dict[tuple[int, int], None] = {}  # (member index, state) applied since the last send (relay)
        self.world_restarts = 0
        # the lag of each site's rows to this agent (a delay per pair of sites); one lag: every peer's
        self.site_lags = self.links.lag_from(np.arange(cfg.sites), self.me)
        self.lags = sorted(set(self.site_lags.tolist()))
        self.lag = self.lags[-1]
        if len(self.lags) > 1:
            self.lag_of = self._lag_of

    def _lag_of(self, sender: str) -> int:
        return int(self.site_lags[agent_site(sender, len(self.site_lags))])

    def begin(self, message: dict[str, Any], lockstep: Lockstep) -> None:
        if lockstep.restarts != self.world_restarts:  # ticks replay from the world's snapshot: the members seen
            self.world_restarts = lockstep.restarts   # at a tick number are of the world before
            self.at_tick.clear()
        t = message["tick"]
        peers = _TickPeers(message.get("swarm", message["agents"]), None)  # sites: every site's members
        if "in_range" in message:  # its rows are the tick's agents, its columns the members
            peers.row = message["in_range"][message["agents"].index(self.agent_id)]
        self.at_tick[t], self.listed = peers, peers.position
        for old in [u for u in self.at_tick if u < t - self.lag - KEEP_AHEAD]:
            del self.at_tick[old]
        super().begin(message, lockstep)
        self.swarm.refresh()

    def _heard(self, sender: str, tick: int) -> bool:
        """Whether the link model delivers `sender`'s message of `tick` to this agent (range, loss, partitions)."""
        peers = self.at_tick.get(tick)
        if peers is None:
            return self.links.lossless  # a tick before this agent's first: p2p as it was
        i = peers.position.get(sender)
        if i is None or (peers.row is not None and not peers.row[i]):
            return False
        if self.links.lossless:
            return True
        if peers.delivered is None:  # every member's link at once: one call per tick, not one per message
            senders = np.fromiter((agent_index(m) for m in peers.members), dtype=np.int64, count=len(peers.members))
            peers.delivered = self.links.delivered(senders, self.me, "q_rows", tick)
        return bool(peers.delivered[i])

    def _take(self, origins: np.ndarray, states: np.ndarray, values: np.ndarray, origin_stamps: np.ndarray) -> None:
        """Rows of the tables of `origins` (member indices, one per row), each kept only if newer than the one held."""
        stamps = self.swarm.stamps
        newer = origin_stamps > stamps[origins, states]
        if newer.any():
            origins, states, origin_stamps = origins[newer], states[newer], origin_stamps[newer]
            stamps[origins, states] = origin_stamps
            self.swarm.put_rows(origins, states, values[newer])
            if self.relay:
                self.accepted.update((key, None) for key in zip(origins.tolist(), states.tolist()))

    def apply(self, message: dict[str, Any], on_time: bool) -> bool:
        sender, tick = message["agent"], message["tick"]
        if sender == self.agent_id or not self._heard(sender, tick):
            return True  # heard (it ticks the sender off), not used
        if not from_member(self.bus, self.membership, sender, self.swarm.index, self.listed):
            return False
        relayed = [name in message for name in RELAY_FIELDS]
        if any(relayed) and not all(relayed):
            self.bus.reject("missing_field", f"q_rows from {sender!r}: relay fields come all five or none")
            return False
        states = message["states"]
        if states.size:  # a member whose rows come first joins here (it holds no rows: every row is newer)
            sender_rows = np.full(states.size, self.swarm.add(sender))
            self._take(sender_rows, states, message["values"], np.full(states.size, self._stamp_of(message)))
        if all(relayed) and self.relay:
            self._take_relayed(sender, message)
        return True

    def _take_relayed(self, sender: str, message: dict[str, Any]) -> None:
        origins, stamps = message["relay_origins"], self._stamp(message["relay_starts"], message["relay_ticks"])
        if stamps.size and (stamps.max() > self._stamp_of(message) or message["relay_ticks"].max() >= TICK_SPAN):
            self.bus.reject("future_tick", f"q_rows from {sender!r} relays a row newer than its own tick")
            return
        index = self.swarm.index
        rows = np.fromiter((index.get(origin, -1) for origin in origins), dtype=np.int64, count=len(origins))
        unknown = np.flatnonzero(rows < 0)
        if unknown.size:  # origins this agent holds nothing of: listed ones join (in order), others are refused
            for origin in dict.fromkeys(origins[k] for k in unknown):
                if origin in self.listed:
                    self.swarm.add(origin)
                else:
                    self.bus.reject("unknown_sender", f"q_rows from {sender!r} relays rows of {origin!r}, not a member")
            rows[unknown] = [index.get(origins[k], -1) for k in unknown]
        kept = (rows >= 0) & (rows != index[self.agent_id])  # this agent's own rows are never overwritten
        self._take(rows[kept], message["relay_states"][kept], message["relay_values"][kept], stamps[kept])

    def _stamp(self, start, tick):
        """row_stamp, with a start past this agent's taken as its own: a peer may see a restarted world first (its
        rows then wait for the resync after the restart here), and a forged start must not outlive every row."""
        return row_stamp(np.minimum(start, self.start), tick)

    def _stamp_of(self, message: dict[str, Any]):
        """The stamp of a tick-stamped message (a `q_rows`, or a `table` whose rows are older than its tick)."""
        return self._stamp(message.get("start", 0), message["tick"])

    def send_own(self, tick: int, states: np.ndarray) -> None:
        self.swarm.set_rows(self.agent_id, states, self.q_own[states])
        self.swarm.stamps[self.swarm.index[self.agent_id], states] = row_stamp(self.start, tick)
        if not self.relay:
            return super().send_own(tick, states)
        sweep = tick % N_STATES  # every origin's row of one state in turn (engine/swarm_views.PeerViews._sweep)
        held = np.flatnonzero(self.swarm.held_stamps()[:, sweep] >= 0)
        accepted = np.array(list(self.accepted), dtype=np.int64).reshape(-1, 2)
        self.accepted.clear()
        origins = np.concatenate((accepted[:, 0], held))
        relay_states = np.concatenate((accepted[:, 1], np.full(held.size, sweep)))
        ids, stamps = self.swarm.ids, self.swarm.stamps[origins, relay_states]
        self.bus.put(self.rows_key, "q_rows", tick=tick, start=self.start, agent=self.agent_id, states=states,
                     values=self.q_own[states], relay_origins=[ids[o] for o in origins.tolist()],
                     relay_states=relay_states, relay_values=self.swarm.tables[origins, relay_states],
                     relay_starts=stamps // TICK_SPAN, relay_ticks=stamps % TICK_SPAN)

    def wait_rows(self, lockstep: Lockstep, tick: int, acted: bool) -> None:
        waiting = set()
        for lag in self.lags:  # the members of tick - lag whose rows come with that lag
            peers = self.at_tick.get(tick - lag)
            members = peers.members if peers is not None else []
            waiting |= {peer for peer in members if peer != self.agent_id and self._heard(peer, tick - lag)
                        and (self.lag_of is None or self.lag_of(peer) == lag)}
        self._barrier(lockstep, tick, waiting, "agent", acted)
        self.swarm.refresh()

    def _resync(self, lockstep: Lockstep) -> None:
        """The whole tables of the peers whose rows were missed (the rows that follow keep them current)."""
        lockstep.unheard &= set(self.swarm.ids) - {self.agent_id}
        if not lockstep.unheard & set(self.membership.ids("agent")):
            return  # the peers missed are not back yet: asked once they are
        for _, m in self.bus.get(keys.q_table_all(self.bus.run_id), "table", timeout=0.5):
            if m["owner"] in lockstep.unheard:
                self.swarm.set_table(m["owner"], m["q"])
                # its rows up to then: older relayed ones lose
                self.swarm.stamps[self.swarm.index[m["owner"]]] = self._stamp_of(m) - 1
                lockstep.unheard.discard(m["owner"])
        self.swarm.refresh()


class IndependentShare(_Share):
    """No swarm table: Q' = Q_i, so eq. 2 is plain Q-learning and there is nothing to wait for."""

    def __init__(self, cfg: Config, bus: Bus, agent_id: str, q_local: np.ndarray):
        super().__init__(cfg, bus, agent_id, q_local[0])
        self.view = q_local  # (1, S, 3): the learner's own table, live

    def _resync(self, lockstep: Lockstep) -> None:
        lockstep.unheard.clear()  # nobody's rows are used: nothing to fetch


def carries_rows(cfg: Config) -> bool:
    """Whether the world carries the row messages of tick t to the agents inside its tick t + 1: with
    staleness >= 1 every agent decides at t + 1 on them at the earliest, so nothing is lost by waiting for the
    world's next tick, and an agent takes one message per tick instead of one per row message."""
    return cfg.links.staleness >= 1 and cfg.aggregation != "independent"


def subscribe_ticks_and_rows(cfg: Config, bus: Bus, box: Inbox) -> None:
    """The ticks (of the agent's own site) and the row messages an agent listens to, into its inbox (independent: the
    ticks alone). Carried by the world: the ticks and the rows it puts on `carry` before one, in one subscription, so
    in the world's order."""
    mode = cfg.aggregation
    site = agent_site(bus.node_id, cfg.sites) if cfg.sites > 1 else None  # its own site's world's ticks
    if carries_rows(cfg):
        carried = "qsw_rows" if mode == "coordinator" else "q_rows"
        bus.subscribe(keys.tick_all(bus.run_id, site), {"tick": "tick", "carry": carried}, box)
        return
    bus.subscribe(keys.tick(bus.run_id, site), "tick", box)
    if mode == "coordinator":
        bus.subscribe(keys.qsw(bus.run_id), "qsw_rows", box)
    elif mode in ("p2p", "relay"):
        bus.subscribe(keys.q_rows_all(bus.run_id), "q_rows", box)


def create_share(cfg: Config, bus: Bus, membership: Membership, agent_id: str, q_local: np.ndarray,
                 q_swarm: np.ndarray | None, peers: dict[str, np.ndarray]) -> _Share:
    """q_local (1, S, 3) the learner's table; q_swarm the coordinator's Q_sw at start; peers' tables at start."""
    if cfg.aggregation == "coordinator":
        return CoordinatorShare(cfg, bus, agent_id, q_local[0], q_swarm)
    if cfg.aggregation in ("p2p", "relay"):
        return PeerShare(cfg, bus, membership, agent_id, q_local[0], peers)
    return IndependentShare(cfg, bus, agent_id, q_local)
