"""The swarm tables the agents of the in-process engine see, one class per aggregation mode, each
message of the bus engine made explicit so that the link model (core/links.py) acts on the same ones:

    views = create_views(cfg, q_local)
    views.update(tick, changed, poses)    # after the eq. 2 updates of tick t, before the decisions
    views.view                            # (A, S, 3): agent i decides on views.view[i]
    views.global_table()                  # the swarm table summary.json hashes: the coordinator's Q_sw, or
                                          # (p2p, relay, independent) eq. 3 over every agent's table

coordinator: agent i's `q_rows` t reach the coordinator (its copy of each agent's rows) at tick
t + delay; it publishes the Q_sw rows that changed (`qsw_rows` t), which agent j applies at tick t + lag.
p2p: agent j keeps the latest rows it heard from each peer (within comm_range), and its view is eq. 3
over those and its own. relay: p2p whose messages also carry the rows the sender accepted at its
previous tick and, in turn, the rows of one state (tick mod S) of every origin it holds, each tagged
with its origin agent and origin tick: a receiver keeps, per origin and state, the newest row it has
heard, so knowledge crosses agents out of each other's range and an old row never overwrites a newer one. independent: each agent's view is its own table (eq. 1).
A row sent at tick t is used at t + lag, lag = max(delay, staleness) of its link (links.site_delay: a delay per pair
of sites, so one tick may deliver rows sent at several ticks, the oldest first); without loss, delay, staleness or
range every agent's view is eq. 3 over all tables after this tick's updates, the paper's Q-RTS.
"""

from __future__ import annotations

import numpy as np

from qrts_swarm.core.config import Config
from qrts_swarm.core.links import COORDINATOR, LinkModel, in_range
from qrts_swarm.core.sites import site_of
from qrts_swarm.core.qrts import refresh_swarm_rows, signed_extreme, swarm_aggregate

NONE = np.zeros(0, dtype=np.int64)


class _InFlight:
    """Messages in flight: pushed at their send tick, due at send tick + each lag its links have."""

    def __init__(self, lags):
        self.lags, self.sent = sorted({int(lag) for lag in np.ravel(lags)}, reverse=True), {}  # the oldest due first

    def push(self, tick: int, message: tuple) -> None:
        self.sent[tick] = message

    def due(self, tick: int) -> list[tuple[int, int, tuple]]:
        """(lag, send tick, message) of each message due at `tick` over a link of that lag, the oldest first; a
        message is forgotten after its longest lag."""
        due = [(lag, tick - lag, self.sent[tick - lag]) for lag in self.lags if tick - lag in self.sent]
        self.sent.pop(tick - self.lags[0], None)
        return due


class CoordinatorViews:
    def __init__(self, cfg: Config, q_local: np.ndarray, links: LinkModel):
        self.q_local, self.links, self.n = q_local, links, q_local.shape[0]
        self.heard = q_local.copy()  # the coordinator's copy of every agent's table
        self.q_swarm = swarm_aggregate(self.heard)  # the coordinator's Q_sw
        self.view = np.repeat(self.q_swarm[None], self.n, axis=0)  # agent j's copy of Q_sw
        self.agents = np.arange(self.n)
        self.delay_in = links.delay_from(self.agents, COORDINATOR)  # each agent's rows to the coordinator
        self.lag_out = links.lag_from(COORDINATOR, self.agents)  # the coordinator's rows to each agent
        self.to_coordinator, self.to_agents = _InFlight(self.delay_in), _InFlight(self.lag_out)

    def global_table(self) -> np.ndarray:
        """The coordinator's Q_sw: under loss or delay it is not eq. 3 over the final tables (the bus's is not either)."""
        return self.q_swarm.copy()

    def update(self, tick: int, changed: np.ndarray, poses: np.ndarray) -> None:
        senders = (changed >= 0).nonzero()[0]
        rows = changed[senders]
        self.to_coordinator.push(tick, (senders, rows, self.q_local[senders, rows]))
        folded = []
        for delay, sent, (senders, rows, values) in self.to_coordinator.due(tick):
            keep = self.delay_in[senders] == delay  # a delay per site: only the senders of that delay
            if not self.links.lossless:
                keep &= self.links.delivered(senders, COORDINATOR, "q_rows", sent)
            self.heard[senders[keep], rows[keep]] = values[keep]
            folded.append(rows[keep])
        folded = np.unique(np.concatenate(folded)) if folded else NONE
        if folded.size:
            refresh_swarm_rows(self.q_swarm, self.heard, folded)
        self.to_agents.push(tick, (folded, self.q_swarm[folded]))
        for lag, sent, (rows, values) in self.to_agents.due(tick):
            if rows.size:
                receivers = self.agents[self.lag_out == lag]
                if not self.links.lossless:
                    receivers = receivers[self.links.delivered(COORDINATOR, receivers, "qsw_rows", sent)]
                self.view[receivers[:, None], rows] = values


class PeerViews:
    """p2p and relay (see the module docstring): copies[j, o] is what agent j holds of origin o's table,
    ticks[j, o, s] the origin tick of that row (-1: the start table)."""

    def __init__(self, cfg: Config, q_local: np.ndarray, links: LinkModel, relay: bool):
        self.q_local, self.links, self.relay, self.n = q_local, links, relay, q_local.shape[0]
        self.comm_range = cfg.links.comm_range
        self.site = site_of(self.n, cfg.sites)  # reach: comm_range inside a site, always between sites
        self.copies = np.repeat(q_local[None], self.n, axis=0)  # (receiver, origin, S, 3)
        self.ticks = np.full(self.copies.shape[:3], -1, dtype=np.int64)
        # each receiver's entrywise max and min over origins (A, S, 3) and how many origins hold each, kept up to
        # date: its view is eq. 3 of them
        self.high, self.low = self.copies.max(axis=1), self.copies.min(axis=1)
        self.n_high = (self.copies == self.high[:, None]).sum(axis=1)
        self.n_low = (self.copies == self.low[:, None]).sum(axis=1)
        self.view = signed_extreme(self.high, self.low)
        agents = np.arange(self.n)
        lags = links.lag_from(agents[:, None], agents[None, :])  # (sender, receiver)
        self.in_flight = _InFlight(lags)
        self.lag_of = None if len(self.in_flight.lags) == 1 else lags  # one lag: every link carries every row
        self.forward = (NONE, NONE, NONE)  # (holder, origin, state) accepted at the last delivery (relay)
        self.everyone = np.ones((self.n, self.n), dtype=bool)  # unlimited range: one matrix for the whole run

    def _message_rows(self, tick: int, senders: np.ndarray, rows: np.ndarray):
        """The rows every agent sends at `tick`, flat: (sender, origin, state, values (K, 3), origin tick)."""
        own = (senders, senders, rows, self.q_local[senders, rows], np.full(senders.size, tick))
        if not self.relay:
            return own
        holder, origin, state = (np.concatenate(parts) for parts in zip(self.forward, self._sweep(tick)))
        relayed = (holder, origin, state, self.copies[holder, origin, state], self.ticks[holder, origin, state])
        return tuple(np.concatenate(parts) for parts in zip(own, relayed))

    def _sweep(self, tick: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(holder, origin, state) of the rows of state `tick mod S` every agent holds (learned, not the start
        table): over S ticks a relay agent sends all it knows, so peers that meet later still learn it."""
        state = tick % self.copies.shape[2]
        holder, origin = (self.ticks[:, :, state] >= 0).nonzero()
        return holder, origin, np.full(holder.size, state)

    def update(self, tick: int, changed: np.ndarray, poses: np.ndarray) -> None:
        senders = (changed >= 0).nonzero()[0]
        rows = changed[senders]
        touched = [(senders, rows, self.copies[senders, senders, rows], self.q_local[senders, rows])]
        self.copies[senders, senders, rows] = self.q_local[senders, rows]  # own rows: at once
        self.ticks[senders, senders, rows] = tick
        reach = self.everyone if self.comm_range <= 0 else in_range(poses, self.comm_range, self.site)
        self.in_flight.push(tick, (self._message_rows(tick, senders, rows), reach))
        accepted = []
        for lag, sent, (message, reach) in self.in_flight.due(tick):
            if self.lag_of is not None:  # a delay per pair of sites: the links of this lag carry this message
                reach = reach & (self.lag_of == lag)
            applied, old, new = self._deliver(sent, (message, reach))
            accepted.append(applied)
            touched.append((applied[0], applied[2], old, new))
            self._fold_all(touched)  # one change per (holder, origin, state) at a time: a later message may repeat one
            touched = []
        self._fold_all(touched)
        if self.relay:
            self.forward = tuple(np.concatenate(parts) for parts in zip(*accepted)) if accepted else (NONE, NONE, NONE)

    def _fold_all(self, touched: list[tuple]) -> None:
        if touched:
            holder, state, old, new = (np.concatenate(parts) for parts in zip(*touched))
            if holder.size:
                self._fold(holder, state, old, new)

    def _fold(self, holder: np.ndarray, state: np.ndarray, old: np.ndarray, new: np.ndarray) -> None:
        """Eq. 3 again on the rows whose copies changed from `old` to `new` (K, 3) at (holder, state), one change per
        (holder, origin, state): each extreme is raised (lowered) by the new values and counts the origins at it;
        one whose every holder moved inward is taken again over every origin. max and min are exact, so this is eq.
        3 over the copies, bit for bit, in O(changes) rather than O(changes x origins) (docs/performance.md, scale)."""
        states = self.copies.shape[2]
        key = holder * states + state
        order = np.argsort(key, kind="stable")
        key, old, new = key[order], old[order], new[order]
        starts = np.r_[True, key[1:] != key[:-1]]
        first, group = np.flatnonzero(starts), np.cumsum(starts) - 1  # each pair's first change; each change's pair
        holder, state = np.divmod(key[first], states)
        for extreme, count, keep in ((self.high, self.n_high, np.maximum), (self.low, self.n_low, np.minimum)):
            before = extreme[holder, state]  # (pairs, 3)
            after = keep(before, keep.reduceat(new, first))
            left = count[holder, state] - np.add.reduceat(old == before[group], first, dtype=np.int64)
            joined = np.add.reduceat(new == after[group], first, dtype=np.int64)
            count[holder, state] = np.where(after != before, 0, left) + joined  # a new extreme: only new values
            extreme[holder, state] = after
        emptied = ((self.n_high[holder, state] == 0) | (self.n_low[holder, state] == 0)).any(axis=1)
        if emptied.any():
            h, s = holder[emptied], state[emptied]
            held = self.copies[h, :, s]  # (P, origins, 3)
            self.high[h, s], self.low[h, s] = held.max(axis=1), held.min(axis=1)
            self.n_high[h, s] = (held == self.high[h, s][:, None]).sum(axis=1)
            self.n_low[h, s] = (held == self.low[h, s][:, None]).sum(axis=1)
        self.view[holder, state] = signed_extreme(self.high[holder, state], self.low[holder, state])

    def _deliver(self, sent: int, message: tuple) -> tuple[tuple, np.ndarray, np.ndarray]:
        """Apply the rows sent at `sent` to every receiver they reach; returns ((receiver, origin, state) applied,
        the values they replaced, the values they got)."""
        (sender, origin, state, values, origin_tick), reach = message
        if self.relay:  # first drop the relayed rows no agent lacks: most of the sweep, same set delivered
            wanted = (origin_tick > self.ticks.min(axis=0)[origin, state]).nonzero()[0]
            sender, origin, state, values, origin_tick = (a[wanted] for a in (sender, origin, state, values, origin_tick))
        k, receiver = reach[sender].nonzero()  # receivers in range of each row's sender
        keep = (receiver != sender[k]) & (receiver != origin[k])  # an agent's own rows are never overwritten
        k, receiver = k[keep], receiver[keep]
        newer = origin_tick[k] > self.ticks[receiver, origin[k], state[k]]  # before the loss: fewer hashes, same set
        k, receiver = k[newer], receiver[newer]
        if k.size and not self.links.lossless:
            kept = self.links.delivered(sender[k], receiver, "q_rows", sent)
            k, receiver = k[kept], receiver[kept]
        if self.relay and k.size > 1:  # one row per (receiver, origin, state): the newest (relayed copies repeat)
            order = np.lexsort((origin_tick[k], state[k], origin[k], receiver))
            k, receiver = k[order], receiver[order]
            key = (receiver * self.n + origin[k]) * self.copies.shape[2] + state[k]
            last = np.append(key[1:] != key[:-1], True)
            k, receiver = k[last], receiver[last]
        applied = (receiver, origin[k], state[k])
        old = self.copies[applied]
        self.copies[applied] = values[k]
        self.ticks[applied] = origin_tick[k]
        return applied, old, values[k]

    def global_table(self) -> np.ndarray:
        return swarm_aggregate(self.q_local)


class IndependentViews:
    def __init__(self, q_local: np.ndarray):
        self.q_local = self.view = q_local  # the agents' own tables, live: Q' = Q_i

    def update(self, tick: int, changed: np.ndarray, poses: np.ndarray) -> None:
        pass

    def global_table(self) -> np.ndarray:
        return swarm_aggregate(self.q_local)


def create_views(cfg: Config, q_local: np.ndarray):
    links = LinkModel(cfg.links, cfg.seed, cfg.sites)
    if cfg.aggregation == "coordinator":
        return CoordinatorViews(cfg, q_local, links)
    if cfg.aggregation in ("p2p", "relay"):
        return PeerViews(cfg, q_local, links, relay=cfg.aggregation == "relay")
    return IndependentViews(q_local)
