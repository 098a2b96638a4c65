"""Sites: the swarm's robots dealt to K Robotarium arenas, each simulated by a World of its own (its track,
random stream, collision avoidance and certificate), as ARGoS splits space between physics engines.

    sites = Sites(cfg, n_robots=64, seed=0)   # cfg.sites arenas; robot i is in arena site_of(64, K)[i]
    obs = sites.reset()                       # the World interface, over all robots in their id order
    obs = sites.step(actions)                 # (N,) actions -> the next tick's Observation

Robots of different sites never sense, avoid or collide with each other; their poses are in their own
arena's frame. What they learn is shared across every site (the learners see agent ids, never arenas).
One site is the World itself: its stream, poses and observations are those of a run before sites.
"""

from __future__ import annotations

import numpy as np

from qrts_swarm.core.certificates import CertificateStats
from qrts_swarm.core.config import Config
from qrts_swarm.core.dynamics import Violations
from qrts_swarm.core.streams import agent_index, world_rng
from qrts_swarm.core.tracks import Track, get_track
from qrts_swarm.core.world import Observation, World


def agent_site(agent_id: str, sites: int) -> int:
    """The site (arena) of an agent id: its index modulo the sites, as site_of deals robots."""
    return agent_index(agent_id) % sites


def site_of(n_robots: int, sites: int) -> np.ndarray:
    """(N,) the site of each robot: dealt in turn (robot i to site i mod K), so a robot's site never depends
    on how many robots there are, and the sites differ in size by one robot at most."""
    return np.arange(n_robots) % sites


def site_tracks(cfg: Config) -> list[Track]:
    """One track per site: cfg.site_tracks (a preset or JSON file each) when given, else cfg.track everywhere."""
    names = cfg.site_tracks or (cfg.track,) * cfg.sites
    loaded = {name: get_track(name) for name in set(names)}
    return [loaded[name] for name in names]


class Sites:
    """cfg.sites Worlds stepped together; arrays over all robots, in id order, as one World's are."""

    def __init__(self, cfg: Config, n_robots: int, seed: int, tracks: list[Track] | None = None):
        self.n = n_robots
        self.site = site_of(n_robots, cfg.sites)
        self.members = [np.flatnonzero(self.site == s) for s in range(cfg.sites)]  # robot ids of each site
        tracks = tracks if tracks is not None else site_tracks(cfg)
        self.worlds = [World(cfg, ids.size, world_rng(seed, s), track=tracks[s]) for s, ids in enumerate(self.members)]

    @property
    def poses(self) -> np.ndarray:
        """(3, N) every robot's pose in its own arena's frame."""
        return self._join([w.poses for w in self.worlds], axis=1)

    @property
    def violations(self) -> Violations:
        return sum((w.violations for w in self.worlds), Violations())

    @property
    def certificate(self) -> CertificateStats:
        """The certificate's outcome counts, summed over the sites."""
        counts = [w.avoidance.stats.to_dict() for w in self.worlds]
        return CertificateStats(**{k: sum(c[k] for c in counts) for k in counts[0]})

    def set_track(self, track: Track) -> None:
        """Swap every site's track (the dynamic-track experiment)."""
        for world in self.worlds:
            world.set_track(track)

    def reset(self, poses: np.ndarray | None = None) -> Observation:
        """Start an episode in every site, from `poses` (3, N) in each robot's arena frame, or random ones."""
        for world, ids in zip(self.worlds, self.members):
            world.reset(None if poses is None else np.asarray(poses)[:, ids])
        return self.observe()

    def observe(self) -> Observation:
        return self._observation([w.observe() for w in self.worlds])

    def step(self, actions: np.ndarray) -> Observation:
        actions = np.asarray(actions)
        return self._observation([w.step(actions[ids]) for w, ids in zip(self.worlds, self.members)])

    def _observation(self, parts: list[Observation]) -> Observation:
        if len(parts) == 1:
            return parts[0]
        return Observation(distances=self._join([p.distances for p in parts], axis=0),
                           inside=self._join([p.inside for p in parts], axis=0),
                           nearby=self._join([p.nearby for p in parts], axis=0),
                           poses=self._join([p.poses for p in parts], axis=1))

    def _join(self, parts: list[np.ndarray], axis: int) -> np.ndarray:
        """The sites' arrays (robots along `axis`) as one array over all robots in id order."""
        if len(parts) == 1:
            return parts[0]
        joined = np.concatenate(parts, axis=axis)
        order = np.concatenate(self.members)  # joined[..., k] is robot order[k]
        return joined.take(np.argsort(order, kind="stable"), axis=axis)
