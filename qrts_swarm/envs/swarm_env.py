"""The swarm as a PettingZoo `ParallelEnv` over `qrts_swarm.core.world.World`.

    from qrts_swarm.envs import parallel_env
    env = parallel_env(agents=4, iterations=5000, track="ellipse", observation="state",
                       render_mode="rgb_array")
    observations, infos = env.reset(seed=0)
    while env.agents:
        actions = {agent: policy(observations[agent]) for agent in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)
    frame = env.render()                                 # (H, W, 3) uint8

The interface (stable):
- `parallel_env(config=None, *, observation="state", render_mode=None, **overrides)`: `config`
  a `Config` (or a dict of its keys) to start from, `overrides` top-level `Config` fields
  (agents, iterations, track, seed, reset, step_delay is not one: it belongs to the learner).
- agents "a0" .. "aN-1" (`possible_agents`), the same ids the run directory and the bus use.
- observation space: `Discrete(162)`, the paper's state (qrts_swarm.core.state.encode_state of
  the Table 1 sensor states and the inside flag); with `observation="raw"` a `Box` (6,) float64:
  the 4 sensor distances in m (front-left, front, front-right, back) with "no echo" (inf) read as
  `sensors.max_range` (readings beyond the range are already inf, so the value only means "no
  echo"), then inside (0/1) and nearby (0/1).
- action space: `Discrete(3)`: 0 turn right, 1 turn left, 2 straight. An agent missing from the
  action dict keeps its previous action (as the world server does for a late agent).
- reward: qrts_swarm.core.reward.reward of the pose the action led to (the 13 pose cases).
- `reset(seed=None, options=None)`: `seed` seeds the world stream (`world_rng(seed)`: initial
  poses, sensor noise); without a seed the first reset uses `config.seed` and later ones continue
  the stream. Options: "poses" (3, N) initial poses; "remove_at" {agent: tick} terminates an
  agent at that tick. Unknown option keys are ignored (PettingZoo passes its own).
- `step(actions)` -> (observations, rewards, terminations, truncations, infos); every agent is
  truncated after `iterations` steps. infos[agent]: "case" (pose case 1..13), "inside",
  "nearby" (True: the agent was handed to collision avoidance and its action was overridden),
  "distances" (4,) with inf, "pose" (3,).
- agents leave mid-episode: `env.remove_agent("a2")` (or the "remove_at" option) terminates the
  agent at the next step: that step still moves its robot and returns its last observation with
  terminations["a2"] = True; then the robot is lifted off the arena and the agent leaves
  `env.agents` (the PettingZoo rule, so parallel_api_test holds).
- `render()`: "rgb_array" returns the arena, track and robots (red: in collision avoidance) as
  an (H, W, 3) uint8 image drawn with matplotlib Agg; "human" draws into a matplotlib window
  after every reset and step, and without a display only warns once.
- `state()`: the poses (3, N) of the robots on the arena.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from qrts_swarm.core.config import Config
from qrts_swarm.core.reward import reward
from qrts_swarm.core.state import N_ACTIONS, N_STATES, STRAIGHT, encode_state, sensor_states
from qrts_swarm.core.streams import world_rng
from qrts_swarm.core.tracks import get_track
from qrts_swarm.core.world import Observation, World

OBSERVATIONS = ("state", "raw")
RAW_FIELDS = ("front_left", "front", "front_right", "back", "inside", "nearby")


def parallel_env(config: Config | dict | None = None, **kwargs: Any) -> "SwarmParallelEnv":
    """A new environment (the PettingZoo `parallel_env` convention); arguments as SwarmParallelEnv."""
    return SwarmParallelEnv(config, **kwargs)


class SwarmParallelEnv(ParallelEnv):
    """N Robotarium unicycles on a track, one PettingZoo agent each (interface: module doc)."""

    metadata = {"name": "qrts_swarm_v0", "render_modes": ["rgb_array", "human"], "render_fps": 30,
                "is_parallelizable": True}

    def __init__(self, config: Config | dict | None = None, *, observation: str = "state",
                 render_mode: str | None = None, **overrides: Any):
        cfg = Config.from_dict(config) if isinstance(config, dict) else (config or Config())
        self.cfg = cfg.replace(**overrides).validate() if overrides else cfg.validate()
        if self.cfg.sites != 1:
            raise ValueError(f"sites={self.cfg.sites}; the env simulates one arena (sites=1): one env per site")
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation={observation!r}; accepted: {' | '.join(OBSERVATIONS)}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}; accepted: None | rgb_array | human")
        self.observation_kind = observation
        self.render_mode = render_mode
        self.track = get_track(self.cfg.track)
        self.possible_agents = [f"a{i}" for i in range(self.cfg.agents)]
        self.agents: list[str] = []
        max_range = self.cfg.sensors.max_range
        # One space object per agent, created once: PettingZoo requires the same object every call.
        self._observation_spaces = {
            agent: spaces.Discrete(N_STATES) if observation == "state" else
            spaces.Box(low=0.0, high=np.array([max_range] * 4 + [1.0, 1.0]), dtype=np.float64)
            for agent in self.possible_agents}
        self._action_spaces = {agent: spaces.Discrete(N_ACTIONS) for agent in self.possible_agents}
        self._world: World | None = None
        self._actions = np.zeros(0, dtype=np.int64)
        self._remove_at: dict[str, int] = {}
        self._leaving: set[str] = set()
        self.tick = 0
        self._figure = None
        self._warned_headless = False

    def observation_space(self, agent: str) -> spaces.Space:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self._action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        options = options or {}
        if seed is not None or self._world is None:
            rng = world_rng(self.cfg.seed if seed is None else int(seed))
        else:
            rng = self._world.rng  # no seed: the episode continues the world stream
        self._world = World(self.cfg, self.cfg.agents, rng, track=self.track)
        poses = options.get("poses")
        if poses is not None and np.shape(poses) != (3, self.cfg.agents):
            raise ValueError(f"options['poses'] has shape {np.shape(poses)}; expected (3, {self.cfg.agents})")
        remove_at = dict(options.get("remove_at", {}))
        unknown = set(remove_at) - set(self.possible_agents)
        if unknown:
            raise ValueError(f"options['remove_at'] names unknown agents {sorted(unknown)}; "
                             f"agents are {self.possible_agents[0]}..{self.possible_agents[-1]}")
        self._remove_at = {agent: int(tick) for agent, tick in remove_at.items()}
        self._leaving = set()
        self.agents = list(self.possible_agents)
        self._actions = np.full(self.cfg.agents, STRAIGHT, dtype=np.int64)
        self.tick = 0
        obs = self._world.reset(poses)
        _, cases = reward(obs.distances, obs.inside, self.cfg.reward, self.cfg.sensors)
        observations, infos = self._per_agent(obs, cases)
        if self.render_mode == "human":
            self.render()
        return observations, infos

    def remove_agent(self, agent: str) -> None:
        """Terminate `agent` at the next step; its robot leaves the arena after that step."""
        if agent not in self.agents:
            raise ValueError(f"remove_agent({agent!r}): not a live agent; live: {self.agents}")
        self._leaving.add(agent)

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("step() with no live agents: the episode is over, call reset()")
        index = {agent: i for i, agent in enumerate(self.agents)}
        for agent, action in actions.items():
            if agent not in index:
                raise ValueError(f"action for {agent!r}, which is not a live agent; live: {self.agents}")
            if not self._action_spaces[agent].contains(action):
                raise ValueError(f"action {action!r} of {agent} is not in Discrete(3): 0 right, 1 left, 2 straight")
            self._actions[index[agent]] = int(action)
        obs = self._world.step(self._actions)
        self.tick += 1
        rewards_array, cases = reward(obs.distances, obs.inside, self.cfg.reward, self.cfg.sensors)
        observations, infos = self._per_agent(obs, cases)
        rewards = {agent: float(rewards_array[i]) for agent, i in index.items()}
        leaving = self._leaving | {a for a, t in self._remove_at.items() if a in index and self.tick >= t}
        terminations = {agent: agent in leaving for agent in self.agents}
        truncated = self.tick >= self.cfg.iterations
        truncations = {agent: truncated for agent in self.agents}
        if truncated:
            self.agents = []  # the robots stay on the arena, for render()
        elif leaving:
            self._lift_robots([i for agent, i in index.items() if agent not in leaving])
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    def _lift_robots(self, keep: list[int]) -> None:
        """Take the robots not in `keep` off the arena (the World is re-seated, its stream kept)."""
        self.agents = [self.agents[i] for i in keep]
        self._leaving = set()
        self._actions = self._actions[keep]
        if not keep:
            return  # an empty arena: nothing is stepped again until reset()
        world = self._world
        world.n = len(keep)
        world.avoiding_ticks = world.avoiding_ticks[keep]
        world.reset(poses=world.poses[:, keep])  # given poses: no draw from the pose stream

    def _per_agent(self, obs: Observation, cases: np.ndarray) -> tuple[dict, dict]:
        if self.observation_kind == "state":
            states = encode_state(sensor_states(obs.distances, self.cfg.sensors), obs.inside)
            values = [int(s) for s in states]
        else:
            distances = np.where(np.isfinite(obs.distances), obs.distances, self.cfg.sensors.max_range)
            raw = np.column_stack([distances, obs.inside, obs.nearby]).astype(np.float64)
            values = list(raw)
        observations = {agent: values[i] for i, agent in enumerate(self.agents)}
        infos = {agent: {"case": int(cases[i]), "inside": bool(obs.inside[i]), "nearby": bool(obs.nearby[i]),
                         "distances": obs.distances[i].copy(), "pose": obs.poses[:, i].copy()}
                 for i, agent in enumerate(self.agents)}
        return observations, infos

    def state(self) -> np.ndarray:
        """Poses (3, N) of the robots on the arena: x, y in m, heading in rad."""
        if self._world is None:
            raise RuntimeError("state() before reset()")
        return self._world.poses.copy()

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            warnings.warn("render() without a render_mode: pass render_mode='rgb_array' or 'human'", stacklevel=2)
            return None
        if self._world is None:
            raise RuntimeError("render() before reset()")
        from qrts_swarm.ops.analysis import figures as drawing

        obs = self._world.observe()
        if self.render_mode == "rgb_array":
            if self._figure is None:
                self._figure = drawing.new_figure()
            drawing.draw_frame(self._figure, self.track, self.cfg.robot.arena, obs.poses, obs.nearby,
                               title=f"tick {self.tick}")
            return drawing.figure_rgb(self._figure)
        return self._render_human(drawing, obs)

    def _render_human(self, drawing, obs: Observation) -> None:
        import matplotlib
        import matplotlib.pyplot as plt

        if matplotlib.get_backend().lower() in ("agg", "pdf", "ps", "svg", "cairo", "template"):
            if not self._warned_headless:  # headless: no window to draw into, and no reason to fail
                warnings.warn(f"render_mode='human' with the non-interactive matplotlib backend "
                              f"{matplotlib.get_backend()!r}: nothing is shown; use 'rgb_array'", stacklevel=3)
                self._warned_headless = True
            return None
        if self._figure is None or not plt.fignum_exists(self._figure.number):
            self._figure = plt.figure(figsize=drawing.FRAME_SIZE)
            plt.ion()
            plt.show(block=False)
        drawing.draw_frame(self._figure, self.track, self.cfg.robot.arena, obs.poses, obs.nearby,
                           title=f"tick {self.tick}")
        plt.pause(1.0 / self.metadata["render_fps"])
        return None

    def close(self) -> None:
        if self._figure is not None:
            import matplotlib.pyplot as plt

            plt.close(self._figure)
            self._figure = None
