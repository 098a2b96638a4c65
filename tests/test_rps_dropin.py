"""All of rps 2.1 through `qrts-swarm rps`, and its exact behaviour when asked, against the real rps 2.1 (its own
venv, tests/rps_envs.py) and the real cvxopt: every module of rps 2.1's package is offered with its names, the
graph utilities give rps 2.1's numbers (and random draws), a script on a graph Laplacian runs, by default with
rps 2.1's verdict line and under --certificates rps to rps 2.1's end state, iterations and error counts."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from qrts_swarm.ops.bench.rps_scripts import EXACT_DISTANCE, report_lines
from qrts_swarm.robotarium.utilities import graph
from rps_envs import EXAMPLES, run_dropin, run_rps2, under_rps2

# every module of the installed rps 2.1 package, with the functions and classes it defines (and their methods)
LIST_RPS2 = """
    import importlib, inspect, pkgutil, rps
    names = {}
    for info in pkgutil.walk_packages(rps.__path__, "rps."):
        module = importlib.import_module(info.name)
        own = {}
        for name, value in vars(module).items():
            if (inspect.isfunction(value) or inspect.isclass(value)) and value.__module__ == info.name:
                own[name] = sorted(n for n, v in vars(value).items() if inspect.isfunction(v)) \\
                    if inspect.isclass(value) else []
        names[info.name] = own
    print(json.dumps(names))
"""

PROBE = """
import importlib, json, sys
wanted = json.loads(open(sys.argv[1]).read())
missing = []
for module_name, names in wanted.items():
    module = importlib.import_module(module_name)
    for name, methods in names.items():
        value = getattr(module, name, None)
        if value is None:
            missing.append(f"{module_name}.{name}")
        missing += [f"{module_name}.{name}.{m}" for m in methods if not hasattr(value, m)]
print(json.dumps({"modules": len(wanted), "missing": missing}))
"""


@pytest.mark.parametrize("certificates", ["osqp", "rps"])
def test_every_module_of_rps_2_1_is_offered_with_its_names(certificates, tmp_path):
    """The script lives outside any rps tree, so nothing is borrowed from one: the drop-in answers it all."""
    (tmp_path / "wanted.json").write_text(json.dumps(under_rps2(LIST_RPS2, None)))
    (tmp_path / "probe.py").write_text(PROBE)
    wanted = json.loads((tmp_path / "wanted.json").read_text())
    assert {"rps.utilities.graph", "rps.__version__",
            "rps.examples.state_estimation.extended_kalman_filter.uni_ekf"} <= set(wanted)
    done = subprocess.run([sys.executable, "-m", "qrts_swarm", "rps", "--no-figure", "--certificates", certificates,
                           str(tmp_path / "probe.py"), str(tmp_path / "wanted.json")], capture_output=True, text=True,
                          timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout.strip().splitlines()[-1]) == {"modules": len(wanted), "missing": []}


GRAPH_CASES = """
    from rps.utilities.graph import *
    out = {"complete": [completeGL(n).tolist() for n in range(1, 9)],
           "cycle": [cycleGL(n).tolist() for n in range(3, 9)], "line": [lineGL(n).tolist() for n in range(2, 9)],
           "random": [], "neighbours": [], "disk": []}
    for seed, v, e, kind in data["random"]:  # seeded draws: the Laplacian, then the generator's next number
        np.random.seed(seed)
        L = (random_connectedGL if kind == "connected" else randomGL)(v, e)
        out["random"].append([L.tolist(), np.random.rand()])
        out["neighbours"].append([topological_neighbors(L, a).tolist() for a in range(v)])
    for poses, delta in data["disk"]:
        poses = np.array(poses)
        out["disk"].append([delta_disk_neighbors(poses, a, delta).tolist() for a in range(poses.shape[1])])
    errors = []
    for call in ("cycleGL(2)", "lineGL(1)", "randomGL(3, -1)", "topological_neighbors(cycleGL(3), 3)",
                 "delta_disk_neighbors(np.zeros((3, 2)), -1, 1.0)"):
        try:
            eval(call)
        except AssertionError as exc:
            errors.append(str(exc))
    out["errors"] = errors
    print(json.dumps(out))
"""


def test_graph_functions_equal_rps_2_1s_on_random_graphs():
    rng = np.random.default_rng(11)
    random_cases = [(int(rng.integers(1 << 30)), int(v), int(rng.integers(0, v * (v - 1) // 2 + 4)), kind)
                    for v in rng.integers(1, 16, 24) for kind in ("connected", "any")]
    disk_cases = [(np.vstack((rng.uniform(-1.5, 1.5, (2, n)), rng.uniform(-np.pi, np.pi, n))).tolist(),
                   float(rng.uniform(0.1, 1.5))) for n in rng.integers(1, 12, 12)]
    theirs = under_rps2(GRAPH_CASES, {"random": random_cases, "disk": disk_cases})
    assert [graph.completeGL(n).tolist() for n in range(1, 9)] == theirs["complete"]
    assert [graph.cycleGL(n).tolist() for n in range(3, 9)] == theirs["cycle"]
    assert [graph.lineGL(n).tolist() for n in range(2, 9)] == theirs["line"]
    edges = 0
    for (seed, v, e, kind), (laplacian, after), neighbours in zip(random_cases, theirs["random"], theirs["neighbours"]):
        np.random.seed(seed)  # the same global generator rps 2.1 draws from: the same graph and the same state after
        mine = (graph.random_connectedGL if kind == "connected" else graph.randomGL)(v, e)
        assert mine.tolist() == laplacian and np.random.rand() == after
        found = [graph.topological_neighbors(mine, a) for a in range(v)]
        assert [f.tolist() for f in found] == neighbours and all(f.dtype == np.int64 for f in found)
        edges += int(np.trace(mine)) // 2
    assert edges > 100  # the random cases were graphs, not mostly empty ones
    close = 0
    for (poses, delta), neighbours in zip(disk_cases, theirs["disk"]):
        mine = [graph.delta_disk_neighbors(np.array(poses), a, delta).tolist() for a in range(len(poses[0]))]
        assert mine == neighbours
        close += sum(map(len, mine))
    assert close > 20
    errors = []
    for call in (lambda: graph.cycleGL(2), lambda: graph.lineGL(1), lambda: graph.randomGL(3, -1),
                 lambda: graph.topological_neighbors(graph.cycleGL(3), 3),
                 lambda: graph.delta_disk_neighbors(np.zeros((3, 2)), -1, 1.0)):
        with pytest.raises(AssertionError) as raised:
            call()
        errors.append(str(raised.value))
    assert errors == theirs["errors"]


# a script of ours on rps 2.1's graph utilities (the Robotarium's own consensus examples take 1000-5000 steps)
GRAPH_SCRIPT = """
import numpy as np
import rps.robotarium as robotarium
from rps.utilities.graph import random_connectedGL, topological_neighbors, delta_disk_neighbors
from rps.utilities.transformations import create_si_to_uni_dynamics
from rps.utilities.barrier_certificates import create_uni_barrier_certificate_with_boundary

N = 6
r = robotarium.Robotarium(number_of_robots=N, show_figure=False, sim_in_real_time=True)
L = random_connectedGL(N, 3)  # drawn from numpy's global generator, after the charger drive's noise
si_to_uni = create_si_to_uni_dynamics()
certificate = create_uni_barrier_certificate_with_boundary()
for k in range(300):
    x = r.get_poses()
    dxi = np.zeros((2, N))
    for i in range(N):
        for j in topological_neighbors(L, i):
            dxi[:, i] += x[:2, j] - x[:2, i]
        if len(delta_disk_neighbors(x, i, 0.3)) > 0:  # crowded: half speed
            dxi[:, i] *= 0.5
    r.set_velocities(np.arange(N), certificate(si_to_uni(dxi, x), x))
    r.step()
r.debug()
"""


def test_a_script_on_a_graph_laplacian_runs_with_rps_2_1s_verdict_and_exactly_under_certificates_rps(tmp_path):
    script = tmp_path / "graph_consensus.py"
    script.write_text(GRAPH_SCRIPT)
    theirs, reference = run_rps2(script, tmp_path)
    default, _ = run_dropin(script, tmp_path)
    exact, mine = run_dropin(script, tmp_path, certificates="rps")
    assert reference["errors"].get("exceeded_actuator_limits", 0) > 0  # the verdict is not the trivial one
    assert report_lines(default.stdout)[0] == report_lines(theirs.stdout)[0]  # the verdict line, word for word
    assert (mine["drive_iterations"], mine["iterations"]) == (reference["drive_iterations"], reference["iterations"])
    assert mine["errors"] == reference["errors"]
    np.testing.assert_allclose(np.array(mine["poses"]), np.array(reference["poses"]), rtol=0, atol=EXACT_DISTANCE)
    assert report_lines(exact.stdout) == report_lines(theirs.stdout)  # and under rps: the whole report


def test_the_default_mode_gives_rps_2_1s_verdict_line_on_an_example(tmp_path):
    """go_to_point_si: OSQP's exact optima take the robots elsewhere (docs/robotarium.md), the verdict is the same."""
    (theirs, reference), (ours, mine) = run_rps2(EXAMPLES / "go_to_goal" / "go_to_point_si.py", tmp_path), \
        run_dropin(EXAMPLES / "go_to_goal" / "go_to_point_si.py", tmp_path)
    assert report_lines(theirs.stdout)[0] == "No hard errors detected, your script will run on the Robotarium!"
    assert report_lines(ours.stdout)[0] == report_lines(theirs.stdout)[0]


def test_certificates_rps_without_cvxopt_is_one_line_naming_the_fix(tmp_path):
    """cvxopt made unimportable (None in sys.modules: Python's own 'no such module') before the CLI runs."""
    script = tmp_path / "probe.py"
    script.write_text("import rps.robotarium\n")
    done = subprocess.run([sys.executable, "-c", "import sys; sys.modules['cvxopt'] = None; "
                           "from qrts_swarm.cli.main import main; sys.argv = ['qrts-swarm', 'rps', '--certificates', "
                           f"'rps', {str(script)!r}]; main()"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1
    assert "needs cvxopt: pip install cvxopt" in done.stderr


def test_a_bad_certificates_flag_is_usage_exit_2(tmp_path):
    script = tmp_path / "probe.py"
    script.write_text("import rps.robotarium\n")
    done = subprocess.run([sys.executable, "-m", "qrts_swarm", "rps", "--certificates", "cvx", str(script)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1 and "--certificates" in done.stderr
