"""The rps 2.1 drop-in (qrts_swarm.robotarium) and `qrts-swarm rps`, against the real rps 2.1 (its own venv,
tests/rps_envs.py) and its real cvxopt: same numbers from the controllers and transformations, the same
QP optimum from the certificates, the same end state and report from an unmodified example script.
tests/test_rps_dropin.py: every rps 2.1 module, the graph utilities and --certificates rps."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from qrts_swarm.ops.bench.rps_scripts import EXACT_DISTANCE, report_lines
from rps_envs import EXAMPLES, run_dropin, run_rps2
from rps_envs import under_rps2 as _under_rps2


def _cases(seed: int, count: int, n: int, spacing: float = 0.3):
    rng = np.random.default_rng(seed)
    cases = []
    for _ in range(count):  # robots `spacing` apart on a jittered grid, so pair rows are active
        grid = np.vstack((np.arange(n) % 4, np.arange(n) // 4)) * spacing - 0.5
        poses = np.vstack((grid + rng.normal(0, 0.03, (2, n)), rng.uniform(-np.pi, np.pi, n)))
        cases.append((rng.uniform(-0.15, 0.15, (2, n)), poses))
    return cases


def test_transformations_and_controllers_give_rps_2_1_numbers():
    from qrts_swarm.robotarium.utilities import controllers, transformations

    rng = np.random.default_rng(3)
    x = np.vstack((rng.uniform(-1.4, 1.4, (2, 7)), rng.uniform(-np.pi, np.pi, 7)))
    goal = np.vstack((rng.uniform(-1.4, 1.4, (2, 7)), rng.uniform(-np.pi, np.pi, 7)))
    goal[:, :2] = x[:, :2] + 0.005  # two robots at their goals: the hybrid's rotate and converged branches
    dxi = rng.uniform(-0.2, 0.2, (2, 7))
    theirs = _under_rps2("""
        from rps.utilities.transformations import *
        from rps.utilities.controllers import *
        x, goal, dxi = (np.array(data[k]) for k in ("x", "goal", "dxi"))
        hybrid = create_pose_controller_hybrid()
        out = {"si_to_uni": create_si_to_uni_dynamics(linear_velocity_gain=0.7)(dxi, x),
               "backwards": create_si_to_uni_dynamics_with_backwards_motion()(dxi, x),
               "mapping": create_si_to_uni_mapping()[0](dxi * 3, x), "points": create_si_to_uni_mapping()[1](x),
               "uni_to_si": create_uni_to_si_mapping()[0](dxi, x), "back": create_uni_to_si_mapping()[1](x, x[:2]),
               "si_position": create_si_position_controller()(x[:2], goal[:2] * 3),
               "uni_position": create_uni_position_controller()(x, goal[:2]),
               "clf": create_pose_controller_clf()(x, goal),
               "hybrid": [hybrid(x, goal), hybrid(goal + 0.001, goal)],
               "parking": create_pose_parking_controller_hybrid()(x, goal)}
        print(json.dumps({k: np.asarray(v).tolist() for k, v in out.items()}))
    """, {"x": x.tolist(), "goal": goal.tolist(), "dxi": dxi.tolist()})
    hybrid = controllers.create_pose_controller_hybrid()
    ours = {"si_to_uni": transformations.create_si_to_uni_dynamics(linear_velocity_gain=0.7)(dxi, x),
            "backwards": transformations.create_si_to_uni_dynamics_with_backwards_motion()(dxi, x),
            "mapping": transformations.create_si_to_uni_mapping()[0](dxi * 3, x),
            "points": transformations.create_si_to_uni_mapping()[1](x),
            "uni_to_si": transformations.create_uni_to_si_mapping()[0](dxi, x),
            "back": transformations.create_uni_to_si_mapping()[1](x, x[:2]),
            "si_position": controllers.create_si_position_controller()(x[:2], goal[:2] * 3),
            "uni_position": controllers.create_uni_position_controller()(x, goal[:2]),
            "clf": controllers.create_pose_controller_clf()(x, goal),
            "hybrid": [hybrid(x, goal), hybrid(goal + 0.001, goal)],
            "parking": controllers.create_pose_parking_controller_hybrid()(x, goal)}
    for name, value in ours.items():
        np.testing.assert_allclose(np.asarray(value), np.asarray(theirs[name]), rtol=0, atol=1e-12, err_msg=name)


@pytest.mark.parametrize("factory, radius, gain, projection", [
    ("create_si_barrier_certificate_with_boundary", 0.15, 100.0, None),
    ("create_si_barrier_certificate", 0.15, 100.0, None),
    ("create_uni_barrier_certificate_with_boundary", 0.12 + 2 * 0.03, 150.0, 0.03),
    ("create_uni_barrier_certificate", 0.15 + 2 * 0.05, 100.0, 0.05)])
def test_certificates_reach_rps_2_1s_optimum(factory, radius, gain, projection):
    """The same QP: every pair row holds on our answer and its objective is cvxopt's or better (cvxopt
    stops at reltol 1e-2); unicycle answers are compared at the projected point, where the QP is."""
    from qrts_swarm.robotarium.utilities import barrier_certificates
    from qrts_swarm.robotarium.utilities.transformations import create_uni_to_si_mapping, create_si_to_uni_mapping

    cases = _cases(5, 30, 8, spacing=radius + 0.08)
    theirs = _under_rps2(f"""
        from rps.utilities.barrier_certificates import {factory}
        f = {factory}()
        print(json.dumps([f(np.array(u), np.array(x)).tolist() for u, x in data]))
    """, [(u.tolist(), x.tolist()) for u, x in cases])
    ours = getattr(barrier_certificates, factory)()
    active = 0
    for (u_hat, x), rps_u in zip(cases, theirs):
        mine, rps_u, points = ours(u_hat, x), np.array(rps_u), x[:2]
        if projection is not None:  # to the projected point's velocity, the QP's variable
            to_si = create_uni_to_si_mapping(projection)[0]
            u_hat, mine, rps_u = to_si(u_hat, x), to_si(mine, x), to_si(rps_u, x)
            points = create_si_to_uni_mapping(projection)[1](x)
        first, second = np.triu_indices(x.shape[1], 1)
        e = points[:, first] - points[:, second]
        bound = gain * (np.sum(e * e, axis=0) - radius ** 2) ** 3
        if np.any(bound < 0):
            continue  # two points closer than the radius: no feasible point, neither answer holds every row
        assert np.all(np.sum(-2 * e * mine[:, first] + 2 * e * mine[:, second], axis=0) <= bound + 1e-7)
        objective, rps_objective = np.sum((mine - u_hat) ** 2), np.sum((rps_u - u_hat) ** 2)
        assert objective <= rps_objective * (1 + 1e-2) + 1e-9
        active += objective > 1e-6
    assert active >= 6  # the cases exercised the pair rows, not only the feasible shortcut


@pytest.mark.parametrize("script, args", [("sensors/sensor_readings.py", ()),
                                          # its three per-step figures are drawn headless only at savefig
                                          ("state_estimation/extended_kalman_filter/ekf_experiment.py",
                                           ("--cycles", "1"))])
def test_an_unmodified_example_reaches_rps_2_1s_end_state_and_report(script, args, tmp_path):
    """One robot, so no certificate QP: by default too, the same steps as rps 2.1 to the end (docs/robotarium.md)."""
    (ours, mine), (theirs, reference) = run_dropin(EXAMPLES / script, tmp_path, args=args), \
        run_rps2(EXAMPLES / script, tmp_path, args=args)
    assert mine["iterations"] == reference["iterations"]  # same drive from the chargers, same waypoints
    assert mine["errors"] == reference["errors"]
    np.testing.assert_allclose(np.array(mine["poses"])[:2], np.array(reference["poses"])[:2], atol=0.05)
    assert report_lines(theirs.stdout) and report_lines(ours.stdout) == report_lines(theirs.stdout)  # word for word


@pytest.mark.parametrize("script", ["go_to_goal/go_to_point_si.py", "sensors/distance_sensor_avoidance.py"])
def test_with_certificates_rps_the_drop_in_retraces_rps_2_1(script, tmp_path):
    """--certificates rps computes what rps 2.1 computes: its steps, its errors, its end state to EXACT_DISTANCE.
    go_to_point_si's charger drive meets deadlock waypoints (rps 2.1 hands isin a boolean mask, so robots 0 and
    1 never get one); distance_sensor_avoidance steers on the noisy range sensors with the script's own QP."""
    (_, reference), (ours, mine) = run_rps2(EXAMPLES / script, tmp_path), \
        run_dropin(EXAMPLES / script, tmp_path, certificates="rps")
    assert (mine["drive_iterations"], mine["iterations"]) == (reference["drive_iterations"], reference["iterations"])
    assert mine["errors"] == reference["errors"]
    np.testing.assert_allclose(np.array(mine["poses"]), np.array(reference["poses"]), rtol=0, atol=EXACT_DISTANCE)


def test_rps_imports_resolve_to_the_drop_in_although_the_pypi_rps_is_installed(tmp_path):
    script = tmp_path / "probe.py"
    script.write_text("import rps.robotarium as robotarium\nfrom rps.utilities.barrier_certificates import *\n"
                      "print(robotarium.Robotarium.__module__, create_uni_barrier_certificate_with_boundary.__module__)\n")
    done = subprocess.run([sys.executable, "-m", "qrts_swarm", "rps", "--no-figure", str(script)], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["qrts_swarm.robotarium.robotarium", "qrts_swarm.robotarium.utilities.barrier_certificates"]


@pytest.mark.parametrize("body, code, says", [
    ("import rps.utilities.planner\n", 2, "rps.utilities.planner is not a module of rps 2.1, so the qrts-swarm drop-in"),
    ("raise RuntimeError('boom')\n", 1, "raised RuntimeError: boom"),
])
def test_bad_scripts_end_in_one_line(tmp_path, body, code, says):
    script = tmp_path / "bad.py"
    script.write_text(body)
    done = subprocess.run([sys.executable, "-m", "qrts_swarm", "rps", str(script)], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == code and says in done.stderr.strip().splitlines()[-1]
    assert code == 1 or "Traceback" not in done.stderr  # a usage error has no traceback; a script's own has its


def test_a_missing_script_is_usage_exit_2(tmp_path):
    done = subprocess.run([sys.executable, "-m", "qrts_swarm", "rps", str(tmp_path / "none.py")], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1 and "does not exist" in done.stderr
