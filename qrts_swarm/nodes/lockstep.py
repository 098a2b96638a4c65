"""The lockstep barrier every node waits at: one object over an inbox, the membership and a deadline.

    lockstep = Lockstep(box, membership, node.stop, deadline_s, world_starts, lag=0)
    message = lockstep.next_tick(apply)              # agents, coordinator: the next `tick`, in order
    lockstep.barrier(t, waiting, "agent", apply)     # every live sender's message due at tick t

What a barrier waits for: every live sender's message of tick t (a sender whose token vanished is
no longer waited for), or the deadline (the silent senders are counted in `missed` and kept in
`unheard`), or a `tick` message newer than t + slack (the world moved on), or `until` (the world's
realtime clock), or the node's stop. Messages of ticks not reached yet are kept aside and applied
when their tick comes (at most one per kind, sender and tick, and no further than `keep_ahead` ticks
ahead: a flood of future or duplicate messages is dropped and counted in `dropped`, so memory stays
bounded); messages of older ticks are applied at once and counted in `late`. With `lag` L (the link
model's delay or staleness) a message of tick u is due at tick u + L: kept until then, and the barrier of
tick t waits for the messages due at t (`lag_of(sender)`: L per sender, for a delay per pair of sites).
`apply(message, on_time)` returns False for a message it refused (counted by the bus), which then
ticks nobody off; `on_time` is True for the first message of tick t from a sender still waited for.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, Callable

from qrts_swarm.bus import Bus, Inbox, Membership, keys

log = logging.getLogger("qrts_swarm.nodes.lockstep")
POLL_S = 0.02  # how long a barrier wait blocks before it re-checks liveliness and the deadline
TICK_POLL_S = 0.25  # how long next_tick waits before it returns None (the loop's idle work runs then)
DEFAULT_DEADLINE_S = 2.0  # lockstep: a silent live member is skipped after this long
KEEP_AHEAD = 4  # ticks: a row message this far ahead of the node's tick can be legitimate (peers run ahead)
MAX_KEPT = 10_000  # messages kept aside at most (a late joiner's rows before its first tick)

Message = dict[str, Any]
Apply = Callable[[Message, bool], bool]


def sender(message: Message) -> str:
    """Who sent a message the barrier waits for: an agent's `act` or `q_rows` name it; `qsw_rows` is the coordinator's;
    a `roster`, its site's world."""
    if message["kind"] == "roster":
        return keys.site_world_id(message["site"])
    return message.get("agent", keys.COORDINATOR_ID)


class WorldStarts:
    """A Membership callback counting world (re)starts: a restarted world replays ticks from its snapshot,
    so a node resets its tick order (and its bus's tick window) when `count` moves. `world`: count only that
    world's (an agent's own site's), else any world that joins while no other is alive (with sites, a world that
    comes back beside live ones joins their tick: nothing replays). `membership`: set once it is built."""

    def __init__(self, bus: Bus, world: str | None = None):
        self.bus, self.count, self.world = bus, 0, world
        self.membership: Membership | None = None

    def __call__(self, event: str, member) -> None:
        if event != "joined" or member.role != "world" or self.world not in (None, member.node_id):
            return
        if self.world is None and self.membership is not None and set(self.membership.ids("world")) - {member.node_id}:
            return
        self.bus.tick_guard.current = None  # the window restarts from the world's first tick
        self.count += 1


class Lockstep:
    """Ticks in order and the per-tick barrier over one inbox (see the module docstring)."""

    def __init__(self, box: Inbox, membership: Membership, stop: threading.Event, deadline_s: float,
                 world_starts: WorldStarts | None = None, name: str = "node", keep_ahead: int = KEEP_AHEAD,
                 lag: int = 0, lag_of: Callable[[str], int] | None = None):
        self.box, self.membership, self.stop, self.deadline_s = box, membership, stop, deadline_s
        self.name, self.keep_ahead, self.lag, self.lag_of = name, keep_ahead, lag, lag_of  # lag: lag_of's longest
        self.current = -1  # the newest tick handed out by next_tick
        self.kept: dict[tuple, Message] = {}  # messages of ticks not reached yet, by (kind, sender, tick)
        self.dropped = 0  # messages too far ahead, or duplicates of a kept one
        self.next: Message | None = None  # a tick that arrived while waiting at a barrier
        self.late = self.missed = 0
        self.unheard: set[str] = set()  # senders whose message of some tick was missed
        self.gap = False  # ticks were skipped or replay (a partition, a jump, a restart): what this node sent may be lost
        self.idle = False  # the last next_tick saw no message at all
        self.restarts = 0  # world restarts seen: tick numbers replay from the world's snapshot after each
        self._world_starts = world_starts
        self._starts_seen = world_starts.count if world_starts is not None else 0
        self._after_restart = False

    def next_tick(self, apply: Apply) -> Message | None:
        """The next `tick` message newer than every one before, or None (nothing for a while, or another
        message: applied if its tick is reached, else kept)."""
        if self._world_starts is not None and self._world_starts.count != self._starts_seen:
            self._starts_seen = self._world_starts.count  # a restarted world counts from its snapshot again
            self._after_restart = self.current >= 0  # mid-run: rows kept, or carried by the world that died, are gone
            self.current, self.kept, self.next = -1, {}, None
            self.restarts += 1
        if self.next is not None:
            message, self.next = self.next, None
        else:
            item = self.box.get(TICK_POLL_S)
            self.idle = item is None
            if item is None:
                return None
            message = item[1]
        if message["kind"] != "tick":
            self._take(message, apply)
            return None
        if message["tick"] <= self.current:
            return None
        if (self.current >= 0 and message["tick"] > self.current + 1) or self._after_restart:
            # ticks never seen (a partition), or a restarted world: their senders' tables are re-fetched
            self.unheard |= set(message.get("swarm", message["agents"])) | {keys.COORDINATOR_ID}
            self._after_restart, self.gap = False, True
        self.current = message["tick"]
        return message

    def due(self, message: Message) -> int:
        """The tick whose barrier uses a row message: its tick plus its sender's lag."""
        return message["tick"] + (self.lag if self.lag_of is None else self.lag_of(sender(message)))

    def hold(self, messages: list[Message], apply: Apply) -> None:
        """Row messages carried inside the tick just handed out (staleness >= 1): each waits for its turn
        (its tick + lag) like a message that came on its own, or, if that turn has passed, is applied now."""
        for message in messages:
            if self.due(message) >= self.current:
                self._keep(message, self.current)
            else:
                apply(message, False)

    def settle(self, tick: int, waiting: set[str], apply: Apply) -> set[str]:
        """The barrier of `tick` without a wait (the rows came carried in the tick: there is nothing more to
        wait for): apply_kept(tick), then the senders still missing, counted as a barrier counts them."""
        self.apply_kept(tick, apply, waiting)
        return self._missing(waiting) if waiting else waiting

    def _take(self, message: Message, apply: Apply) -> None:
        if self.due(message) > self.current:
            self._keep(message, self.current)
        else:  # after its tick's barrier: still applied (an agent's own rows come back here too)
            apply(message, False)

    def _keep(self, message: Message, tick: int) -> None:
        """Keep a message not due yet at the barrier of `tick`; before the first tick past the lag (a late joiner) any
        tick is kept."""
        key = (message["kind"], sender(message), message["tick"])
        too_far = tick - self.lag >= 0 and message["tick"] > tick + self.keep_ahead
        if too_far or key in self.kept or len(self.kept) >= MAX_KEPT:
            self.dropped += 1
            return
        self.kept[key] = message

    def _later(self, tick: int) -> set[str]:
        """The senders of a kept message due after `tick`: one publisher's messages arrive in order, so a sender
        awaited at `tick` with a later one kept lost the awaited one (the staleness barrier stops waiting for it)."""
        return {sender(m) for m in self.kept.values() if self.due(m) > tick}

    def apply_kept(self, upto: int, apply: Apply, waiting: set[str] | None = None) -> None:
        """Apply the kept messages due at ticks <= `upto` in arrival order; those due at `upto` tick their sender
        off `waiting`."""
        due = [key for key, message in self.kept.items() if self.due(message) <= upto]
        for key in due:
            message = self.kept.pop(key)
            on_time = waiting is not None and self.due(message) == upto and sender(message) in waiting
            if apply(message, on_time) and on_time:
                waiting.discard(sender(message))

    def barrier(self, tick: int, waiting: set[str], role: str, apply: Apply, *, slack: int = 0,
                until: float | None = None, grace_s: float | None = None) -> set[str]:
        """apply_kept(tick) then wait(tick): returns the senders still missing (empty when complete)."""
        self.apply_kept(tick, apply, waiting)
        return self.wait(tick, waiting, role, apply, slack=slack, until=until, grace_s=grace_s)

    def wait(self, tick: int, waiting: set[str], role: str, apply: Apply, *, slack: int = 0,
             until: float | None = None, grace_s: float | None = None) -> set[str]:
        """Wait for a message due at `tick` from every sender in `waiting` that is alive in `role` (see the module
        docstring); `slack` = how many ticks ahead the world may be (1: this node's own answer is out);
        `grace_s` replaces the deadline, and the wait also ends once every awaited sender's later message is in
        (staleness: a row already K ticks old is not waited for long)."""
        deadline = time.monotonic() + (self.deadline_s if grace_s is None else grace_s)
        next_check = time.monotonic() + POLL_S
        later = self._later(tick) if grace_s is not None else set()  # kept only grows while waiting: added to below
        while waiting and not self.stop.is_set():
            now = time.monotonic()
            if until is not None and now >= until:
                return waiting
            item = self.box.get(POLL_S if until is None else max(0.0, min(POLL_S, until - now)))
            if item is not None and self._moved_on(item[1], tick, waiting, apply, slack):
                return self._missing(waiting)
            if grace_s is not None and item is not None and self._kept_later(item[1], tick):
                later.add(sender(item[1]))
            if grace_s is not None and waiting and waiting <= later:
                return self._missing(waiting)
            if item is None or time.monotonic() >= next_check:  # on a timer too: a flood must not hide the deadline
                next_check = time.monotonic() + POLL_S
                alive = set(self.membership.ids(role))
                self.unheard |= waiting - alive  # gone: not waited for, but what it sent may be lost
                waiting &= alive
                if waiting and until is None and time.monotonic() > deadline:
                    if grace_s is None:
                        log.warning("%s: tick %d: nothing from %s within %.1f s", self.name, tick, sorted(waiting),
                                    self.deadline_s)
                    return self._missing(waiting)
        return waiting

    def _kept_later(self, message: Message, tick: int) -> bool:
        """Whether `message`, just taken at the barrier of `tick`, is a row message of a later tick now kept."""
        return message["kind"] != "tick" and self.due(message) > tick and \
            self.kept.get((message["kind"], sender(message), message["tick"])) is message

    def _moved_on(self, message: Message, tick: int, waiting: set[str], apply: Apply, slack: int) -> bool:
        """Take one message at the barrier of `tick`; True if it says the world moved on without us."""
        if message["kind"] == "tick":
            if message["tick"] > tick:
                self.next = message
                return message["tick"] > tick + slack
            return False
        due = self.due(message)
        if due > tick:
            self._keep(message, tick)
            return False
        on_time = due == tick and sender(message) in waiting
        if apply(message, on_time):
            if on_time:
                waiting.discard(sender(message))
            elif due < tick:
                self.late += 1
        return False

    def _missing(self, waiting: set[str]) -> set[str]:
        self.missed += 1
        self.unheard |= waiting
        return waiting
