"""Every parameter of a run in one typed object, the paper's (or the Robotarium's) value as default.

    cfg = Config()                                    # the paper's setting
    cfg = Config(agents=8, learning=LearningConfig(step_delay=0))
    cfg = Config.from_dict(json.load(open("run.json"))["config"])

Sections: `robot` (GRITSBot-X and arena, docs/design.md "The robots and the arena"), `sensors` (the 4 ultrasonic rays, Table 1),
`reward` (the 13 pose cases of Fig. 2/3), `learning` (eqs. 1-3, epsilon, step delay),
`avoidance` (Algorithm 1 and the robust barrier certificate). `Config.validate()` raises
`ConfigError` with one line naming the field and what is accepted.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any


class ConfigError(ValueError):
    """A config value is outside what is accepted; the message names the field and the fix."""


def flag(default: Any, help: str, choices: tuple[str, ...] = ()) -> Any:
    """A field that `qrts-swarm run` and `world` also take as a flag, --name-with-dashes: its help text
    and accepted values are written here, its default is the field's (cli/options.py makes the flags)."""
    return field(default=default, metadata={"flag": help, "choices": choices})


@dataclass(frozen=True)
class RobotConfig:
    """GRITSBot-X unicycles in the Robotarium arena (rps constants)."""

    time_step: float = 0.033  # s, forward Euler step of the Robotarium
    wheel_radius: float = 0.016  # m
    base_length: float = 0.105  # m, distance between the wheels
    max_wheel_speed: float = 12.5  # rad/s, per-wheel clip
    diameter: float = 0.11  # m
    arena: tuple[float, float, float, float] = (-1.6, 1.6, -1.0, 1.0)  # x_min, x_max, y_min, y_max
    collision_distance: float = 0.135  # m, rps collision check after the centre offset
    collision_offset: float = 0.025  # m, rps moves each centre this far forward before checking
    max_robots: int = 50
    # The paper's actions: constant linear speed, angular speed +w (left), -w (right) or 0.
    # 0.12 m/s with 1.2 rad/s keeps both wheels at <= 11.4 rad/s, under the 12.5 clip.
    linear_speed: float = 0.12  # m/s
    angular_speed: float = 1.2  # rad/s


@dataclass(frozen=True)
class SensorConfig:
    """Four ultrasonic range sensors: three at the front, one at the back (paper §2.1)."""

    angles_deg: tuple[float, ...] = (60.0, 0.0, -60.0, 180.0)  # front-left, front, front-right, back
    max_range: float = 1.0  # m; no echo within range -> inf
    noise_std: float = 0.0  # m, Gaussian noise on a finite reading
    dropout: float = 0.0  # probability that a reading is lost (reads inf)
    near: float = 0.2  # Table 1: d <= near -> state 1
    mid: float = 0.5  # Table 1: near < d <= mid -> state 2; d > mid (and inf) -> state 3


@dataclass(frozen=True)
class RewardConfig:
    """Values of the 13 pose cases of Fig. 2/3 (the paper gives none; these are ours, see docs/learning.md).

    reward = general (inside or outside) + the case value + (cases 3-10) a term in the minimum
    border distance d seen by the sensors, d capped at distance_cap. Every inside total is >= 0
    and every outside total <= -1.25, so staying in, centred, is the best long-run behaviour.
    """

    inside: float = 1.0  # general reward for being inside the track
    outside: float = -1.0  # general penalty for being outside
    middle_clear: float = 1.0  # case 1: centred, nothing ahead within sensors.mid (the best pose)
    middle_bend: float = 0.8  # case 2: centred, a border ahead within sensors.mid (a bend)
    towards_border: float = -0.5  # cases 3-4: off-centre, one side border nearer (+ inside_distance_gain * d)
    at_border: float = -1.0  # case 5: heading straight at a border (+ inside_distance_gain * d)
    came_out: float = -1.0  # cases 6-7: just came out, the track behind (- outside_distance_gain * d)
    passing_by: float = -0.5  # case 8: only a side sensor sees the track (- outside_distance_gain * d)
    heading_in: float = -0.25  # cases 9-10: the track ahead, not behind (- outside_distance_gain * d)
    lost: float = -2.5  # case 11: no sensor sees the track (the highest penalty)
    leaving: float = -1.0  # case 12: every sensor sees the track, the nearest border behind
    entering: float = -0.25  # case 13: every sensor sees the track, the nearest border ahead
    inside_distance_gain: float = 1.0  # per m of border distance d, added in cases 3-5: farther from the border is better
    outside_distance_gain: float = 1.0  # per m of border distance d, subtracted in cases 6-10: farther from the track is worse
    distance_cap: float = 1.0  # m (= sensors.max_range), d beyond counts as this: keeps |r| bounded


@dataclass(frozen=True)
class LearningConfig:
    """Q-learning (eq. 1) and Q-RTS (eqs. 2-3), paper §2.2, §2.4, §2.6.3."""

    alpha: float = 0.2  # learning rate
    gamma: float = 0.8  # discount
    # 0.2: the paper's figures read its "epsilon 0.8" as the probability of the greedy action (docs/design.md);
    # qrts_swarm/data/arms/text.json keeps the text's reading, 0.8 random
    epsilon: float = flag(0.2, "Exploration while training: the probability of a random action.")
    eval_epsilon: float = 0.0  # while evaluating
    beta: float = flag(0.1, "Q-RTS independence factor of eq. 2 (1 = independent agents).")
    step_delay: int = flag(1, "D: hold each action D iterations after a Q-learning step.")
    far_away_search: bool = True  # no sensor sees the track -> random action != previous


@dataclass(frozen=True)
class AvoidanceConfig:
    """Collision avoidance (Algorithm 1) and the barrier certificate run on every robot."""

    nearby_distance: float = 0.3  # m, another robot this close pauses learning
    goal_distance: float = 0.3  # m, goal ahead along the heading
    velocity_magnitude_limit: float = 0.15  # m/s, si position controller clip (rps default)
    barrier_gain: float = 150.0  # rps create_unicycle_differential_drive_barrier_certificate_with_boundary
    safety_radius: float = 0.17  # m
    projection_distance: float = 0.05  # m
    disturbance: float = 5.0  # rad/s, wheel-speed disturbance box
    certificate: bool = True  # run the robust certificate
    # all: every robot every tick (rps's habit); avoiding: only the robots in Algorithm 1, the paper's
    # "between two adjacent agents" (the nearby flag is symmetric, so their neighbours are included)
    certificate_scope: str = "all"
    arena_boundary: bool = True  # rps's _with_boundary rows; MATLAB's create_uni_barrier_certificate2 has none

    CERTIFICATE_SCOPES = ("all", "avoiding")


@dataclass(frozen=True)
class LinkConfig:
    """The link model of knowledge messages (core/links.py, docs/resilience.md): loss, delay, range,
    partitions, churn; the defaults are a perfect network and exact lockstep."""

    loss: float = flag(0.0, "Probability that one knowledge message is lost on one link (seeded, exact).")
    delay: int = 0  # ticks a knowledge message takes to arrive
    comm_range: float = flag(0.0, "p2p/relay: rows reach only peers this close, metres (0 = any).")
    staleness: int = flag(0, "K: decide at tick t on the rows of tick t - K; a row still missing then is skipped.")
    # ({"from": tick, "until": tick, "groups": [[-1, 0, 1], [2, 3]]}, ...): links between groups are cut in
    # [from, until); nodes are agent indices, -1 the coordinator; a node in no group is alone
    partitions: tuple = ()
    # between sites (Config.sites; a site's agents are the indices i with i mod sites == s): {"sites": [a, b],
    # "loss": p} loses messages between sites a and b (either way; a == b: inside site a; -1 the coordinator) with
    # p instead of `loss`
    site_loss: tuple = ()
    # {"sites": [a, b], "delay": d}: messages between sites a and b take d ticks instead of `delay` (as site_loss)
    site_delay: tuple = ()
    # as `partitions`, with groups of sites ({"from", "until", "groups": [[0, 1], [2]]}; -1 the coordinator)
    site_partitions: tuple = ()
    churn_every: int = 0  # ticks; at each multiple, churn_fraction of the learners are replaced by new ones
    churn_fraction: float = 0.25


@dataclass(frozen=True)
class Config:
    """One run: the swarm, the protocol (episodes of `iterations` ticks) and every section above."""

    AGGREGATIONS = ("coordinator", "p2p", "relay", "independent")
    CLOCKS = ("lockstep", "realtime")
    RESETS = ("arena", "track")

    agents: int = flag(4, "Number of agents.")
    iterations: int = flag(5000, 'Iterations per episode (a "simulation" in the paper).')
    episodes: int = flag(200, "Episodes, each from random poses.")  # 200 x 5000 = 1M iterations
    track: str = flag("ellipse", "Track preset or a JSON track file.")
    sites: int = flag(1, "Arenas the robots are dealt to in turn, each a Robotarium with its own world.")
    site_tracks: tuple = ()  # one preset or JSON track file per site; empty: `track` in every site
    seed: int = flag(0, "Seed of every random stream.")
    aggregation: str = flag("coordinator", "How the swarm table is built (relay: p2p forwarding what it heard).",
                            AGGREGATIONS)
    clock: str = flag("lockstep", "lockstep (deterministic) or realtime (30 Hz).", CLOCKS)
    reset: str = "arena"  # where robots start an episode: arena (anywhere) | track (inside it)
    robot: RobotConfig = field(default_factory=RobotConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    learning: LearningConfig = field(default_factory=LearningConfig)
    avoidance: AvoidanceConfig = field(default_factory=AvoidanceConfig)
    links: LinkConfig = field(default_factory=LinkConfig)

    def replace(self, **changes: Any) -> "Config":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Config":
        """Build a Config from nested dicts (a JSON config file); unknown keys are errors."""
        if isinstance(data, dict) and "comm_range" in data:  # before 0.3: a top-level key, now links.comm_range
            data = {**data, "links": {"comm_range": data["comm_range"], **data.get("links", {})}}
            del data["comm_range"]
        return _from_dict(cls, data, "")

    def validate(self) -> "Config":
        lr = self.learning
        sites = self.sites if isinstance(self.sites, int) and self.sites >= 1 else 1  # (a bad one is named below)
        checks = [
            (isinstance(self.sites, int) and self.sites >= 1, "sites", "an integer >= 1"),
            (isinstance(self.agents, int) and sites <= self.agents <= sites * self.robot.max_robots,
             "agents", f"an integer from {sites} to {sites * self.robot.max_robots}: a robot at least and "
             f"{self.robot.max_robots} at most per site (--sites adds arenas)"),
            (len(self.site_tracks) in (0, sites) and all(isinstance(t, str) for t in self.site_tracks),
             "site_tracks", "empty (every site on `track`) or one track preset or file per site"),
            (isinstance(self.iterations, int) and self.iterations >= 1, "iterations", "an integer >= 1"),
            (isinstance(self.episodes, int) and self.episodes >= 1, "episodes", "an integer >= 1"),
            (self.aggregation in self.AGGREGATIONS, "aggregation", " | ".join(self.AGGREGATIONS)),
            (self.clock in self.CLOCKS, "clock", " | ".join(self.CLOCKS)),
            (self.reset in self.RESETS, "reset", " | ".join(self.RESETS)),
            (self.avoidance.certificate_scope in AvoidanceConfig.CERTIFICATE_SCOPES, "avoidance.certificate_scope",
             " | ".join(AvoidanceConfig.CERTIFICATE_SCOPES)),
            (self.links.comm_range >= 0, "links.comm_range", "a distance in metres >= 0 (0 = unlimited)"),
            (self.links.comm_range == 0 or self.aggregation in ("p2p", "relay"), "links.comm_range",
             "0 unless aggregation is p2p or relay (the coordinator has no position)"),
            (0.0 <= self.links.loss < 1.0, "links.loss", "a probability in [0, 1)"),
            (isinstance(self.links.delay, int) and 0 <= self.links.delay <= MAX_LAG, "links.delay",
             f"an integer from 0 to {MAX_LAG} ticks"),
            (isinstance(self.links.staleness, int) and 0 <= self.links.staleness <= MAX_LAG, "links.staleness",
             f"an integer from 0 to {MAX_LAG} ticks"),
            (isinstance(self.links.churn_every, int) and self.links.churn_every >= 0, "links.churn_every",
             "an integer >= 0 (0 = no churn)"),
            (0.0 < self.links.churn_fraction <= 1.0, "links.churn_fraction", "a fraction in (0, 1]"),
            (all(_partition_ok(p) for p in self.links.partitions), "links.partitions",
             'a list of {"from": tick, "until": tick, "groups": [[node, ...], ...]} (nodes: agent indices, -1 the coordinator)'),
            (all(_site_link_ok(e, sites, "loss") for e in self.links.site_loss), "links.site_loss",
             f'a list of {{"sites": [a, b], "loss": p}} (sites 0 to {sites - 1}, -1 the coordinator; p in [0, 1))'),
            (all(_site_link_ok(e, sites, "delay") for e in self.links.site_delay), "links.site_delay",
             f'a list of {{"sites": [a, b], "delay": d}} (sites 0 to {sites - 1}, -1 the coordinator; d an integer '
             f'from 0 to {MAX_LAG} ticks)'),
            (all(_partition_ok(p, sites) for p in self.links.site_partitions), "links.site_partitions",
             f'a list of {{"from": tick, "until": tick, "groups": [[site, ...], ...]}} (sites 0 to {sites - 1}, '
             '-1 the coordinator)'),
            (0.0 <= lr.alpha <= 1.0, "learning.alpha", "a number in [0, 1]"),
            (0.0 <= lr.gamma < 1.0, "learning.gamma", "a number in [0, 1)"),
            (0.0 <= lr.epsilon <= 1.0, "learning.epsilon", "a number in [0, 1]"),
            (0.0 <= lr.eval_epsilon <= 1.0, "learning.eval_epsilon", "a number in [0, 1]"),
            (0.0 <= lr.beta <= 1.0, "learning.beta", "a number in [0, 1]"),
            (isinstance(lr.step_delay, int) and 0 <= lr.step_delay <= 100, "learning.step_delay",
             "an integer from 0 to 100"),
            (len(self.sensors.angles_deg) == 4, "sensors.angles_deg", "four angles in degrees"),
            (self.sensors.max_range > 0, "sensors.max_range", "a positive distance in metres"),
            (0.0 <= self.sensors.dropout <= 1.0, "sensors.dropout", "a probability in [0, 1]"),
            (self.sensors.noise_std >= 0, "sensors.noise_std", "a non-negative distance in metres"),
            (0 < self.sensors.near < self.sensors.mid, "sensors.near/mid", "0 < near < mid"),
            (self.robot.time_step > 0, "robot.time_step", "a positive number of seconds"),
        ]
        for ok, name, accepted in checks:
            if not ok:
                raise ConfigError(f"invalid {name}: {_current(self, name)!r}; accepted: {accepted}")
        return self


MAX_LAG = 16  # ticks of delay or staleness: rows are kept aside this long at most


def _partition_ok(cut: Any, nodes: int | None = None) -> bool:
    """A partition {"from", "until", "groups"}: groups of node numbers >= -1 (and below `nodes` if given)."""
    try:
        return (set(cut) == {"from", "until", "groups"} and all(isinstance(cut[k], int) for k in ("from", "until"))
                and all(isinstance(node, int) and -1 <= node < (nodes if nodes is not None else math.inf)
                        for group in cut["groups"] for node in group))
    except TypeError:
        return False


def _site_link_ok(entry: Any, sites: int, setting: str) -> bool:
    """{"sites": [a, b], setting: value}: two sites (-1 the coordinator) and a loss in [0, 1) or a delay in ticks."""
    try:
        pair, value = entry["sites"], entry[setting]
        value_ok = (isinstance(value, (int, float)) and not isinstance(value, bool) and 0.0 <= value < 1.0
                    if setting == "loss" else isinstance(value, int) and not isinstance(value, bool)
                    and 0 <= value <= MAX_LAG)
        return (set(entry) == {"sites", setting} and len(pair) == 2 and value_ok
                and all(isinstance(s, int) and not isinstance(s, bool) and -1 <= s < sites for s in pair))
    except (TypeError, KeyError):
        return False


def _current(cfg: Config, dotted: str) -> Any:
    obj: Any = cfg
    for part in dotted.split("/")[0].split("."):
        obj = getattr(obj, part, None)
    return obj


def _from_dict(cls: type, data: Any, where: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"invalid {where or 'config'}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{where}.{key}" if where else key
        if key not in fields:
            raise ConfigError(f"unknown config key {name!r}; accepted: {', '.join(fields)}")
        default = getattr(cls(), key)
        if dataclasses.is_dataclass(default):
            kwargs[key] = _from_dict(type(default), value, name)
        elif isinstance(default, tuple):
            if not isinstance(value, (list, tuple)):
                raise ConfigError(f"invalid {name}: expected a list, got {value!r}")
            kwargs[key] = tuple(value)
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"invalid {name}: expected true or false, got {value!r}")
            kwargs[key] = value
        elif isinstance(default, (int, float)) and not isinstance(default, bool):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"invalid {name}: expected a number, got {value!r}")
            if isinstance(default, int) and not float(value).is_integer():
                raise ConfigError(f"invalid {name}: expected an integer, got {value!r}")
            if not math.isfinite(value):
                raise ConfigError(f"invalid {name}: expected a finite number, got {value!r}")
            kwargs[key] = type(default)(value)
        elif isinstance(default, str):
            if not isinstance(value, str):
                raise ConfigError(f"invalid {name}: expected a string, got {value!r}")
            kwargs[key] = value
        else:
            kwargs[key] = value
    return cls(**kwargs)
