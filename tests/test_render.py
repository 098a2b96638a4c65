"""Run pictures: poses recorded subsampled by the engine, PNG/GIF from a run directory, CLI errors."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from click.testing import CliRunner

from qrts_swarm.cli.main import cli
from qrts_swarm.core.config import Config
from qrts_swarm.engine import rundir
from qrts_swarm.engine.run import POSE_EVERY, run_inprocess
from qrts_swarm.engine.train import train

CFG = Config(agents=3, iterations=300, episodes=2, seed=3)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    run_inprocess(CFG, out, progress=False)
    return out


def _png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def test_poses_are_every_kth_tick_of_the_full_record(run_dir):
    poses, every, avoiding = rundir.load_poses(run_dir / "poses.npz")
    full = train(CFG, record_poses=True)
    assert every == POSE_EVERY and poses.dtype == np.float32
    assert poses.shape == (600 // every, 3, 3) and avoiding.shape == (600 // every, 3)
    assert np.array_equal(poses, full.poses[::every].astype(np.float32))
    blocks = full.avoiding.reshape(-1, every, 3).any(axis=1)  # avoidance at any tick of each block
    assert np.array_equal(avoiding, blocks)


def test_sampling_keeps_memory_bounded_without_the_full_record():
    result = train(Config(agents=2, iterations=95, episodes=1), pose_every=10)
    assert result.poses is None and result.pose_samples.shape == (10, 3, 2)


def test_render_writes_png_gif_and_curves(run_dir, tmp_path):
    out, gif = tmp_path / "run.png", tmp_path / "run.gif"
    result = CliRunner().invoke(cli, ["render", "--run", str(run_dir), "--out", str(out), "--gif", str(gif)])
    assert result.exit_code == 0, result.output
    width, height = _png_size(out.read_bytes())
    assert width >= 600 and height >= 400 and out.stat().st_size > 20_000
    data = gif.read_bytes()
    assert data[:6] in (b"GIF89a", b"GIF87a") and len(data) > 20_000
    from PIL import Image

    with Image.open(gif) as animation:
        assert animation.n_frames == 30  # the last episode: 300 ticks / 10 per sample, one frame each
    for curve in ("run_mcr.png", "run_srp.png"):
        _png_size((tmp_path / curve).read_bytes())


def test_every_run_directory_gets_its_pictures(tmp_path):
    out = tmp_path / "r"
    result = CliRunner().invoke(cli, ["run", "--engine", "inprocess", "--agents", "2", "--iterations", "200",
                                      "--episodes", "1", "--quiet", "--out", str(out)])
    assert result.exit_code == 0, result.output
    for name in ("mcr.png", "trajectories.png", "srp.png"):
        _png_size((out / name).read_bytes())


def test_render_errors_are_one_line(run_dir, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    result = CliRunner().invoke(cli, ["render", "--run", str(empty), "--out", str(tmp_path / "x.png")])
    assert result.exit_code == 2 and "no run.json" in result.output and len(result.output.strip().splitlines()) == 1
    (tmp_path / "bad").mkdir()
    for name in ("run.json", "rewards.npz"):
        (tmp_path / "bad" / name).write_bytes((run_dir / name).read_bytes())
    (tmp_path / "bad" / "poses.npz").write_bytes(b"truncated")
    result = CliRunner().invoke(cli, ["render", "--run", str(tmp_path / "bad"), "--out", str(tmp_path / "x.png")])
    assert result.exit_code == 2 and "poses.npz" in result.output and len(result.output.strip().splitlines()) == 1
    result = CliRunner().invoke(cli, ["render", "--run", str(run_dir), "--out", str(tmp_path / "x.jpg")])
    assert result.exit_code == 2 and ".png" in result.output


def test_a_bus_runs_robot_columns_are_drawn_in_their_agents_sites(tmp_path):
    from qrts_swarm.ops.analysis.figures import RunData

    run = tmp_path / "sites"
    run_inprocess(Config(agents=4, sites=2, iterations=50, episodes=1, seed=3), run, progress=False)
    assert RunData(run).column_sites(4).tolist() == [0, 1, 0, 1]  # robot i in site i mod 2
    rundir.write_json(run / "summary.json", {"agent_ids": ["a0", "a1", "a2", "a3", "a5"]})  # a5 spawned later
    assert RunData(run).column_sites(5).tolist() == [0, 1, 0, 1, 1]  # column 4 is a5, of site 1


def test_a_run_on_sites_is_drawn_one_arena_per_site(tmp_path):
    run = tmp_path / "sites"
    run_inprocess(Config(agents=8, sites=4, iterations=200, episodes=1, seed=3), run, progress=False)
    out, gif = tmp_path / "sites.png", tmp_path / "sites.gif"
    result = CliRunner().invoke(cli, ["render", "--run", str(run), "--out", str(out), "--gif", str(gif)])
    assert result.exit_code == 0, result.output
    grid = (720, 550)  # 2 x 2 arenas of 3.6 x 2.5 in, a title line, at 100 dpi; one arena is 720 x 520
    assert _png_size(out.read_bytes()) == grid
    from PIL import Image

    with Image.open(gif) as animation:
        assert animation.size == grid and animation.n_frames == 20
