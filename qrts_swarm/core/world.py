"""The physical swarm: N GRITSBot-X robots on a track, their sensors, collision avoidance and
the robust barrier certificate, stepped exactly like the Robotarium.

    world = World(cfg, n_robots=4, rng=world_rng(seed))
    obs = world.reset()                 # random poses (cfg.reset: "arena" or "track")
    while ...:
        actions = ...                   # (N,) int: 0 right, 1 left, 2 straight
        obs = world.step(actions)       # returns the observation of the next tick

The same class runs inside the in-process engine and inside the world-server process, so a
distributed run moves the robots exactly as the engine does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qrts_swarm.core.avoidance import CollisionAvoidance, nearby_robots
from qrts_swarm.core.config import Config
from qrts_swarm.core.dynamics import Violations, clip_wheel_speeds, count_violations, unicycle_step
from qrts_swarm.core.sensors import read_sensors
from qrts_swarm.core.tracks import Track, get_track


@dataclass(frozen=True)
class Observation:
    """What every robot perceives at one tick (arrays over robots)."""

    distances: np.ndarray  # (N, 4) sensor readings in metres, inf = no echo within range
    inside: np.ndarray  # (N,) bool, centre inside the track band
    nearby: np.ndarray  # (N,) bool, another robot within avoidance.nearby_distance
    poses: np.ndarray  # (3, N) x, y, heading


def action_velocities(cfg: Config) -> np.ndarray:
    """(2, 3) unicycle command of each action: 0 turn right (-w), 1 turn left (+w), 2 straight."""
    v, w = cfg.robot.linear_speed, cfg.robot.angular_speed
    return np.array([[v, v, v], [-w, w, 0.0]])


class World:
    """N robots, one track, one random stream (initial poses, sensor noise)."""

    def __init__(self, cfg: Config, n_robots: int, rng: np.random.Generator, track: Track | None = None):
        self.cfg = cfg
        self.n = n_robots
        self.rng = rng
        self.track = track if track is not None else get_track(cfg.track)
        self.avoidance = CollisionAvoidance(cfg.avoidance, cfg.robot)
        self._action_velocities = action_velocities(cfg)
        self.poses = np.zeros((3, n_robots))
        self.violations = Violations()  # accumulated over the run
        self.avoiding_ticks = np.zeros(n_robots, dtype=np.int64)  # ticks each robot spent in avoidance
        self._obs: Observation | None = None

    def set_track(self, track: Track) -> None:
        """Swap the track mid-run (the paper's dynamic-track experiment, §3.5)."""
        self.track = track
        self._obs = None

    def reset(self, poses: np.ndarray | None = None) -> Observation:
        """Start an episode from `poses` (3, N) or from random poses kept apart by the nearby distance."""
        self.poses = np.array(poses, dtype=float) if poses is not None else self._random_poses()
        self._obs = None
        return self.observe()

    def _random_poses(self) -> np.ndarray:
        # Robots start apart, so no episode begins in collision avoidance.
        return self.track.sample_pose(self.rng, self.n, where=self.cfg.reset, arena=self.cfg.robot.arena,
                                      spacing=self.cfg.avoidance.nearby_distance)

    def add_robot(self, rng: np.random.Generator, tries: int = 200) -> int:
        """Add a robot mid-run (a late agent) at a random pose clear of the others; returns its index."""
        spacing = self.cfg.avoidance.nearby_distance
        for _ in range(tries):
            pose = self.track.sample_pose(rng, 1, where=self.cfg.reset, arena=self.cfg.robot.arena)
            if self.n == 0 or np.hypot(*(self.poses[:2] - pose[:2])).min() > spacing:
                break
        self.poses = np.hstack((self.poses, pose))
        self.avoiding_ticks = np.append(self.avoiding_ticks, 0)
        self.n += 1
        self._obs = None
        return self.n - 1

    def observe(self) -> Observation:
        """The observation of the current poses (computed once per tick)."""
        if self._obs is None:
            xy = self.poses[:2]
            self._obs = Observation(
                distances=read_sensors(self.poses, self.track, self.cfg.sensors, self.rng),
                inside=self.track.contains(xy),
                nearby=nearby_robots(self.poses, self.cfg.avoidance.nearby_distance),
                poses=self.poses.copy(),
            )
        return self._obs

    def step(self, actions: np.ndarray) -> Observation:
        """Apply one action per robot: avoidance for nearby robots, certificate, wheel clip, Euler step."""
        obs = self.observe()
        nominal = self._action_velocities.take(np.asarray(actions, dtype=np.int64), axis=1)  # (2, N) columns
        velocities = self.avoidance(self.poses, nominal, obs.nearby)
        velocities, actuator = clip_wheel_speeds(velocities, self.cfg.robot)
        # rps checks the poses it is about to move from, with this step's wheel commands
        self.violations = self.violations + count_violations(self.poses, self.cfg.robot, actuator)
        self.poses = unicycle_step(self.poses, velocities, self.cfg.robot)
        self.avoiding_ticks += obs.nearby
        self._obs = None
        return self.observe()
