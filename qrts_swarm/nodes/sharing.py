"""How an agent process keeps its swarm view Q_sw: one small object per aggregation mode.

    subscribe_rows(cfg, bus, box)     # before the warm start: no row published after it is missed
    share = create_share(cfg, bus, membership, agent_id, learners.q_local, q_swarm, peers)
    share.begin(tick_message, lockstep)    # this tick's members; rows of earlier ticks kept aside
    share.send_own(t, states)              # `q_rows` t: the rows eq. 2 changed (always one message)
    share.wait_rows(lockstep, t, acted)    # the barrier: the view is the engine's after tick t
    share.resync_if_due(lockstep)          # anti-entropy after a missed row message
    share.view                             # (S, 3) what decide() reads (independent: (1, S, 3) = Q_i)

coordinator: the view is Q_sw as the coordinator's `qsw_rows` set it. p2p: eq. 3 over every live
listed peer's `q_rows` (within comm_range when the tick carries `in_range`). relay: p2p whose `q_rows`
also forward rows of other agents' tables, each with its origin and origin tick (the newest per origin
and state is kept). independent: Q' = Q_i, plain Q-learning, nothing to wait for.
The link model (core/links.py) is the in-process engine's (engine/swarm_views.py): a row message it
drops is ignored when it arrives and never waited for, and rows of tick u are used at tick u + lag.
With links.staleness K > 0 the rows of tick t come carried inside the world's tick t + 1 (`carries_rows`:
no delivery per row message and agent); a row the world did not have then is decided without, applied when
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
from qrts_swarm.nodes.lockstep import KEEP_AHEAD, Lockstep
from qrts_swarm.nodes.run_config import agent_index, from_member

RESYNC_EVERY_S = 1.0  # how often the rows of missed row messages are re-fetched by query
STALE_GRACE_S = 0.1  # staleness K > 0: how long a row may be late after its K ticks before it is skipped
NO_ROWS = np.zeros(0, dtype=np.int64)
RELAY_FIELDS = ("relay_origins", "relay_states", "relay_values", "relay_ticks")


class _Share:
    """The part every mode shares: sending own rows, the link model, the barrier's tick, the resync timer."""

    def __init__(self, cfg: Config, bus: Bus, agent_id: str, q_own: np.ndarray):
        self.bus, self.agent_id, self.q_own = bus, agent_id, q_own
        self.links, self.me = LinkModel(cfg.links, cfg.seed), agent_index(agent_id)
        self.lag, self.staleness, self.carried = self.links.lag, cfg.links.staleness, carries_rows(cfg)
        self.rows_key = keys.q_rows(bus.run_id, agent_id)
        bus.publisher(self.rows_key)
        self.resyncs = self.skipped = 0
        self._last_resync = time.monotonic()
        self._skipped_at: int | None = None  # the tick of the oldest row skipped since the last resync

    def send_own(self, tick: int, states: np.ndarray) -> None:
        self.bus.put(self.rows_key, "q_rows", tick=tick, agent=self.agent_id, states=states, values=self.q_own[states])

    def resync_if_due(self, lockstep: Lockstep) -> None:
        now = time.monotonic()
        stale_due = self._skipped_at is not None and lockstep.current - self._skipped_at >= self.staleness
        if lockstep.unheard and (stale_due or now - self._last_resync >= RESYNC_EVERY_S) \
                and now - self._last_resync >= STALE_GRACE_S:  # at most one blocking query per grace
            self._last_resync, self._skipped_at = now, None
            self.resyncs += 1
            self._resync(lockstep)

    def begin(self, message: dict[str, Any], lockstep: Lockstep) -> None:
        lockstep.apply_kept(message["tick"] - 1 - self.lag, self.apply)

    def apply(self, message: dict[str, Any], on_time: bool) -> bool:
        return True

    def wait_rows(self, lockstep: Lockstep, tick: int, acted: bool) -> None:
        pass

    def _barrier(self, lockstep: Lockstep, tick: int, waiting: set[str], role: str, acted: bool) -> None:
        """Wait for the rows of tick - lag from `waiting` (the senders whose message the link model delivers)."""
        sent = tick - self.lag
        if sent < 0:
            return
        if self.carried:  # what the world's ticks carried is all there is
            missing = lockstep.settle(sent, waiting, self.apply)
        else:
            missing = lockstep.barrier(sent, waiting, role, self.apply, slack=self.lag + int(acted),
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
        self.view = np.array(q_swarm if q_swarm is not None else q_own)

    def _delivered(self, tick: int) -> bool:
        return bool(self.links.delivered(COORDINATOR, self.me, "qsw_rows", tick)[0])


    def apply(self, message: dict[str, Any], on_time: bool) -> bool:
        if self.links.lossless or self._delivered(message["tick"]):
            self.view[message["states"]] = message["values"]
        return True

    def wait_rows(self, lockstep: Lockstep, tick: int, acted: bool) -> None:
        sent = tick - self.lag
        heard = self.links.lossless or self._delivered(sent)
        self._barrier(lockstep, tick, {keys.COORDINATOR_ID} if heard else set(), "coordinator", acted)

    def _resync(self, lockstep: Lockstep) -> None:
        """The whole Q_sw again (`qsw/table`)."""
        replies = self.bus.get(keys.qsw_table(self.bus.run_id), "table", timeout=0.5)
        if replies:
            self.view[:] = replies[0][1]["q"]
            lockstep.unheard.clear()


class PeerShare(_Share):
    """The view is eq. 3 over the rows heard of every agent's table (and this agent's own); `relay`: the
    messages also forward rows heard of others, and the newest row per (origin, state) is kept."""

    def __init__(self, cfg: Config, bus: Bus, membership: Membership, agent_id: str, q_own: np.ndarray,
                 peers: dict[str, np.ndarray]):
        super().__init__(cfg, bus, agent_id, q_own)
        self.membership, self.relay = membership, cfg.aggregation == "relay"
        self.swarm = MemberTables()
        for peer, table in peers.items():
            self.swarm.add(peer, table)
        self.swarm.add(agent_id, q_own)
        self.view = self.swarm.view
        self.ticks: dict[str, np.ndarray] = {}  # origin -> the origin tick of each row held (-1: start table)
        self.members: list[str] = []
        self.at_tick: dict[int, tuple[list[str], np.ndarray | None]] = {}  # tick -> (members, my in_range row)
        self.accepted: dict[tuple[str, int], None] = {}  # (origin, state) applied since the last send (relay)
        self.world_restarts = 0

    def begin(self, message: dict[str, Any], lockstep: Lockstep) -> None:
        if lockstep.restarts != self.world_restarts:  # ticks replay from the world's snapshot: newer rows may
            self.world_restarts = lockstep.restarts   # carry smaller ticks, so every held row may be replaced
            self.ticks.clear()
            self.at_tick.clear()
            self.accepted.clear()
        t, self.members = message["tick"], message["agents"]
        row = message["in_range"][self.members.index(self.agent_id)] if "in_range" in message else None
        self.at_tick[t] = (self.members, row)
        for old in [u for u in self.at_tick if u < t - self.lag - KEEP_AHEAD]:
            del self.at_tick[old]
        super().begin(message, lockstep)
        self.swarm.refresh()

    def _heard(self, sender: str, tick: int) -> bool:
        """Whether the link model delivers `sender`'s message of `tick` to this agent (range, loss, partitions)."""
        members, row = self.at_tick.get(tick, (None, None))
        if members is None or sender not in members:
            return members is None and self.links.lossless  # a tick before this agent's first: p2p as it was
        if row is not None and not row[members.index(sender)]:
            return False
        return self.links.lossless or bool(self.links.delivered(agent_index(sender), self.me, "q_rows", tick)[0])

    def _origin_ticks(self, origin: str) -> np.ndarray:
        if origin not in self.ticks:
            self.ticks[origin] = np.full(N_STATES, -1, dtype=np.int64)
        return self.ticks[origin]

    def _take(self, origin: str, states: np.ndarray, values: np.ndarray, origin_ticks: np.ndarray) -> None:
        """Rows of `origin`'s table, each kept only if newer than the one held."""
        held = self._origin_ticks(origin)
        newer = origin_ticks > held[states]
        if newer.any():
            states, origin_ticks = states[newer], origin_ticks[newer]
            held[states] = origin_ticks
            self.swarm.set_rows(origin, states, values[newer])
            if self.relay:
                self.accepted.update(((origin, int(s)), None) for s in states)

    def apply(self, message: dict[str, Any], on_time: bool) -> bool:
        sender, tick = message["agent"], message["tick"]
        if sender == self.agent_id or not self._heard(sender, tick):
            return True  # heard (it ticks the sender off), not used
        if not from_member(self.bus, self.membership, sender, self.members, self.swarm.index):
            return False
        relayed = [name in message for name in RELAY_FIELDS]
        if any(relayed) and not all(relayed):
            self.bus.reject("missing_field", f"q_rows from {sender!r}: relay fields come all four or none")
            return False
        self._take(sender, message["states"], message["values"], np.full(message["states"].size, tick))
        if all(relayed) and self.relay:
            self._take_relayed(sender, message)
        return True

    def _take_relayed(self, sender: str, message: dict[str, Any]) -> None:
        origins, ticks = message["relay_origins"], message["relay_ticks"]
        if ticks.size and ticks.max() > message["tick"]:
            self.bus.reject("future_tick", f"q_rows from {sender!r} relays a row newer than its own tick")
            return
        by_origin: dict[str, list[int]] = {}
        for k, origin in enumerate(origins):
            by_origin.setdefault(origin, []).append(k)
        for origin, rows in by_origin.items():
            if origin == self.agent_id:
                continue  # this agent's own rows are never overwritten
            if origin not in self.swarm.index and origin not in self.members:
                self.bus.reject("unknown_sender", f"q_rows from {sender!r} relays rows of {origin!r}, not a member")
                continue
            rows = np.asarray(rows)
            self._take(origin, message["relay_states"][rows], message["relay_values"][rows], ticks[rows])

    def send_own(self, tick: int, states: np.ndarray) -> None:
        self.swarm.set_rows(self.agent_id, states, self.q_own[states])
        self._origin_ticks(self.agent_id)[states] = tick
        if not self.relay:
            return super().send_own(tick, states)
        sweep = tick % N_STATES  # every origin's row of one state in turn (engine/swarm_views.PeerViews._sweep)
        rows = list(self.accepted) + [(o, sweep) for o, held in self.ticks.items() if held[sweep] >= 0]
        self.accepted.clear()
        index = self.swarm.index
        self.bus.put(self.rows_key, "q_rows", tick=tick, agent=self.agent_id, states=states, values=self.q_own[states],
                     relay_origins=[o for o, _ in rows], relay_states=np.array([s for _, s in rows], dtype=np.int64),
                     relay_values=self.swarm.tables[[index[o] for o, _ in rows], [s for _, s in rows]].reshape(-1, 3),
                     relay_ticks=np.array([self.ticks[o][s] for o, s in rows], dtype=np.int64))

    def wait_rows(self, lockstep: Lockstep, tick: int, acted: bool) -> None:
        members, _ = self.at_tick.get(tick - self.lag, ([], None))
        waiting = {peer for peer in members if peer != self.agent_id and self._heard(peer, tick - self.lag)}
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
                self._origin_ticks(m["owner"])[:] = m["tick"] - 1  # its rows up to then: older relayed ones lose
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


def subscribe_rows(cfg: Config, bus: Bus, box: Inbox) -> None:
    """The row messages an agent listens to, into its inbox (independent, or carried by the world: none)."""
    mode = cfg.aggregation
    if carries_rows(cfg):
        return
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
