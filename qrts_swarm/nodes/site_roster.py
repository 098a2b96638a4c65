"""With sites > 1, one world server per site: how the worlds agree on each tick's swarm.

    rosters = SiteRosters(cfg, bus, membership, site, node.stop, deadline_s)
    swarm = rosters.exchange(tick, start, members)   # every site's members of tick t, in agent order

Site s's world puts its `roster` t (its members of tick t) just before its `tick` t, once the acts of tick t - 1
of its own members are in, and waits for the roster t of every other live world. So no site's tick t goes out
before every site has finished tick t - 1, and each tick lists the whole swarm (`swarm`): an agent's row barrier
then waits for the rows of every member of every site, and lockstep is as exact as in one arena (the in-process
engine's core/sites.py). A world whose token vanishes is not waited for; a silent live one is skipped after the
deadline (counted in `missed`), and its members are left out of that tick's list. With carried rows
(links.staleness >= 1, p2p and relay) a roster also brings its site's row messages of the tick before, so every
site's tick carries every agent's (the coordinator's `qsw_rows` each world takes itself).

A world behind the others (started again after a crash, or continued after a stop) jumps to the newest tick another
live world's roster names (`ahead`): its robots stood still meanwhile, and the others never wait for a tick it would
replay. A world that hears no other one (every world starting again) goes on from its own snapshot's tick. At a
fresh run's first tick the worlds wait for each other's first roster as long as for their agents (`first_wait_s`):
with 64 agents on 2 cores one world may be ready a minute before another, and none starts ahead.
"""

from __future__ import annotations

import logging
import threading
import time

from qrts_swarm.bus import Bus, Inbox, Membership, keys
from qrts_swarm.core.config import Config
from qrts_swarm.core.streams import agent_index
from qrts_swarm.nodes.lockstep import Lockstep

log = logging.getLogger("qrts_swarm.nodes.site_roster")


class SiteRosters:
    """This world's side of the exchange (see the module docstring)."""

    def __init__(self, cfg: Config, bus: Bus, membership: Membership, site: int, stop: threading.Event,
                 deadline_s: float):
        self.bus, self.site, self.membership = bus, site, membership
        self.ahead: tuple[int, int] = (-1, 0)  # (tick, start) of the newest roster heard from another world
        self._heard = threading.Event()
        self.others = {keys.world_id(s, cfg.sites) for s in range(cfg.sites)} - {keys.world_id(site, cfg.sites)}
        self.key = keys.roster(bus.run_id, site)
        bus.publisher(self.key)
        box = Inbox()
        bus.subscribe(keys.roster_all(bus.run_id), "roster", lambda key, message: self._from_key(key, message, box))
        self.name = keys.world_id(site, cfg.sites)
        self.lockstep = Lockstep(box, membership, stop, deadline_s, name=self.name)
        self.linked: set[str] | None = None  # the other worlds in lockstep with this one at the last tick
        # a fresh run's first exchange waits this long (not the deadline): a world may still be waiting for its agents
        self.first_wait_s: float | None = None

    def _from_key(self, key: str, message: dict, box: Inbox) -> None:
        """A roster counts only on its own site's key, and never this world's own (it comes back to it too)."""
        if keys.parse(key).node_id != keys.site_world_id(message["site"]):
            self.bus.reject("id_mismatch", f"a roster of site {message['site']} on {key}")
        elif message["site"] != self.site:
            if message["tick"] > self.ahead[0] and keys.site_world_id(message["site"]) in self.membership.ids("world"):
                self.ahead = (message["tick"], message.get("start", 0))  # a live world's only: a forged one jumps nobody
                self._heard.set()
            box(key, message)

    def hear_others(self, timeout: float, stop: threading.Event) -> None:
        """A world started again: wait (at most `timeout`) for another live world's roster, so its first tick is
        already the swarm's; each of them puts one within a tick, or within the deadline it waits for this world."""
        end = time.monotonic() + timeout
        while not self._heard.is_set() and not stop.is_set() and time.monotonic() < end \
                and self.others & set(self.membership.ids("world")):
            self._heard.wait(0.05)

    def exchange(self, tick: int, start: int, members: list[str],
                 rows: list[bytes] | None = None) -> tuple[list[str], list[bytes]]:
        """Put this site's members of `tick` (and `rows`: its agents' row messages for the tick to carry), wait for
        every other live world's; returns every site's members, in agent order, and the other sites' rows."""
        self.bus.put(self.key, "roster", tick=tick, start=start, site=self.site, agents=members, rows=rows)
        swarm, theirs = dict.fromkeys(members), []

        def take(message: dict, on_time: bool) -> bool:
            if on_time:
                swarm.update(dict.fromkeys(message["agents"]))
                theirs.extend(message.get("rows", []))
            return True

        linked = (self.others & set(self.membership.ids("world"))) - self._cut_off()
        if linked != self.linked:  # a site's world left, was cut off, or is back: said once, with the tick
            log.info("%s: at tick %d in lockstep with %s", self.name, tick, ", ".join(sorted(linked)) or "no other site")
            self.linked = linked
        wait_s, self.first_wait_s = self.first_wait_s, None
        self.lockstep.barrier(tick, set(linked), "world", take, grace_s=wait_s)
        return sorted(swarm, key=agent_index), theirs

    def _cut_off(self) -> set[str]:
        """The worlds this node's own faults drop entirely (`fault partition --sites`): not waited for, so the sites
        on either side learn apart at full speed, as labs whose link is down would, until `heal`."""
        return {peer for peer, fault in self.bus.faults()["in"].items() if fault["drop_rate"] >= 1.0}

    @property
    def missed(self) -> int:
        return self.lockstep.missed
