"""What a node knows of the run: its Config (from the world's `config` queryable), the bound on table
values it accepts, an agent's random-stream index, and whether rows come from a member."""

from __future__ import annotations

import json
from typing import Any

from qrts_swarm.bus import Bus, Membership, keys
from qrts_swarm.bus.codec import q_bound
from qrts_swarm.core.config import Config
from qrts_swarm.core.reward import reward_bound

CONFIG_REQUEST = "config"  # request id of the world's `reply` on keys.config(run)


def bus_refusal(cfg: Config) -> str | None:
    """Why the bus cannot run cfg (one line), or None. Sites on the bus (a world server each) run in lockstep; the
    realtime clock across sites is not built yet."""
    if cfg.sites > 1 and cfg.clock != "lockstep":
        return (f"--sites {cfg.sites} with --clock {cfg.clock}: the bus runs several sites in lockstep only for now; "
                "use --clock lockstep, or --engine inprocess")
    return None


def run_q_bound(cfg: Config) -> float:
    return q_bound(reward_bound(cfg.reward), cfg.learning.gamma)


def config_as_data(cfg: Config) -> dict[str, Any]:
    """Config.to_dict() as plain JSON data (tuples -> lists), fit for a `reply` result map."""
    return json.loads(json.dumps(cfg.to_dict()))


def fetch_config(bus: Bus, timeout: float = 3.0) -> Config | None:
    """The run's Config from the world's config queryable, or None if nobody answers."""
    for _, message in bus.get(keys.config(bus.run_id), "reply", timeout=timeout):
        if message.get("ok") and isinstance(message.get("result"), dict):
            return Config.from_dict(message["result"]).validate()
    return None


def from_member(bus: Bus, membership: Membership, agent: str, *known) -> bool:
    """Rows count only from an agent in one of `known` (a tick's list, the swarm's members) or whose token
    is alive: a forged id would add a member to eq. 3. Otherwise the message is refused and counted."""
    if any(agent in ids for ids in known) or agent in membership.ids("agent"):
        return True
    bus.reject("unknown_sender", f"q_rows from {agent!r}, neither a member nor alive")
    return False
