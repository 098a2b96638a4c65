"""The in-process engine is deterministic. No hash is hard-coded: a run is compared with itself."""

import numpy as np
import pytest

from qrts_swarm.core.config import Config
from qrts_swarm.engine.rundir import q_swarm_sha256
from qrts_swarm.engine.train import train


def fingerprint(result):
    return (q_swarm_sha256(result.q_swarm), result.rewards.tobytes(), result.poses.tobytes(),
            result.violations, result.certificate)


@pytest.mark.parametrize("agents, seed", [(1, 0), (4, 1), (8, 0)])
def test_same_config_twice_gives_the_same_run(agents, seed):
    cfg = Config(agents=agents, episodes=2, iterations=300, seed=seed)
    first, second = train(cfg, record_poses=True), train(cfg, record_poses=True)
    assert fingerprint(first) == fingerprint(second)
    assert first.ticks == 600 and np.isfinite(first.poses).all()


