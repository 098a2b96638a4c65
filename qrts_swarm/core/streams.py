"""Random streams derived from (seed, role, index), so that every process of a distributed run
draws exactly the numbers the in-process engine draws for the same robot or agent."""

from __future__ import annotations

import zlib

import numpy as np

WORLD = 0  # the world's stream: initial poses, sensor noise and dropout
AGENT = 1  # one stream per agent: exploration and the far-away search


def world_rng(seed: int, site: int = 0) -> np.random.Generator:
    """The stream of site `site`'s world (site 0: the one world of a single-arena run, as before sites)."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, WORLD] + ([site] if site else []))))


def agent_rng(seed: int, index: int) -> np.random.Generator:
    """The stream of agent `index` (agent id "a<index>"), the same in every engine."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, AGENT, index])))


def agent_index(agent_id: str) -> int:
    """The agent's random-stream index: "a5" -> 5 (as in the in-process engine); other ids hash above 10**6."""
    if agent_id[:1] == "a" and agent_id[1:].isdigit():
        return int(agent_id[1:])
    return 1_000_000 + zlib.crc32(agent_id.encode()) % 1_000_000
