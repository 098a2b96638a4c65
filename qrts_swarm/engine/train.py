"""The in-process engine: the whole swarm in one process, read top to bottom.

One tick, the same order the distributed nodes follow:
  1. the world of every site observes (sensors, inside flag, nearby flag; core/sites.py)
  2. every agent's learning phase: Q-RTS update (eq. 2) of the transition that ends now
  3. the swarm tables are recomputed on the rows that changed (eq. 3), the link model deciding which
     rows reach whom and when (engine/swarm_views.py)
  4. every agent's decision phase: epsilon-greedy on Q' (eq. 2) with the new swarm table
  5. the world moves: collision avoidance, robust certificate, wheel clip, Euler step

    result = train(Config(agents=4, episodes=20))
    result.q_swarm, result.rewards, result.inside

It is the reference for experiments and for the determinism check against the bus engine.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from qrts_swarm.core.config import Config
from qrts_swarm.core.learner import Learners
from qrts_swarm.core.links import LinkModel
from qrts_swarm.core.sites import Sites
from qrts_swarm.core.state import N_ACTIONS, N_STATES
from qrts_swarm.core.tracks import Track
from qrts_swarm.engine.swarm_views import create_views


PROGRESS_EVERY = 500  # ticks between progress callbacks


@dataclass
class TrainResult:
    """Everything a run produced (arrays over ticks t and agents a)."""

    config: Config
    q_local: np.ndarray  # (A, S, 3) each agent's table
    q_swarm: np.ndarray  # (S, 3) the swarm table: the coordinator's Q_sw, else eq. 3 over q_local
    rewards: np.ndarray  # (T, A) recorded reward of every agent every tick
    inside: np.ndarray  # (T, A) bool, agent inside the track
    avoiding: np.ndarray  # (T, A) bool, agent handed to collision avoidance
    violations: dict  # Robotarium-style counters over the run
    certificate: dict  # certificate solver stats
    wall_s: float
    ticks: int
    site: np.ndarray | None = None  # (A,) each agent's site (arena); poses are in its frame
    poses: np.ndarray | None = None  # (T, 3, A) when record_poses
    pose_samples: np.ndarray | None = None  # (ceil(T / pose_every), 3, A) float32, ticks 0, k, 2k, ...
    pose_every: int = 0
    extra: dict = field(default_factory=dict)


def train(
    cfg: Config,
    *,
    training: bool = True,
    q_init: np.ndarray | None = None,
    track_schedule: dict[int, Track] | None = None,
    record_poses: bool = False,
    pose_every: int = 0,
    on_episode: Callable[[int, "TrainResult"], None] | None = None,
    on_progress: Callable[[int, float], None] | None = None,
    stop: Callable[[], bool] | None = None,
) -> TrainResult:
    """Run cfg.episodes episodes of cfg.iterations ticks with cfg.agents agents.

    q_init (S, 3) or (A, S, 3) warm-starts the agents (evaluation of a trained table);
    track_schedule maps a global tick to a track switched in at that tick (dynamic track);
    record_poses keeps every tick's poses (T, 3, A); pose_every = k > 0 keeps every k-th tick's as
    float32 (pose_samples), so a 1M-tick run's memory stays bounded;
    on_episode(episode, partial_result) is called after each episode; on_progress(tick, mcr) every
    PROGRESS_EVERY ticks with the MCR of those ticks; stop() is checked every
    tick and ends the run early, keeping what was learned.
    """
    cfg.validate()
    n_agents, n_ticks = cfg.agents, cfg.episodes * cfg.iterations
    sites = Sites(cfg, n_agents, cfg.seed)
    learners = Learners(cfg, range(n_agents), cfg.seed, q_init=_broadcast(q_init, n_agents), compiled=True)
    swarm = create_views(cfg, learners.q_local)
    links = LinkModel(cfg.links, cfg.seed, cfg.sites)

    rewards = np.zeros((n_ticks, n_agents))
    inside = np.zeros((n_ticks, n_agents), dtype=bool)
    avoiding = np.zeros((n_ticks, n_agents), dtype=bool)
    poses = np.zeros((n_ticks, 3, n_agents)) if record_poses else None
    samples = np.zeros((-(-n_ticks // pose_every), 3, n_agents), np.float32) if pose_every > 0 else None
    start, tick = time.perf_counter(), 0
    for episode in range(cfg.episodes):
        obs = sites.reset()
        learners.reset_episode()
        for _ in range(cfg.iterations):
            if track_schedule and tick in track_schedule:
                sites.set_track(track_schedule[tick])
                obs = sites.observe()
            replaced = links.replaced(tick, n_agents)  # churn: new learners, empty tables
            if replaced.size:
                learners.replace(replaced)
            changed = learners.observe(obs.distances, obs.inside, obs.nearby, swarm.view, training)
            swarm.update(tick, changed, obs.poses)
            actions = learners.decide(swarm.view, training)
            rewards[tick], inside[tick], avoiding[tick] = learners.rewards, obs.inside, obs.nearby
            if poses is not None:
                poses[tick] = obs.poses
            if samples is not None and tick % pose_every == 0:
                samples[tick // pose_every] = obs.poses
            obs = sites.step(actions)
            tick += 1
            if on_progress is not None and tick % PROGRESS_EVERY == 0:
                on_progress(tick, float(rewards[tick - PROGRESS_EVERY:tick].mean()))
            if stop is not None and stop():
                break
        if on_episode is not None:
            on_episode(episode, _result(cfg, learners, swarm, sites, rewards, inside, avoiding, poses, start, tick,
                                        samples, pose_every))
        if stop is not None and stop():
            break
    return _result(cfg, learners, swarm, sites, rewards, inside, avoiding, poses, start, tick, samples, pose_every)


def _broadcast(q_init: np.ndarray | None, n_agents: int) -> np.ndarray | None:
    if q_init is None:
        return None
    q_init = np.asarray(q_init, dtype=np.float64)
    if q_init.shape == (N_STATES, N_ACTIONS):
        return np.repeat(q_init[None], n_agents, axis=0)
    if q_init.shape != (n_agents, N_STATES, N_ACTIONS):
        raise ValueError(f"q_init has shape {q_init.shape}; expected ({N_STATES}, {N_ACTIONS}) or "
                         f"({n_agents}, {N_STATES}, {N_ACTIONS})")
    return q_init.copy()


def _result(cfg, learners, swarm, sites, rewards, inside, avoiding, poses, start, tick,
            samples=None, pose_every=0) -> TrainResult:
    return TrainResult(
        config=cfg,
        q_local=learners.q_local.copy(),
        q_swarm=swarm.global_table(),
        rewards=rewards[:tick],
        inside=inside[:tick],
        avoiding=avoiding[:tick],
        violations=sites.violations.to_dict(),
        certificate=sites.certificate.to_dict(),
        wall_s=time.perf_counter() - start,
        ticks=tick,
        site=sites.site,
        poses=None if poses is None else poses[:tick],
        pose_samples=None if samples is None else samples[:-(-tick // pose_every)],
        pose_every=pose_every,
    )
