"""The in-process engine end to end: aggregation modes, the run directory, the CLI's errors."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from qrts_swarm.cli.main import cli
from qrts_swarm.core.config import Config, LinkConfig
from qrts_swarm.core.qrts import swarm_aggregate
from qrts_swarm.engine import rundir
from qrts_swarm.engine.run import run_inprocess
from qrts_swarm.engine.train import train
from qrts_swarm.ops.analysis.figures import run_directory_pictures

SHORT = dict(episodes=2, iterations=300)


def test_one_agent_qrts_is_plain_q_learning_in_the_engine():
    # With one agent Q_sw = Q_1 after every aggregation, so Q-RTS must reproduce independent learning.
    qrts = train(Config(agents=1, aggregation="coordinator", **SHORT))
    plain = train(Config(agents=1, aggregation="independent", **SHORT))
    assert np.count_nonzero(plain.q_local) > 0
    assert np.array_equal(qrts.q_local, plain.q_local)


def test_beta_one_makes_agents_independent():
    cfg = Config(agents=3, **SHORT)
    shared = train(cfg.replace(learning=cfg.learning.__class__(beta=1.0)))
    alone = train(cfg.replace(aggregation="independent", learning=cfg.learning.__class__(beta=1.0)))
    assert np.array_equal(shared.q_local, alone.q_local)


def test_sharing_changes_learning_and_swarm_table_is_eq3():
    cfg = Config(agents=3, **SHORT)
    shared, alone = train(cfg), train(cfg.replace(aggregation="independent"))
    assert not np.array_equal(shared.q_local, alone.q_local)
    assert np.array_equal(shared.q_swarm, swarm_aggregate(shared.q_local))


def test_same_seed_same_tables_other_seed_differs():
    cfg = Config(agents=2, **SHORT)
    a, b, c = train(cfg), train(cfg), train(cfg.replace(seed=1))
    assert rundir.q_swarm_sha256(a.q_swarm) == rundir.q_swarm_sha256(b.q_swarm)
    assert rundir.q_swarm_sha256(a.q_swarm) != rundir.q_swarm_sha256(c.q_swarm)


def test_p2p_without_range_equals_coordinator_and_range_limits_sharing():
    cfg = Config(agents=3, **SHORT)
    coordinator = train(cfg)
    p2p = train(cfg.replace(aggregation="p2p"))
    assert np.array_equal(coordinator.q_local, p2p.q_local)
    # robots never come within 5 cm of each other, so with that range nobody hears anybody
    ranged = train(cfg.replace(aggregation="p2p", links=LinkConfig(comm_range=0.05)))
    alone = train(cfg.replace(aggregation="independent"))
    assert not np.array_equal(ranged.q_local, coordinator.q_local)
    assert np.array_equal(ranged.q_local, alone.q_local)


def test_evaluation_leaves_the_table_unchanged():
    trained = train(Config(agents=1, **SHORT))
    evaluated = train(Config(agents=1, seed=5, **SHORT), training=False, q_init=trained.q_swarm)
    assert np.array_equal(evaluated.q_swarm, trained.q_swarm)


def test_run_directory_has_the_contract_fields(tmp_path):
    summary = run_inprocess(Config(agents=2, episodes=1, iterations=200), tmp_path, progress=False)
    run_directory_pictures(tmp_path)  # what `qrts-swarm run` does once the engine (data only) is done
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["run_id"] == summary["run_id"] and run["config"]["agents"] == 2
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    for key in ("schema", "run_id", "engine", "aggregation", "clock", "seed", "agents", "iterations", "wall_s",
                "ticks_per_s", "mcr_final", "success_rate", "q_swarm_sha256", "members", "faults", "bus"):
        assert key in on_disk, key
    assert on_disk["iterations"] == 200 and len(on_disk["members"]) == 2
    from qrts_swarm.core.metrics import convergence_iteration, final_mcr, mcr, movmean, settled_iteration
    rewards = np.load(tmp_path / "rewards.npz")["rewards"]
    smoothed = movmean(mcr(rewards), on_disk["mcr_window"])
    assert on_disk["convergence_iteration"] == convergence_iteration(smoothed, on_disk["mcr_window"])
    assert on_disk["convergence_iteration_settled"] == settled_iteration(smoothed)
    assert on_disk["mcr_final"] == pytest.approx(final_mcr(mcr(rewards), on_disk["mcr_window"]))
    q, meta, q_local = rundir.load_tables(tmp_path / "tables.npz")
    assert rundir.q_swarm_sha256(q) == on_disk["q_swarm_sha256"]
    assert q_local.shape == (2, 162, 3) and meta["run_id"] == run["run_id"]
    with np.load(tmp_path / "rewards.npz") as data:
        assert data["rewards"].shape == (200, 2) and data["inside"].dtype == bool
    assert (tmp_path / "mcr.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_corrupt_table_file_gives_one_line_error(tmp_path):
    path = tmp_path / "tables.npz"
    rundir.save_tables(path, np.zeros((162, 3)), {"run_id": "x"})
    path.write_bytes(path.read_bytes()[:40])  # truncated, as after a crash mid-copy
    with pytest.raises(rundir.CheckpointError) as err:
        rundir.load_tables(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_atomic_write_leaves_no_temporary_files(tmp_path):
    rundir.write_json(tmp_path / "a.json", {"x": 1})
    rundir.write_json(tmp_path / "a.json", {"x": 2})
    assert json.loads((tmp_path / "a.json").read_text()) == {"x": 2}
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]


@pytest.mark.parametrize("args, needle", [
    (["run", "--agents", "-1"], "agents"),
    (["run", "--agents", "0"], "agents"),
    (["run", "--track", "nowhere"], "nowhere"),
    (["run", "--epsilon", "1.5"], "epsilon"),
    (["run", "--agnets", "3"], "--agnets"),
])
def test_bad_cli_input_is_one_line_and_exit_2(args, needle, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "qrts_swarm", *args, "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert needle in proc.stderr and "Traceback" not in proc.stderr


def test_bad_config_file(tmp_path):
    bad = tmp_path / "cfg.json"
    bad.write_text('{"learning": {"alpha": "fast"}}')
    result = CliRunner().invoke(cli, ["run", "--config", str(bad), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2 and "learning.alpha" in result.output
    bad.write_text("{not json")
    result = CliRunner().invoke(cli, ["run", "--config", str(bad), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2 and "not valid JSON" in result.output


def test_help_lists_commands():
    result = CliRunner().invoke(cli, ["--help"])
    assert result.exit_code == 0 and "run" in result.output
