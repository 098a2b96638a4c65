"""`Membership`: who is in a run, from the liveliness tokens `qrts/<run>/alive/<role>/<id>`.

    members = Membership(bus, on_change=lambda event, m: print(event, m.role, m.node_id))
    members.wait_for("agent", 4, timeout=10.0)
    [m.node_id for m in members.current("agent")]

A token vanishes ~2-40 ms after its process is killed, and one lease (1 s by default, see
session.py) after its process hangs (SIGSTOP) or its link breaks. A liveliness subscriber with
history=True reports the tokens present at declaration; the initial `get` makes the view complete
when the constructor returns (the subscriber's history may arrive a little later).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable

import zenoh

from qrts_swarm.bus import keys
from qrts_swarm.bus.node import Bus

log = logging.getLogger("qrts_swarm.bus")


@dataclass
class Member:
    """One node seen on the bus; `left` is None while its token is alive. Times are time.time() s."""

    role: str
    node_id: str
    joined: float
    left: float | None = None

    @property
    def alive(self) -> bool:
        return self.left is None


ChangeCallback = Callable[[str, Member], None]  # ("joined" | "left", member)


class Membership:
    """A live view of the run's members by role, with joined/left times and a change callback."""

    def __init__(self, bus: Bus, on_change: ChangeCallback | None = None, *, initial_timeout: float = 0.5):
        self.run_id = bus.run_id
        self._on_change = on_change
        self._cond = threading.Condition()
        self._members: dict[tuple[str, str], Member] = {}  # latest record per (role, id)
        self._history: list[Member] = []  # every record, including the ones that left
        self._events = 0  # the subscriber's samples so far
        self._touched: dict[tuple[str, str], int] = {}  # each member's last sample from the subscriber (its number)
        self._ids: dict[str, list[str]] = {}  # role -> its live ids, sorted; rebuilt after a change, not per call
        liveliness = bus.session.liveliness()
        selector = keys.alive_all(self.run_id)
        self._subscriber = liveliness.declare_subscriber(selector, self._on_sample, history=True)
        self._liveliness, self._selector = liveliness, selector
        self.refresh(initial_timeout)

    def refresh(self, timeout: float = 0.5) -> None:
        """Ask for the live tokens again: with 70 processes starting on 2 cores a world's subscriber was seen to miss
        some agents' tokens that other worlds had, or to say them gone (docs/operations.md), and a `get` finds them.
        A reply counts unless the subscriber told of that member after the get was sent (then it is newer)."""
        with self._cond:
            asked = self._events
        for reply in self._liveliness.get(self._selector, timeout=timeout):
            if reply.ok is not None:
                self._apply(str(reply.ok.key_expr), joined=True, asked=asked)

    def current(self, role: str | None = None) -> list[Member]:
        """Members whose token is alive now (of `role`, or all), sorted by role then id."""
        with self._cond:
            return sorted((m for m in self._members.values() if m.alive and role in (None, m.role)),
                          key=lambda m: (m.role, m.node_id))

    def ids(self, role: str) -> list[str]:
        """The live ids of `role`, sorted (a barrier asks every poll: the sort runs once per change of the roster)."""
        with self._cond:
            ids = self._ids.get(role)
            if ids is None:
                ids = self._ids[role] = sorted(m.node_id for m in self._members.values() if m.alive and m.role == role)
            return list(ids)

    def history(self) -> list[Member]:
        """Every membership record in the order seen (a node that rejoins has two)."""
        with self._cond:
            return list(self._history)

    def wait_for(self, role: str, count: int, timeout: float) -> bool:
        """Block until at least `count` live members of `role` (True) or `timeout` seconds (False)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while sum(1 for m in self._members.values() if m.alive and m.role == role) < count:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return True

    def wait_gone(self, role: str, node_id: str, timeout: float) -> bool:
        """Block until (role, node_id) is not alive (True) or `timeout` seconds (False)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while (m := self._members.get((role, node_id))) is not None and m.alive:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return True

    def close(self) -> None:
        """Stop watching (the Bus's session.close() also does this)."""
        self._subscriber.undeclare()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self._apply(str(sample.key_expr), joined=sample.kind == zenoh.SampleKind.PUT)

    def _apply(self, key: str, *, joined: bool, asked: int | None = None) -> None:
        """A sample of the subscriber (asked None) or a reply to a get sent after its `asked` samples."""
        try:
            parsed = keys.parse(key)
        except keys.BadKey:
            return
        if parsed.channel != "alive" or parsed.run_id != self.run_id:
            return
        ident = (parsed.role, parsed.node_id)
        now = time.time()
        with self._cond:
            if asked is not None and self._touched.get(ident, 0) > asked:
                return  # a get reply older than what the subscriber told us since the get went out
            if asked is None:
                self._events += 1
                self._touched[ident] = self._events
            member = self._members.get(ident)
            if joined and (member is None or not member.alive):
                member = Member(parsed.role, parsed.node_id, joined=now)
                self._members[ident] = member
                self._history.append(member)
                event = "joined"
            elif not joined and member is not None and member.alive:
                member.left = now
                event = "left"
            else:
                return
            self._ids.pop(parsed.role, None)
            self._cond.notify_all()
        if self._on_change is not None:
            try:
                self._on_change(event, member)
            except Exception:  # a callback bug must not break Zenoh's thread
                log.exception("membership callback failed on %s %s", event, key)
