"""How an agent process keeps its swarm view Q_sw: one small object per aggregation mode.

    subscribe_rows(cfg.aggregation, bus, box)     # before the warm start: no row published after it is missed
    share = create_share(cfg.aggregation, bus, membership, agent_id, learners.q_local, q_swarm, peers)
    share.begin(tick_message, lockstep)    # this tick's members; rows of earlier ticks kept aside
    share.send_own(t, states)              # `q_rows` t: the rows eq. 2 changed (always one message)
    share.wait_rows(lockstep, t, acted)    # the barrier: the view is the engine's after tick t
    share.resync_if_due(lockstep)          # anti-entropy after a missed row message
    share.view                             # (S, 3) what decide() reads (independent: (1, S, 3) = Q_i)

coordinator: the view is Q_sw as the coordinator's `qsw_rows` set it. p2p: eq. 3 over every live
listed peer's `q_rows` (within comm_range when the tick carries `in_range`). independent: Q' = Q_i,
plain Q-learning, nothing to wait for. Missed row messages are re-fetched by query at most once per
RESYNC_EVERY_S, never otherwise, so a fault-free lockstep run is unchanged.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from qrts_swarm.bus import Bus, Inbox, Membership, keys
from qrts_swarm.core.qrts import MemberTables
from qrts_swarm.nodes.lockstep import Lockstep
from qrts_swarm.nodes.run_config import from_member

RESYNC_EVERY_S = 1.0  # how often the rows of missed row messages are re-fetched by query
NO_ROWS = np.zeros(0, dtype=np.int64)


class _Share:
    """The part every mode shares: sending own rows, the resync timer."""

    def __init__(self, bus: Bus, agent_id: str, q_own: np.ndarray):
        self.bus, self.agent_id, self.q_own = bus, agent_id, q_own
        self.rows_key = keys.q_rows(bus.run_id, agent_id)
        bus.publisher(self.rows_key)
        self.resyncs = 0
        self._last_resync = time.monotonic()

    def send_own(self, tick: int, states: np.ndarray) -> None:
        self.bus.put(self.rows_key, "q_rows", tick=tick, agent=self.agent_id, states=states, values=self.q_own[states])

    def resync_if_due(self, lockstep: Lockstep) -> None:
        if lockstep.unheard and time.monotonic() - self._last_resync >= RESYNC_EVERY_S:
            self._last_resync = time.monotonic()
            self.resyncs += 1
            self._resync(lockstep)

    def begin(self, message: dict[str, Any], lockstep: Lockstep) -> None:
        lockstep.apply_kept(message["tick"] - 1, self.apply)

    def apply(self, message: dict[str, Any], on_time: bool) -> bool:
        return True

    def wait_rows(self, lockstep: Lockstep, tick: int, acted: bool) -> None:
        pass

    def _resync(self, lockstep: Lockstep) -> None:
        pass


class CoordinatorShare(_Share):
    """The view is the coordinator's Q_sw: its `qsw_rows` t are the barrier of tick t."""

    def __init__(self, bus: Bus, agent_id: str, q_own: np.ndarray, q_swarm: np.ndarray | None):
        super().__init__(bus, agent_id, q_own)
        self.view = np.array(q_swarm if q_swarm is not None else q_own)

    def apply(self, message: dict[str, Any], on_time: bool) -> bool:
        self.view[message["states"]] = message["values"]
        return True

    def wait_rows(self, lockstep: Lockstep, tick: int, acted: bool) -> None:
        lockstep.barrier(tick, {keys.COORDINATOR_ID}, "coordinator", self.apply, slack=int(acted))

    def _resync(self, lockstep: Lockstep) -> None:
        """The whole Q_sw again (`qsw/table`)."""
        replies = self.bus.get(keys.qsw_table(self.bus.run_id), "table", timeout=0.5)
        if replies:
            self.view[:] = replies[0][1]["q"]
            lockstep.unheard.clear()


class PeerShare(_Share):
    """The view is eq. 3 over the peers' latest rows (and this agent's own)."""

    def __init__(self, bus: Bus, membership: Membership, agent_id: str, q_own: np.ndarray,
                 peers: dict[str, np.ndarray]):
        super().__init__(bus, agent_id, q_own)
        self.membership = membership
        self.swarm = MemberTables()
        for peer, table in peers.items():
            self.swarm.add(peer, table)
        self.swarm.add(agent_id, q_own)
        self.view = self.swarm.view
        self.members: list[str] = []
        self.in_range: np.ndarray | None = None  # this agent's row of the tick's in-range matrix

    def begin(self, message: dict[str, Any], lockstep: Lockstep) -> None:
        self.members = message["agents"]
        self.in_range = message["in_range"][self.members.index(self.agent_id)] if "in_range" in message else None
        super().begin(message, lockstep)
        self.swarm.refresh()

    def apply(self, message: dict[str, Any], on_time: bool) -> bool:
        sender = message["agent"]
        if sender == self.agent_id or not self._reaches_me(sender):
            return True  # heard (it ticks the sender off), not used
        if not from_member(self.bus, self.membership, sender, self.members, self.swarm.index):
            return False
        self.swarm.set_rows(sender, message["states"], message["values"])
        return True

    def _reaches_me(self, sender: str) -> bool:
        if self.in_range is None:
            return True
        try:
            return bool(self.in_range[self.members.index(sender)])
        except ValueError:
            return False

    def send_own(self, tick: int, states: np.ndarray) -> None:
        super().send_own(tick, states)
        self.swarm.set_rows(self.agent_id, states, self.q_own[states])

    def wait_rows(self, lockstep: Lockstep, tick: int, acted: bool) -> None:
        lockstep.barrier(tick, set(self.members) - {self.agent_id}, "agent", self.apply, slack=int(acted))
        self.swarm.refresh()

    def _resync(self, lockstep: Lockstep) -> None:
        """The whole tables of the peers whose rows were missed (the rows that follow keep them current)."""
        for _, m in self.bus.get(keys.q_table_all(self.bus.run_id), "table", timeout=0.5):
            if m["owner"] in lockstep.unheard and m["owner"] != self.agent_id:
                self.swarm.set_table(m["owner"], m["q"])
                lockstep.unheard.discard(m["owner"])
        lockstep.unheard &= set(self.membership.ids("agent"))  # a departed peer has nothing more to send
        self.swarm.refresh()


class IndependentShare(_Share):
    """No swarm table: Q' = Q_i, so eq. 2 is plain Q-learning and there is nothing to wait for."""

    def __init__(self, bus: Bus, agent_id: str, q_local: np.ndarray):
        super().__init__(bus, agent_id, q_local[0])
        self.view = q_local  # (1, S, 3): the learner's own table, live


def subscribe_rows(mode: str, bus: Bus, box: Inbox) -> None:
    """The row messages `mode` listens to, into the agent's inbox (independent: none)."""
    if mode == "coordinator":
        bus.subscribe(keys.qsw(bus.run_id), "qsw_rows", box)
    elif mode == "p2p":
        bus.subscribe(keys.q_rows_all(bus.run_id), "q_rows", box)


def create_share(mode: str, bus: Bus, membership: Membership, agent_id: str, q_local: np.ndarray,
                 q_swarm: np.ndarray | None, peers: dict[str, np.ndarray]) -> _Share:
    """q_local (1, S, 3) the learner's table; q_swarm the coordinator's Q_sw at start; peers' tables at start."""
    if mode == "coordinator":
        return CoordinatorShare(bus, agent_id, q_local[0], q_swarm)
    if mode == "p2p":
        return PeerShare(bus, membership, agent_id, q_local[0], peers)
    return IndependentShare(bus, agent_id, q_local)
