"""The lockstep barrier (nodes/lockstep.py) on its own: an Inbox filled by hand, a stand-in membership."""

from __future__ import annotations

import threading
import time

from qrts_swarm.bus import Inbox
from qrts_swarm.nodes.lockstep import KEEP_AHEAD, Lockstep


class Alive:
    """The one Membership method the barrier calls."""

    def __init__(self, *ids: str):
        self.alive = set(ids)

    def ids(self, role: str) -> list[str]:
        return sorted(self.alive)


def rows(agent: str, tick: int) -> tuple[str, dict]:
    return "k", {"kind": "q_rows", "agent": agent, "tick": tick}


def test_a_barrier_applies_kept_rows_then_waits_and_counts_late_ones():
    box, applied = Inbox(), []
    lockstep = Lockstep(box, Alive("a1", "a2"), threading.Event(), deadline_s=1.0)
    lockstep.current = 4
    for item in (rows("a1", 5), rows("a2", 3), rows("a2", 5)):
        box(*item)
    lockstep.next_tick(lambda m, on_time: applied.append((m["agent"], m["tick"], on_time)) or True)  # a1's row of 5
    missing = lockstep.barrier(5, {"a1", "a2"}, "agent",
                               lambda m, on_time: applied.append((m["agent"], m["tick"], on_time)) or True)
    assert missing == set() and lockstep.late == 1
    assert applied == [("a1", 5, True), ("a2", 3, False), ("a2", 5, True)]


def test_future_and_duplicate_messages_are_bounded():
    box = Inbox()
    lockstep = Lockstep(box, Alive("a1"), threading.Event(), deadline_s=0.2)
    lockstep.current = 10
    for tick in range(11, 11 + 1000):
        box(*rows("a1", tick))
        box(*rows("a1", tick))
    while lockstep.next_tick(lambda m, on_time: True) is None and len(box):
        pass
    assert len(lockstep.kept) == KEEP_AHEAD and lockstep.dropped == 2000 - KEEP_AHEAD


def test_a_flood_does_not_hide_the_deadline():
    box, stop = Inbox(), threading.Event()
    lockstep = Lockstep(box, Alive("a1", "a2"), stop, deadline_s=0.3)

    def flood():  # a stream of refused messages, far faster than the barrier's poll
        while not stop.is_set():
            box("k", {"kind": "q_rows", "agent": "forged", "tick": 0})
            time.sleep(0.001)

    threading.Thread(target=flood, daemon=True).start()
    start = time.monotonic()
    missing = lockstep.wait(0, {"a1", "a2"}, "agent", lambda m, on_time: False)
    stop.set()
    assert missing == {"a1", "a2"} and lockstep.missed == 1 and lockstep.unheard == {"a1", "a2"}
    assert time.monotonic() - start < 5.0  # ended by its deadline, not by the flood stopping
