"""export-robotarium: a trained table -> one script rps runs with no Robotarium error and the robots
on the track, for both rps APIs, each run by the real package in its own environment: --api 2 by rps
2.1.0 (the Robotarium's simulator today, tests/rps_envs.py), --api 0 by rps 0.0.0 from PyPI (this one).

The table is trained here, every time (nothing is cached across runs): 8 agents share Q-RTS for
20 episodes of 2000 ticks starting inside the track (320k agent-iterations, ~30 s on an idle
core). Shorter training leaves tables that lose a robot for long stretches from some starts.
"""

from __future__ import annotations

import ast
import json
import os
import runpy
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from qrts_swarm.cli.main import cli
from qrts_swarm.core.config import Config
from qrts_swarm.core.sensors import read_sensors
from qrts_swarm.core.state import sensor_states
from qrts_swarm.core.state import encode_state
from qrts_swarm.core.tracks import get_track
from qrts_swarm.engine.run import run_inprocess
from rps_envs import rps2_python

TRAIN = Config(agents=8, iterations=2000, episodes=20, reset="track", seed=1)
ROBOTS = 4
STEPS = 3000  # 99 s on the testbed
RPS_IMPORTS = {"rps.robotarium", "rps.utilities.transformations", "rps.utilities.barrier_certificates",
               "rps.utilities.misc", "rps.utilities.controllers"}


@pytest.fixture(scope="module")
def scripts(tmp_path_factory):
    """{api: script} for one table trained here: the default export (API 2) and --api 0."""
    out = tmp_path_factory.mktemp("export")
    run_inprocess(TRAIN, out / "run", progress=False)
    made = {}
    for api, flags in ((2, []), (0, ["--api", "0"])):
        made[api] = out / f"qrts_robotarium_{api}.py"
        result = CliRunner().invoke(cli, ["export-robotarium", "--q", str(out / "run" / "tables.npz"),
                                          "--agents", str(ROBOTS), "--out", str(made[api]), *flags])
        assert result.exit_code == 0, result.output
        assert f"for rps API {api}" in result.output
    return made


@pytest.fixture(scope="module")
def exported(scripts):
    return scripts[0]


def _run(script, python=sys.executable, **env):
    return subprocess.run([python, str(script)], capture_output=True, text=True, timeout=300,
                          cwd=script.parent, env={**os.environ, "MPLBACKEND": "Agg", **env})


def _report(done):
    assert done.returncode == 0, done.stderr[-2000:]
    line = next(text for text in done.stdout.splitlines() if text.startswith('{"qrts_export"'))
    print(line)  # the measured share and error counts, for the record (pytest -s)
    return json.loads(line)


@pytest.mark.parametrize("api", [2, 0])
def test_script_imports_only_rps_and_numpy(scripts, api):
    tree = ast.parse(scripts[api].read_text())
    modules = {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    modules |= {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    assert modules - {"json", "os", "random"} == RPS_IMPORTS | {"numpy"}  # nothing of ours: the Robotarium has only rps


def test_api_2_calls_only_what_rps_2_1_defines(scripts):
    """Every rps name the --api 2 script uses is defined by rps 2.1's modules, and the old API's are gone."""
    text = scripts[2].read_text()
    assert "create_uni_barrier_certificate_with_boundary(" in text and "r.debug()" in text
    assert "differential_drive" not in text and "call_at_scripts_end" not in text and "r.axes" not in text
    defined = subprocess.run([rps2_python(), "-c", (
        "import rps.utilities.barrier_certificates as b, rps.utilities.controllers as c; "
        "print(all(hasattr(m, n) for m, n in ((b, 'create_uni_barrier_certificate_with_boundary'), "
        "(c, 'create_si_position_controller'))))")], capture_output=True, text=True)
    assert defined.stdout.strip() == "True", defined.stderr


def test_api_2_script_runs_on_rps_2_1_without_errors_and_stays_on_the_track(scripts):
    done = _run(scripts[2], rps2_python(), QRTS_SHOW_FIGURE="0", QRTS_REAL_TIME="0", QRTS_ITERATIONS=str(STEPS))
    report = _report(done)
    assert report["iterations"] == STEPS and report["robots"] == ROBOTS
    assert report["errors"] == {"boundary": 0, "collision": 0, "actuator": 0}
    assert "No errors or warnings in your simulation!" in done.stdout  # rps 2.1's own verdict at r.debug()
    assert report["inside_share"] >= 0.90


def test_api_2_script_draws_its_track_on_the_rps_2_1_figure(scripts, tmp_path):
    # the figure is on (the Robotarium shows it): rps 2.1 draws on Agg; the track lines are on r._axes_handle
    probe = tmp_path / "probe.py"
    probe.write_text(
        "import runpy, sys\n"
        "import matplotlib.pyplot as plt\n"
        "runpy.run_path(sys.argv[1], run_name='__main__')\n"
        "axes = plt.gcf().axes[0]\n"
        "print('track lines', sum(len(line.get_xydata()) > 10 for line in axes.get_lines()))\n")
    done = subprocess.run([rps2_python(), str(probe), str(scripts[2])], capture_output=True, text=True, timeout=300,
                          cwd=tmp_path, env={**os.environ, "MPLBACKEND": "Agg", "QRTS_REAL_TIME": "0",
                                             "QRTS_ITERATIONS": "5"})
    assert done.returncode == 0, done.stderr[-2000:]
    assert "track lines 2" in done.stdout


def test_inline_sensors_and_state_agree_with_the_core(exported):
    script = runpy.run_path(str(exported), run_name="not_main")
    cfg, track = Config(), get_track("ellipse")
    rng = np.random.default_rng(0)
    poses = np.vstack([rng.uniform(-1.55, 1.55, 400), rng.uniform(-0.95, 0.95, 400), rng.uniform(-np.pi, np.pi, 400)])
    core = read_sensors(poses, track, cfg.sensors)
    inline = script["read_sensors"](poses)
    assert np.array_equal(np.isinf(core), np.isinf(inline))
    assert np.allclose(core[np.isfinite(core)], inline[np.isfinite(inline)], atol=1e-12)
    inside = track.contains(poses[:2])
    assert np.array_equal(script["in_track"](poses[:2]), inside)
    assert np.array_equal(script["encode_state"](core, inside), encode_state(sensor_states(core, cfg.sensors), inside))
    assert script["Q"].shape == (162, 3) and script["N_ROBOTS"] == ROBOTS
    assert track.contains(script["INITIAL_POSES"][:2]).all()


def test_api_0_script_runs_on_rps_0_0_0_without_errors_and_stays_on_the_track(exported):
    done = _run(exported, QRTS_SHOW_FIGURE="0", QRTS_ITERATIONS=str(STEPS))
    report = _report(done)
    assert report["iterations"] == STEPS and report["robots"] == ROBOTS
    assert report["errors"] == {"boundary": 0, "collision": 0, "actuator": 0}
    assert "No errors in your simulation!" in done.stdout  # rps's own verdict at call_at_scripts_end
    assert report["inside_share"] >= 0.90


def test_script_draws_the_track_on_the_robotarium_figure(exported):
    # The Robotarium shows its figure (show_figure=True by default in the script). rps 0.0.0 from PyPI
    # cannot draw its robots with current matplotlib (RegularPolygon's arguments became keyword-only),
    # so the drawing is checked on an Agg axes of our own, as r.axes would be.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    script = runpy.run_path(str(exported), run_name="not_main")
    assert 'os.environ.get("QRTS_SHOW_FIGURE", "1")' in exported.read_text()
    fig, axes = plt.subplots()
    script["draw_track"](axes)
    lines = axes.get_lines()
    assert len(lines) == 2 and all(np.allclose(line.get_xydata()[0], line.get_xydata()[-1]) for line in lines)
    track = get_track("ellipse")
    assert {len(line.get_xydata()) for line in lines} == {len(track.outer) + 1, len(track.inner) + 1}
    plt.close(fig)


def test_a_corrupt_table_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "tables.npz"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    result = CliRunner().invoke(cli, ["export-robotarium", "--q", str(bad), "--agents", "2",
                                      "--out", str(tmp_path / "s.py")])
    assert result.exit_code == 2 and "not a readable table file" in result.output
    assert len(result.output.strip().splitlines()) == 1 and not (tmp_path / "s.py").exists()
    result = CliRunner().invoke(cli, ["export-robotarium", "--q", str(tmp_path / "none.npz"), "--agents", "2",
                                      "--out", str(tmp_path / "s.py")])
    assert result.exit_code == 2 and "no such table file" in result.output


def test_an_unknown_api_is_one_line_exit_2(tmp_path):
    result = CliRunner().invoke(cli, ["export-robotarium", "--q", str(tmp_path / "t.npz"), "--agents", "2",
                                      "--out", str(tmp_path / "s.py"), "--api", "1"])
    assert result.exit_code == 2 and "'1' is not one of '2', '0'" in result.output
    assert not (tmp_path / "s.py").exists()
