"""Our OSQP barrier certificates against rps's cvxopt ones (rps.utilities.barrier_certificates).

An exact optimum differs from cvxopt's (reltol 1e-2) answer by ~1e-2, so each test checks what
defines the answer: every constraint row holds (normalised violation <= 1e-6), the KKT conditions
hold (the gradient is a non-negative combination of the active rows), and our objective is no
larger than rps's wherever rps's answer is feasible (cvxopt's feastol 1e-2 sometimes is not).
The rows are rebuilt here with rps's own loops, independently of ours.
"""

import numpy as np
import pytest
from rps.utilities import barrier_certificates as rps
from rps.utilities.transformations import create_si_to_uni_mapping, create_uni_to_si_dynamics
from scipy.optimize import linprog, minimize, nnls

from qrts_swarm.core import certificates as ours
from qrts_swarm.core.config import RobotConfig
from qrts_swarm.core.dynamics import clip_wheel_speeds, count_violations, unicycle_step

ARENA = np.array([-1.6, 1.6, -1.0, 1.0])
FAR = np.array([-100.0, 100.0, -100.0, 100.0])  # a boundary whose rows never bind
R_W, BASE, L = 0.016, 0.105, 0.05
D = np.array([[R_W / 2, R_W / 2], [-R_W / BASE, R_W / BASE]])  # wheels -> (v, w)
COST_BLOCK = (np.diag([1.0, L]) @ D).T @ (np.diag([1.0, L]) @ D)  # (v - v_hat)^2 + l^2 (w - w_hat)^2 in wheels
TOL = 1e-6  # normalised constraint violation (units of the decision variable)


def clustered_positions(rng, n, spacing=0.24, jitter=0.04):
    """n positions on a jittered grid around the origin, `spacing` m apart: neighbours interact."""
    cols = int(np.ceil(np.sqrt(n * 1.6)))
    rows = int(np.ceil(n / cols))
    gx, gy = np.meshgrid(spacing * (np.arange(cols) - (cols - 1) / 2), spacing * (np.arange(rows) - (rows - 1) / 2))
    return np.vstack((gx.ravel(), gy.ravel()))[:, :n] + rng.uniform(-jitter, jitter, (2, n))


def boundary_loop(points, maps, gain, radius, bp):
    rows, bounds = [], []
    n = points.shape[1]
    for k in range(n):
        for direction, gap in (([0, 1], bp[3] - radius / 2 - points[1, k]), ([0, -1], -bp[2] - radius / 2 + points[1, k]),
                               ([1, 0], bp[1] - radius / 2 - points[0, k]), ([-1, 0], -bp[0] - radius / 2 + points[0, k])):
            row = np.zeros(2 * n)
            row[2 * k:2 * k + 2] = np.array(direction, dtype=float) @ maps[k]
            rows.append(row)
            bounds.append(0.4 * gain * gap**3)
    return rows, bounds


def si_rows(x, gain=100, radius=0.17, boundary=None):
    """rps's single-integrator rows A u <= b, u = [u_1x, u_1y, u_2x, ...]."""
    n = x.shape[1]
    rows, bounds = [], []
    for i in range(n - 1):
        for j in range(i + 1, n):
            e = x[:, i] - x[:, j]
            row = np.zeros(2 * n)
            row[2 * i:2 * i + 2], row[2 * j:2 * j + 2] = -2 * e, 2 * e
            rows.append(row)
            bounds.append(gain * (e @ e - radius**2) ** 3)
    if boundary is not None:
        r, b = boundary_loop(x, [np.eye(2)] * n, gain, radius, boundary)
        rows, bounds = rows + r, bounds + b
    return np.array(rows).reshape(-1, 2 * n), np.array(bounds)


def robust_rows(poses, gain=150, radius=0.17, d=5.0, boundary=None):
    """rps's robust wheel-space rows A phi <= b (pair rows with the disturbance-box minimum)."""
    n = poses.shape[1]
    c, s = np.cos(poses[2]), np.sin(poses[2])
    p = poses[:2] + L * np.vstack((c, s))
    maps = [np.array([[c[k], -L * s[k]], [s[k], L * c[k]]]) @ D for k in range(n)]
    corners = np.array([[-d, -d, d, d], [-d, d, d, -d]])
    rows, bounds = [], []
    for i in range(n - 1):
        for j in range(i + 1, n):
            e = p[:, i] - p[:, j]
            hi, hj = 2 * e @ maps[i], -2 * e @ maps[j]
            row = np.zeros(2 * n)
            row[2 * i:2 * i + 2], row[2 * j:2 * j + 2] = hi, hj
            rows.append(-row)
            bounds.append(gain * (e @ e - radius**2) ** 3 + np.min(hi @ corners) + np.min(hj @ corners))
    if boundary is not None:
        r, b = boundary_loop(p, maps, gain, radius, boundary)
        rows, bounds = rows + r, bounds + b
    rows += list(np.eye(2 * n)) + list(-np.eye(2 * n))  # |phi| <= 12.5, as rps adds them
    bounds += [12.5] * (4 * n)
    return np.array(rows).reshape(-1, 2 * n), np.array(bounds)


def assert_kkt_optimal(A, b, cost_block, u, u_hat):
    """u (2, N) minimises sum_k (u_k - u_hat_k)^T W (u_k - u_hat_k) over A u <= b: feasible, and
    -gradient = A_active^T lambda with lambda >= 0 (non-negative least squares, residual ~ 0)."""
    u_flat, hat_flat = u.T.ravel(), u_hat.T.ravel()
    norms = np.linalg.norm(A, axis=1)
    assert np.max((A @ u_flat - b) / norms) <= TOL
    gradient = np.kron(np.eye(u.shape[1]), 2 * cost_block) @ (u_flat - hat_flat)
    active = (A @ u_flat - b) / norms >= -TOL
    if not np.any(active):
        assert np.linalg.norm(gradient) <= 1e-9
        return
    _, residual = nnls((A[active] / norms[active, None]).T, -gradient)
    assert residual <= 1e-6 * max(np.linalg.norm(gradient), 1e-3)


def rps_is_feasible(A, b, u):
    return worst_violation(A, b, u) <= TOL


def worst_violation(A, b, u):
    """max over rows of (a.u - b)/|a|, u (2, N)."""
    return np.max((A @ u.T.ravel() - b) / np.linalg.norm(A, axis=1))


def active_rows(A, b, u_hat):
    return int(np.sum(A @ u_hat.T.ravel() > b))


def wheels(dxu):
    return np.linalg.solve(D, dxu)


def unicycle_cost(dxu, dxu_hat):
    return float(np.sum((dxu[0] - dxu_hat[0]) ** 2 + L**2 * (dxu[1] - dxu_hat[1]) ** 2))


@pytest.mark.parametrize("boundary", [None, ARENA])
@pytest.mark.parametrize("n", [2, 4, 8, 20])
def test_single_integrator_certificate_is_feasible_and_no_worse_than_rps(n, boundary):
    rng = np.random.default_rng(n)
    ours_factory = (ours.create_single_integrator_barrier_certificate if boundary is None
                    else ours.create_single_integrator_barrier_certificate_with_boundary)
    rps_factory = (rps.create_single_integrator_barrier_certificate if boundary is None
                   else rps.create_single_integrator_barrier_certificate_with_boundary)
    certificate = ours_factory()
    for scene in range(4):
        x = clustered_positions(rng, n, spacing=0.2 + 0.05 * scene)
        dxi = rng.normal(0.0, 0.15, (2, n))
        dxi_given = dxi.copy()
        u = certificate(dxi, x)
        u_rps = rps_factory()(dxi.copy(), x)
        assert np.array_equal(dxi, dxi_given)  # unlike rps, the input is not clipped in place
        u_hat = ours.limit_magnitude(dxi, 0.2)
        A, b = si_rows(x, boundary=boundary)
        assert active_rows(A, b, u_hat) > 0 or n == 2
        assert u.shape == (2, n)
        assert_kkt_optimal(A, b, np.eye(2), u, u_hat)
        if rps_is_feasible(A, b, u_rps):
            assert np.sum((u - u_hat) ** 2) <= np.sum((u_rps - u_hat) ** 2) + 1e-9
    assert certificate.stats.calls == 4 and certificate.stats.failed == 0


@pytest.mark.parametrize("with_boundary", [False, True])
def test_unicycle_certificate_is_feasible_and_no_worse_than_rps(with_boundary):
    rng = np.random.default_rng(7)
    n = 12
    ours_cert = (ours.create_unicycle_barrier_certificate_with_boundary() if with_boundary
                 else ours.create_unicycle_barrier_certificate())
    rps_cert = (rps.create_unicycle_barrier_certificate_with_boundary() if with_boundary
                else rps.create_unicycle_barrier_certificate())
    _, uni_to_si_states = create_si_to_uni_mapping(projection_distance=L)
    uni_to_si_dyn = create_uni_to_si_dynamics(projection_distance=L)
    solved = 0
    for scene in range(6):
        poses = np.vstack((clustered_positions(rng, n, spacing=0.26), rng.uniform(-np.pi, np.pi, n)))
        dxu_hat = np.vstack((rng.uniform(-0.1, 0.1, n), rng.uniform(-0.5, 0.5, n)))
        dxu = ours_cert(dxu_hat, poses)
        dxu_rps = rps_cert(dxu_hat.copy(), poses)
        # the SI problem at the projected points, radius 0.12 + 0.05
        points = uni_to_si_states(poses)
        A, b = si_rows(points, radius=0.17, boundary=ARENA if with_boundary else None)
        u_hat = ours.limit_magnitude(uni_to_si_dyn(dxu_hat, poses), 0.2)
        assert np.all(np.abs(dxu[1]) < np.pi)  # the map back did not clip w, so the SI answer is intact
        u, u_rps = uni_to_si_dyn(dxu, poses), uni_to_si_dyn(dxu_rps, poses)
        assert_kkt_optimal(A, b, np.eye(2), u, u_hat)
        if rps_is_feasible(A, b, u_rps):
            assert np.sum((u - u_hat) ** 2) <= np.sum((u_rps - u_hat) ** 2) + 1e-9
        solved += active_rows(A, b, u_hat) > 0
    assert solved >= 4 and ours_cert.stats.solved == solved


@pytest.mark.parametrize("n", [2, 4, 8, 20])
def test_robust_certificate_is_feasible_and_no_worse_than_rps(n):
    rng = np.random.default_rng(100 + n)
    certificate = ours.create_unicycle_differential_drive_barrier_certificate_with_boundary()
    active_scenes = 0
    for scene in range(4):
        poses = np.vstack((clustered_positions(rng, n, spacing=0.33, jitter=0.03), rng.uniform(-np.pi, np.pi, n)))
        dxu_hat = np.vstack((rng.uniform(0.05, 0.2, n), rng.uniform(-1.0, 1.0, n)))
        dxu = certificate(dxu_hat, poses)
        dxu_rps = rps.create_unicycle_differential_drive_barrier_certificate_with_boundary(
            max_num_robots=max(30, n))(dxu_hat.copy(), poses)
        A, b = robust_rows(poses, boundary=ARENA)
        active_scenes += active_rows(A, b, wheels(dxu_hat)) > 0
        assert_kkt_optimal(A, b, COST_BLOCK, wheels(dxu), wheels(dxu_hat))
        if rps_is_feasible(A, b, wheels(dxu_rps)):
            assert unicycle_cost(dxu, dxu_hat) <= unicycle_cost(dxu_rps, dxu_hat) + 1e-9
    assert active_scenes >= 2
    assert certificate.stats.solved == active_scenes and certificate.stats.skipped_feasible == 4 - active_scenes


def test_robust_certificate_without_boundary_equals_a_never_binding_boundary():
    # rps's own no-boundary version calls an undefined solver; compare with rps's boundary one far away
    rng = np.random.default_rng(3)
    n = 10
    poses = np.vstack((clustered_positions(rng, n, spacing=0.33, jitter=0.03), rng.uniform(-np.pi, np.pi, n)))
    dxu_hat = np.vstack((np.full(n, 0.15), rng.uniform(-1.0, 1.0, n)))
    dxu = ours.create_unicycle_differential_drive_barrier_certificate()(dxu_hat, poses)
    dxu_rps = rps.create_unicycle_differential_drive_barrier_certificate_with_boundary(boundary_points=FAR)(
        dxu_hat.copy(), poses)
    A, b = robust_rows(poses)
    assert active_rows(A, b, wheels(dxu_hat)) > 0
    assert_kkt_optimal(A, b, COST_BLOCK, wheels(dxu), wheels(dxu_hat))
    if rps_is_feasible(A, b, wheels(dxu_rps)):
        assert unicycle_cost(dxu, dxu_hat) <= unicycle_cost(dxu_rps, dxu_hat) + 1e-9


def test_robust_certificate_obstacle_rows_hold():
    poses = np.array([[0.0, 0.6], [0.0, 0.0], [0.0, np.pi]])
    obstacles = np.array([[0.2, 0.4], [0.02, -0.02]])  # points right ahead of both robots
    dxu = ours.create_unicycle_differential_drive_barrier_certificate_with_boundary()(
        np.array([[0.2, 0.2], [0.0, 0.0]]), poses, obstacles)
    phi = wheels(dxu)
    c, s = np.cos(poses[2]), np.sin(poses[2])
    p = poses[:2] + L * np.vstack((c, s))
    for k in range(2):
        g = np.array([[c[k], -L * s[k]], [s[k], L * c[k]]]) @ D
        for o in range(2):
            e = p[:, k] - obstacles[:, o]
            h_dot = 2 * e @ g
            bound = -150 * (e @ e - 0.17**2) ** 3 + 5 * np.abs(h_dot).sum()  # robust: h_dot phi >= bound
            assert h_dot @ phi[:, k] >= bound - TOL * np.linalg.norm(h_dot)
    assert np.all(dxu[0] < 0.2)  # both had to give way


def test_boundary_certificates_keep_robots_in_the_arena():
    robot = RobotConfig()
    dt = robot.time_step
    # single integrators pushed at the walls for 10 s
    x = np.array([[1.35, -1.35, 0.0, 1.3], [0.0, 0.5, 0.75, -0.7]])
    push = np.array([[0.2, -0.2, 0.0, 0.14], [0.0, 0.0, 0.2, -0.14]])
    si_cert = ours.create_single_integrator_barrier_certificate_with_boundary()
    for _ in range(300):
        x = x + dt * si_cert(push, x)
    margin = 0.17 / 2
    assert np.all(np.abs(x[0]) <= 1.6 - margin + 1e-6) and np.all(np.abs(x[1]) <= 1.0 - margin + 1e-6)
    # unicycles driving full speed at the walls, stepped like the Robotarium
    poses = np.array([[1.3, -1.3, 0.0, 1.2], [0.0, 0.5, 0.7, -0.6], [0.0, np.pi, np.pi / 2, -np.pi / 4]])
    cert = ours.create_unicycle_differential_drive_barrier_certificate_with_boundary()
    boundary_violations = 0
    for _ in range(300):
        dxu = cert(np.array([[0.2] * 4, [0.0] * 4]), poses)
        velocities, actuator = clip_wheel_speeds(dxu, robot)
        boundary_violations += count_violations(poses, robot, actuator).boundary
        poses = unicycle_step(poses, velocities, robot)
    points = poses[:2] + L * np.vstack((np.cos(poses[2]), np.sin(poses[2])))
    assert boundary_violations == 0
    assert np.all(np.abs(points[0]) <= 1.6 - margin + 1e-6) and np.all(np.abs(points[1]) <= 1.0 - margin + 1e-6)
    assert cert.stats.solved > 0


def test_feasible_nominal_input_is_returned_exactly_without_a_solve():
    rng = np.random.default_rng(11)
    x = np.array([[-1.0, 0.0, 1.0], [0.0, 0.5, -0.5]])
    dxi = rng.uniform(-0.1, 0.1, (2, 3))  # norms < 0.2: not clipped
    si_cert = ours.create_single_integrator_barrier_certificate_with_boundary()
    assert np.array_equal(si_cert(dxi, x), dxi)
    assert si_cert.stats.skipped_feasible == 1 and si_cert.stats.solved == 0
    poses = np.vstack((x, rng.uniform(-np.pi, np.pi, 3)))
    dxu = np.vstack((rng.uniform(0, 0.15, 3), rng.uniform(-1, 1, 3)))
    robust = ours.create_unicycle_differential_drive_barrier_certificate_with_boundary()
    assert np.array_equal(robust(dxu, poses), dxu)
    assert robust.stats.skipped_feasible == 1 and robust.stats.solved == 0


def squeezed_row(n=5, spacing=0.29):
    """n robots on a line, `spacing` m apart, all facing +y: interior ones cannot satisfy both
    neighbours' robust rows with |phi| <= 12.5 (docs/design.md, "Barrier certificates")."""
    return np.vstack((spacing * (np.arange(n) - (n - 1) / 2), np.zeros(n), np.full(n, np.pi / 2)))


def test_infeasible_robust_case_uses_the_slack_and_keeps_moving():
    poses = squeezed_row()
    n = poses.shape[1]
    A, b = robust_rows(poses, boundary=ARENA)
    lp = linprog(np.zeros(2 * n), A_ub=A, b_ub=b, bounds=(None, None), method="highs")
    assert lp.status == 2  # independently: the hard QP has no feasible point
    dxu_hat = np.vstack((np.full(n, 0.1), np.zeros(n)))
    cert = ours.create_unicycle_differential_drive_barrier_certificate_with_boundary()
    dxu = cert(dxu_hat, poses)
    assert cert.stats.slack_used == 1 and cert.stats.failed == 0
    assert np.any(np.abs(dxu) > 1e-3)  # not the zero-velocity fallback
    phi = wheels(dxu)
    assert np.all(np.abs(phi) <= 12.5)
    n_pairs = n * (n - 1) // 2
    assert worst_violation(A[n_pairs:], b[n_pairs:], phi) <= TOL  # boundary and box rows stay hard
    # the end robots turn away from the row, as rps's near-feasible answer does
    dxu_rps = rps.create_unicycle_differential_drive_barrier_certificate_with_boundary()(dxu_hat.copy(), poses)
    assert np.sign(dxu[1, 0]) == np.sign(dxu_rps[1, 0]) != 0 and np.sign(dxu[1, -1]) == np.sign(dxu_rps[1, -1])
    # the slack is the least possible: compare with min sum s^2 over the hard rows (SLSQP, independent)
    norms = np.linalg.norm(A, axis=1)[:, None]
    pair_A, pair_b = A[:n_pairs] / norms[:n_pairs], b[:n_pairs] / norms[:n_pairs, 0]
    hard_A, hard_b = A[n_pairs:], b[n_pairs:]
    constraints = [dict(type="ineq", fun=lambda z: pair_b - pair_A @ z[:2 * n] + z[2 * n:]),
                   dict(type="ineq", fun=lambda z: hard_b - hard_A @ z[:2 * n]),
                   dict(type="ineq", fun=lambda z: z[2 * n:])]
    least = minimize(lambda z: z[2 * n:] @ z[2 * n:], np.zeros(2 * n + n_pairs), constraints=constraints,
                     method="SLSQP", options=dict(ftol=1e-14, maxiter=500))
    assert least.status == 0
    excess = np.sum(np.maximum(pair_A @ phi.T.ravel() - pair_b, 0) ** 2)
    assert excess <= least.fun * (1 + 1e-4) + 1e-12
    assert excess < 0.1 * np.sum(np.maximum(-pair_b, 0) ** 2)  # far better than the zero-velocity answer


def test_stats_count_every_outcome_and_bad_input_gives_zeros_without_raising():
    cert = ours.create_unicycle_differential_drive_barrier_certificate_with_boundary()
    far = np.array([[-1.0, 1.0, 0.0], [0.0, 0.0, 0.6], [0.0, np.pi, 0.0]])
    cert(np.array([[0.1, 0.1, 0.1], [0.0, 0.0, 0.0]]), far)  # skipped
    close = np.array([[-0.1, 0.1, 1.0], [0.0, 0.0, 0.6], [0.0, np.pi, 0.0]])
    cert(np.array([[0.2, 0.2, 0.1], [0.0, 0.0, 0.0]]), close)  # solved: head-on
    cert(np.vstack((np.full(5, 0.1), np.zeros(5))), squeezed_row())  # slack
    bad = np.array([[0.1, np.nan, 0.1], [0.0, 0.0, 0.0]])
    assert np.array_equal(cert(bad, close), np.zeros((2, 3)))  # failed, zeros
    assert cert.stats.to_dict() == dict(calls=4, solved=1, skipped_feasible=1, slack_used=1, failed=1)


def test_changing_robot_count_reuses_one_solver_per_count():
    rng = np.random.default_rng(21)
    cert = ours.create_unicycle_differential_drive_barrier_certificate_with_boundary()
    scenes = []
    for n in (4, 6, 4, 6):
        poses = np.vstack((clustered_positions(rng, n, spacing=0.33, jitter=0.03), rng.uniform(-np.pi, np.pi, n)))
        scenes.append((np.vstack((np.full(n, 0.15), rng.uniform(-1, 1, n))), poses))
    answers = [cert(dxu, poses) for dxu, poses in scenes]
    for (dxu, poses), answer in zip(scenes, answers):
        fresh = ours.create_unicycle_differential_drive_barrier_certificate_with_boundary()(dxu, poses)
        np.testing.assert_allclose(answer, fresh, atol=1e-6)
    assert cert.stats.solved + cert.stats.skipped_feasible == 4


def test_unpolished_answers_are_finished_to_the_tight_tolerance(monkeypatch):
    # with polishing off every solve takes the fallback: ADMM continued to TIGHT_TOLERANCE
    # (stopping at the loose 1e-5 instead leaves violations ~1e-5 in some of these scenes)
    monkeypatch.setitem(ours.OSQP_SETTINGS, "polishing", False)
    rng = np.random.default_rng(9)
    n = 12
    certificate = ours.create_unicycle_differential_drive_barrier_certificate_with_boundary()
    for scene in range(6):
        poses = np.vstack((clustered_positions(rng, n, spacing=0.33, jitter=0.03), rng.uniform(-np.pi, np.pi, n)))
        dxu_hat = np.vstack((rng.uniform(0.05, 0.2, n), rng.uniform(-1.0, 1.0, n)))
        dxu = certificate(dxu_hat, poses)
        A, b = robust_rows(poses, boundary=ARENA)
        assert active_rows(A, b, wheels(dxu_hat)) > 0
        assert worst_violation(A, b, wheels(dxu)) <= TOL


def test_osqp_prints_nothing_when_polishing_finds_no_active_row(capsys):
    import scipy.sparse as sp
    # the optimum (1, 1) lies 1e-12 inside the row's bound: OSQP's polish finds no active row and says so
    solver = ours._Solver(sp.csc_matrix(np.eye(2)), np.array([-1.0, -1.0]), sp.csc_matrix(np.array([[1.0, 0.0]])),
                          np.array([-np.inf]), np.array([1.0 - 1e-12]))
    solution = solver.run()
    assert np.allclose(solution, [1.0, 1.0], atol=1e-6)
    assert capsys.readouterr().out == ""
