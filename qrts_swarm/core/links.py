"""The link model: which knowledge message reaches whom, and when, as pure functions of the run's config.

    links = LinkModel(cfg.links, cfg.seed, cfg.sites)
    links.delivered(sender, receiver, "q_rows", tick)   # bool array, broadcast over the arguments
    links.lag_from(sender, receiver)                    # ticks between a row's send and its use (array)
    links.lag                                           # the longest of them, over every link
    links.replaced(tick, n_agents)                      # agent slots whose learner is replaced at this tick
    in_range(poses, comm_range, site)                   # (N, N) bool: who hears whom (p2p, relay)

A drop is decided by a hash of (seed, sender, receiver, message kind, tick), never by a random stream,
so the in-process engine (for all agents at once) and every bus process (for the messages it receives)
take the same decisions whatever the order in which messages travel: both engines end with the same
tables (docs/resilience.md). Nodes are numbered by agent index; the coordinator is COORDINATOR.
Only knowledge messages (`q_rows`, `qsw_rows`) are subject to the model: `tick` and `act` are the
robot's own link to its body and stay reliable.
"""

from __future__ import annotations

import numpy as np

from qrts_swarm.core.config import LinkConfig

COORDINATOR = -1  # the coordinator's node number in drop decisions and partition groups
KINDS = {"q_rows": 1, "qsw_rows": 2}  # message kind -> its code in the hash
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)


def _mix(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser: every input bit moves every output bit (uint64 arithmetic wraps)."""
    x = (x ^ (x >> np.uint64(30))) * _M1
    x = (x ^ (x >> np.uint64(27))) * _M2
    return x ^ (x >> np.uint64(31))


def link_uniform(seed: int, sender, receiver, kind: int, tick) -> np.ndarray:
    """A uniform in [0, 1) for each (sender, receiver, tick) (broadcast), fixed by the five inputs alone."""
    parts = np.broadcast_arrays(*(np.atleast_1d(np.asarray(v, dtype=np.int64)) for v in (sender, receiver, tick)))
    start = (seed * int(_GOLDEN) + kind) & 0xFFFFFFFFFFFFFFFF  # Python ints: numpy scalars warn on wrapping
    h = np.full(parts[0].shape, start, dtype=np.uint64)
    for part in parts:  # chained, not xor-ed together: (1, 2) and (2, 1) are different links
        h = _mix(h + part.astype(np.uint64) * _GOLDEN)
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def in_range(poses: np.ndarray, comm_range: float, site: np.ndarray | None = None) -> np.ndarray:
    """(N, N) bool: robot j hears robot i when their centres are at most comm_range apart (0: everyone).

    With `site` (N,) (poses in each site's own frame): comm_range is a radio's reach inside one arena;
    robots of two sites always reach each other, over the network that joins the sites (docs/design.md)."""
    n = poses.shape[1]
    if comm_range <= 0:
        return np.ones((n, n), dtype=bool)
    x, y = poses[0], poses[1]
    near = np.hypot(x[:, None] - x, y[:, None] - y) <= comm_range
    return near if site is None else near | (site[:, None] != site)


class LinkModel:
    """LinkConfig made callable (see the module docstring)."""

    def __init__(self, links: LinkConfig, seed: int, sites: int = 1):
        self.cfg, self.seed, self.sites = links, seed, sites
        self.lossless = links.loss == 0 and not (links.partitions or links.site_loss or links.site_partitions)
        # loss and delay between the sender's and the receiver's sites; index `sites` (-1) is the coordinator's
        self.loss_between = _between(sites, links.loss, links.site_loss, "loss", float)
        self.delay_between = _between(sites, links.delay, links.site_delay, "delay", np.int64)
        self.lag = max(int(self.delay_between.max()), links.staleness)  # no row waits longer than this
        self.uniform_lag = bool((self.delay_between == links.delay).all())  # one lag for every link

    def delay_from(self, sender, receiver) -> np.ndarray:
        """Ticks a message takes from `sender` to `receiver` (node numbers; broadcast): the link's delay."""
        return self.delay_between[self._site(sender, self.sites), self._site(receiver, self.sites)]

    def lag_from(self, sender, receiver) -> np.ndarray:
        """Ticks from a row's send by `sender` to its use by `receiver`: the delay, or the staleness K if longer
        (a row of tick u is used from tick u + lag)."""
        return np.maximum(self.delay_from(sender, receiver), self.cfg.staleness)

    def delivered(self, sender, receiver, kind: str, tick) -> np.ndarray:
        """True where the message of `kind` sent by `sender` at `tick` reaches `receiver` (node numbers)."""
        shape = np.broadcast_shapes(np.shape(sender), np.shape(receiver), np.shape(tick))
        ok = np.ones(shape or (1,), dtype=bool)
        if self.cfg.site_loss:
            loss = self.loss_between[self._site(sender, self.sites), self._site(receiver, self.sites)]
            ok &= link_uniform(self.seed, sender, receiver, KINDS[kind], tick).reshape(ok.shape) >= \
                np.broadcast_to(loss, shape).reshape(ok.shape)
        elif self.cfg.loss > 0:
            ok &= link_uniform(self.seed, sender, receiver, KINDS[kind], tick).reshape(ok.shape) >= self.cfg.loss
        for cut in self.cfg.partitions:
            ok &= ~(self._cut(cut, sender, receiver, tick).reshape(ok.shape))
        for cut in self.cfg.site_partitions:
            ok &= ~(self._cut(cut, self._site(sender), self._site(receiver), tick).reshape(ok.shape))
        return ok

    def _site(self, node, coordinator: int = COORDINATOR) -> np.ndarray:
        """The site of each node number (agent i: i mod sites); the coordinator's is `coordinator`."""
        node = np.asarray(node, dtype=np.int64)
        return np.where(node >= 0, node % self.sites, coordinator)

    @staticmethod
    def _cut(cut: dict, sender, receiver, tick) -> np.ndarray:
        """True where `cut` ({"from", "until", "groups"}) separates sender and receiver at tick."""
        group = {node: g for g, members in enumerate(cut["groups"]) for node in members}
        lookup = np.vectorize(lambda node: group.get(int(node), -2 - int(node)), otypes=[np.int64])  # unlisted: alone
        s, r = np.broadcast_arrays(np.atleast_1d(sender), np.atleast_1d(receiver))
        active = (np.asarray(tick) >= cut["from"]) & (np.asarray(tick) < cut["until"])
        return active & (lookup(s) != lookup(r))

    def replaced(self, tick: int, n_agents: int) -> np.ndarray:
        """Agent slots whose learner is replaced at `tick`: at every churn_every-th tick the next
        round(churn_fraction * n) slots in turn, so that over the run every slot is replaced alike."""
        every = self.cfg.churn_every
        if every <= 0 or tick <= 0 or tick % every:
            return np.zeros(0, dtype=np.int64)
        m = max(1, round(self.cfg.churn_fraction * n_agents))
        start = (tick // every - 1) * m
        return np.unique((start + np.arange(m)) % n_agents)


def _between(sites: int, default, entries: tuple, setting: str, dtype) -> np.ndarray:
    """(sites + 1, sites + 1): `default` on every link, each entry's value between its two sites (either way);
    a site -1 (the coordinator) is index `sites`."""
    table = np.full((sites + 1, sites + 1), default, dtype=dtype)
    for entry in entries:
        a, b = (sites if s == COORDINATOR else s for s in entry["sites"])
        table[a, b] = table[b, a] = entry[setting]
    return table
