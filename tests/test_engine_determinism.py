"""The in-process engine is deterministic, and its fast paths change no number.

No hash is hard-coded: a run is compared with itself, and the screened certificate run with the
same run on the full (unscreened) certificate computation.
"""

import numpy as np
import pytest

from qrts_swarm.core import avoidance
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


@pytest.mark.parametrize("agents", [1, 4])
def test_certificate_screening_changes_no_number(agents, monkeypatch):
    cfg = Config(agents=agents, episodes=2, iterations=500, seed=3)
    screened = train(cfg, record_poses=True)

    create = avoidance.create_unicycle_differential_drive_barrier_certificate_with_boundary
    full_calls = []

    def unscreened(**kwargs):
        certificate = create(**kwargs)

        def full(dxu, x):
            full_calls.append(1)
            return certificate(dxu, x, screening=False)
        full.stats = certificate.stats
        return full

    monkeypatch.setattr(avoidance, "create_unicycle_differential_drive_barrier_certificate_with_boundary", unscreened)
    reference = train(cfg, record_poses=True)
    assert len(full_calls) == reference.ticks  # the reference really ran the full computation
    assert fingerprint(screened) == fingerprint(reference)
    assert screened.certificate["skipped_feasible"] > 0  # the screen had something to do
