"""The Robotarium's barrier certificates (rps names, arguments, defaults and shapes), solved with OSQP.

Each factory returns a callable with rps's call signature; switching an rps script means only
switching its imports (see qrts_swarm.robotarium):

    si_barrier_cert = create_single_integrator_barrier_certificate_with_boundary()
    dxi = si_barrier_cert(dxi, x[:2])                       # (2, N) m/s, (2, N) m -> (2, N) m/s
    uni_barrier_cert = create_unicycle_differential_drive_barrier_certificate_with_boundary()
    dxu = uni_barrier_cert(dxu, x)                          # (2, N) [v; w], (3, N) poses -> (2, N)

Every certificate is the quadratic program (docs/design.md, "Barrier certificates")

    min  sum_k (u_k - u_hat_k)^T W (u_k - u_hat_k)       u_k: robot k's 2 decision variables
    s.t. one collision row per pair i < j (and per robot-obstacle point): a . u <= b,
         b = gain * h^3 with h = |e|^2 - R^2, e = p_i - p_j (the robust certificate subtracts the
         worst case of the wheel disturbance box); four boundary rows per robot (with_boundary);
         |u| <= wheel limit (robust certificate only).

How it is solved (and why it is fast):
- every row, its bound, the check of u_hat against all of them and the QP's linear term are built by
  one compiled loop over robots and pairs (`_assemble_rows`, numba), in rps's row order: from
  numpy arrays, the many small calls cost more than the tick's OSQP update and solve;
- the sparsity pattern is fixed per robot count (every pair always present), so one OSQP solver
  per robot count is set up once and afterwards only updated (Ax, q, l, u) and warm-started;
- if u_hat already satisfies every row it IS the optimum (the objective is zero there), so it is
  returned unchanged without a solve: the common case when robots are apart;
- collision rows are divided by their norm (same feasible set), so the solver tolerance and the
  slack are in units of the decision variable (m/s, or rad/s of a wheel);
- when the QP is infeasible (the robust certificate with disturbance 5 can be: a row of robots
  ~0.29 m apart, docs/design.md), it is solved again with a slack s >= 0 on every collision row and a
  heavy penalty on s^2 (always feasible); only if that fails too are zero velocities returned.
Nothing raises during a run; each callable counts outcomes in `.stats` (a CertificateStats).

Answers are exact optima (polished; constraint violation ~1e-8 m/s); rps's cvxopt stops at reltol 1e-2, so the vectors
differ from rps by ~1e-2 while our objective is never worse and every row holds.
Differences from rps: inputs are not modified (rps clips dxi in place); the unicycle
certificates pass magnitude_limit on to the single-integrator one (rps drops it, same default);
the robust certificate has no robot-count cap (max_num_robots and max_num_obstacle_points are
accepted for rps compatibility and ignored) and computes obstacle rows from each obstacle's own
distance (rps reuses a stale variable there).
"""

from __future__ import annotations

import functools
import io
import math
import sys
from dataclasses import asdict, dataclass

import numba
import numpy as np
import osqp
import scipy.sparse as sp

from qrts_swarm.core.controllers import create_si_to_uni_mapping, create_uni_to_si_dynamics, limit_magnitude

ARENA = np.array([-1.6, 1.6, -1.0, 1.0])  # x_min, x_max, y_min, y_max (m), rps's boundary_points

# ADMM to 1e-5, then polishing (an exact solve on the detected active set): the same optimum as
# eps 1e-9 (violation <= ~1e-8 on normalised rows) without the ADMM iterations a tighter eps costs.
OSQP_SETTINGS = dict(eps_abs=1e-5, eps_rel=1e-5, polishing=True, warm_starting=True, verbose=False,
                     max_iter=20000)
# If polishing fails, the ADMM iterations continue (warm) to this tolerance instead.
TIGHT_TOLERANCE = dict(eps_abs=1e-8, eps_rel=1e-8)
_POLISH_SUCCEEDED = 1
# Cost of one unit of slack squared, relative to the cost of changing a command by one unit squared.
SLACK_WEIGHT = 1e4

_SOLVED = osqp.SolverStatus.OSQP_SOLVED


class _Discard(io.TextIOBase):
    def write(self, text: str) -> int:
        return len(text)


_DISCARD = _Discard()


@dataclass
class CertificateStats:
    """Outcome counts of one certificate callable (calls = skipped_feasible + solved + slack_used + failed)."""

    calls: int = 0
    solved: int = 0  # QP solved to optimality
    skipped_feasible: int = 0  # the nominal input already satisfied every row: returned unchanged
    slack_used: int = 0  # the QP was infeasible (or unsolved); the slack QP answered
    failed: int = 0  # both failed: zero velocities returned

    def to_dict(self) -> dict[str, int]:
        return asdict(self)


# ---------------------------------------------------------------------------------------------
# Constraint rows (shared by every certificate)

def _shrunk_sides(boundary_points, safety_radius: float) -> np.ndarray:
    """(4,) [y_max - R/2, -y_min - R/2, x_max - R/2, -x_min - R/2] of boundary_points [x_min, x_max, y_min, y_max]."""
    x_min, x_max, y_min, y_max = np.asarray(boundary_points, dtype=float)
    margin = safety_radius / 2
    return np.array([y_max - margin, -y_min - margin, x_max - margin, -x_min - margin])


NO_SIDES = np.empty(0)  # no boundary rows
NO_OBSTACLES = np.empty((2, 0))

# _assemble_rows' verdict on u_hat
FEASIBLE, NEEDS_SOLVE, NOT_FINITE = 0, 1, 2


@numba.njit(cache=True, nogil=True)
def _distance_gradient(ex, ey, input_maps, k):
    """2 e^T G_k: how |e|^2 changes with robot k's decision variables, e its point's offset."""
    return (2.0 * (ex * input_maps[k, 0, 0] + ey * input_maps[k, 1, 0]),
            2.0 * (ex * input_maps[k, 0, 1] + ey * input_maps[k, 1, 1]))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _assemble_rows(points, input_maps, u, obstacles, sides, disturbance, barrier_gain, safety_radius, box_limit,
                   hessian_block, data, upper, q):
    """Every non-box row of the certificate QP for points (2, N), written into data (its nonzeros, in
    _FixedProblem's row-major order) and upper (its bounds); q = -H u; returns FEASIBLE if u (2N,)
    satisfies every row and |u| <= box_limit, NEEDS_SOLVE if not, NOT_FINITE if any number is nan or inf.

    input_maps (N, 2, 2): G_k maps robot k's 2 decision variables u_k to its point's velocity (identity
    for single integrators). With e = p_i - p_j and h = |e|^2 - R^2:
      pair rows, i < j in rps's order:  [-2 e^T G_i, 2 e^T G_j] . [u_i, u_j] <= gain h^3 - d |a|_1
      obstacle rows, robot-major:        -2 e^T G_k . u_k <= gain h^3 - d |a|_1   (e = p_k - obstacle)
      boundary rows, +y -y +x -x:        dir^T G_k . u_k <= 0.4 gain gap^3        (gap = side -+ p_k)
    d is the wheel disturbance (0 but for the robust certificate: the worst box corner); collision rows
    are then divided by their norm (same feasible set), boundary rows are kept as rps writes them.
    """
    n = points.shape[1]
    radius2 = safety_radius * safety_radius
    total = 0.0  # sum of every number read or written: nan or inf anywhere makes it so
    feasible = True
    nonzero, row = 0, 0
    for i in range(n):
        for j in range(i + 1, n):
            ex, ey = points[0, i] - points[0, j], points[1, i] - points[1, j]
            h = ex * ex + ey * ey - radius2
            g0, g1 = _distance_gradient(ex, ey, input_maps, i)
            a0, a1 = -g0, -g1
            a2, a3 = _distance_gradient(ex, ey, input_maps, j)
            bound = barrier_gain * h * h * h - disturbance * (abs(a0) + abs(a1) + abs(a2) + abs(a3))
            norm = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3)
            scale = 1.0 / norm if norm > 1e-12 else 1.0
            data[nonzero], data[nonzero + 1] = a0 * scale, a1 * scale
            data[nonzero + 2], data[nonzero + 3] = a2 * scale, a3 * scale
            upper[row] = bound * scale
            value = (data[nonzero] * u[2 * i] + data[nonzero + 1] * u[2 * i + 1]
                     + data[nonzero + 2] * u[2 * j] + data[nonzero + 3] * u[2 * j + 1])
            feasible &= value <= upper[row]
            total += value + upper[row]
            nonzero += 4
            row += 1
    for k in range(n):
        for m in range(obstacles.shape[1]):
            ex, ey = points[0, k] - obstacles[0, m], points[1, k] - obstacles[1, m]
            h = ex * ex + ey * ey - radius2
            g0, g1 = _distance_gradient(ex, ey, input_maps, k)
            a0, a1 = -g0, -g1
            bound = barrier_gain * h * h * h - disturbance * (abs(a0) + abs(a1))
            norm = math.sqrt(a0 * a0 + a1 * a1)
            scale = 1.0 / norm if norm > 1e-12 else 1.0
            data[nonzero], data[nonzero + 1] = a0 * scale, a1 * scale
            upper[row] = bound * scale
            value = data[nonzero] * u[2 * k] + data[nonzero + 1] * u[2 * k + 1]
            feasible &= value <= upper[row]
            total += value + upper[row]
            nonzero += 2
            row += 1
    if sides.size:
        for k in range(n):
            for side in range(4):  # +y, -y, +x, -x: dir^T G_k is G_k's row y or x, signed
                axis = 1 if side < 2 else 0
                sign = 1.0 if side % 2 == 0 else -1.0
                gap = sides[side] - sign * points[axis, k]
                data[nonzero], data[nonzero + 1] = sign * input_maps[k, axis, 0], sign * input_maps[k, axis, 1]
                upper[row] = 0.4 * barrier_gain * gap * gap * gap
                value = data[nonzero] * u[2 * k] + data[nonzero + 1] * u[2 * k + 1]
                feasible &= value <= upper[row]
                total += value + upper[row]
                nonzero += 2
                row += 1
    for k in range(n):
        u0, u1 = u[2 * k], u[2 * k + 1]
        feasible &= abs(u0) <= box_limit and abs(u1) <= box_limit
        q[2 * k] = -(hessian_block[0, 0] * u0 + hessian_block[0, 1] * u1)
        q[2 * k + 1] = -(hessian_block[1, 0] * u0 + hessian_block[1, 1] * u1)
        total += u0 + u1
    if not math.isfinite(total):  # our rows are < 1e7: a finite total means every number was finite
        return NOT_FINITE
    return FEASIBLE if feasible else NEEDS_SOLVE


# ---------------------------------------------------------------------------------------------
# The QP with a fixed sparsity pattern per robot count

def _csc_pattern(rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]) -> tuple[sp.csc_matrix, np.ndarray]:
    """The CSC matrix of the given nonzeros, and for each CSC slot the index of its nonzero in our
    row-major data vector (so new data is `data[order]` without rebuilding the matrix)."""
    tagged = sp.coo_matrix((np.arange(1, rows.size + 1, dtype=float), (rows, cols)), shape=shape).tocsc()
    tagged.sort_indices()
    order = tagged.data.astype(np.int64) - 1
    return tagged, order


class _Solver:
    """One OSQP solver, set up through osqp.OSQP. The per-tick update and solve call its extension
    object directly: the same C calls, in the same order, as OSQP.update / OSQP.solve, without their
    Python (an importlib lookup per update, a namespace of every info field per solve), which a small QP
    solved every tick notices."""

    def __init__(self, hessian: sp.csc_matrix, q, matrix: sp.csc_matrix, lower, upper):
        self.osqp = osqp.OSQP()
        self.osqp.setup(P=sp.triu(hessian, format="csc"), q=q, A=matrix, l=lower, u=upper, **OSQP_SETTINGS)
        self._solver = self.osqp._solver
        self._infinity = self.osqp.constant("OSQP_INFTY")

    def update(self, q: np.ndarray, upper: np.ndarray, matrix_values: np.ndarray) -> None:
        self._solver.update_data_vec(q=q, l=None, u=np.minimum(upper, self._infinity))  # as OSQP.update
        self._solver.update_data_mat(P_x=None, P_i=None, A_x=matrix_values, A_i=None)

    def run(self) -> np.ndarray | None:
        """Solve; if polishing did not succeed, the ADMM answer is only 1e-5 accurate: continue it to 1e-8.
        Returns the primal solution, or None unless solved."""
        self._quiet_solve()
        info = self._solver.info
        if info.status_val == _SOLVED and info.status_polish != _POLISH_SUCCEEDED:
            self.osqp.update_settings(**TIGHT_TOLERANCE)
            self._quiet_solve()
            self.osqp.update_settings(eps_abs=OSQP_SETTINGS["eps_abs"], eps_rel=OSQP_SETTINGS["eps_rel"])
        return np.array(self._solver.solution.x) if self._solver.info.status_val == _SOLVED else None

    def _quiet_solve(self) -> None:
        # OSQP prints "Polishing not needed - ..." through Python's sys.stdout even with verbose=False
        stdout, sys.stdout = sys.stdout, _DISCARD
        try:
            self._solver.solve()
        finally:
            sys.stdout = stdout

    def restart(self, n_vars: int, n_rows: int) -> None:
        """An infeasible run leaves diverging iterates: do not warm-start the next call from them."""
        self._solver.warm_start(np.zeros(n_vars), np.zeros(n_rows))


class _FixedProblem:
    """The certificate QP for one (robot count, obstacle count): pattern, bounds and OSQP solvers.

    Rows: collision rows (pairs, 4 nonzeros; robot-obstacle, 2), boundary rows (2 nonzeros each),
    box rows (identity). The slack problem adds one variable per collision row.
    """

    def __init__(self, n_robots: int, n_obstacles: int, boundary_rows_per_robot: int,
                 box_limit: float | None, cost_block: np.ndarray):
        robots = np.arange(n_robots)
        first, second = np.triu_indices(n_robots, 1)
        n_pairs = first.size
        obstacle_robot = np.repeat(robots, n_obstacles)
        boundary_robot = np.repeat(robots, boundary_rows_per_robot)
        self.n_collision = n_pairs + obstacle_robot.size
        n_boundary = boundary_robot.size
        self.n_box = 2 * n_robots if box_limit is not None else 0
        self.n_vars = 2 * n_robots
        self.n_rows = self.n_collision + n_boundary + self.n_box

        def own_columns(robot):  # the two decision variables of each listed robot
            return np.stack((2 * robot, 2 * robot + 1), axis=1).ravel()

        self.rows = np.concatenate((
            np.repeat(np.arange(n_pairs), 4),
            np.repeat(n_pairs + np.arange(obstacle_robot.size), 2),
            np.repeat(self.n_collision + np.arange(n_boundary), 2),
            self.n_collision + n_boundary + np.arange(self.n_box),
        ))
        self.cols = np.concatenate((
            np.stack((2 * first, 2 * first + 1, 2 * second, 2 * second + 1), axis=1).ravel(),
            own_columns(obstacle_robot), own_columns(boundary_robot), np.arange(self.n_box),
        ))
        self.A, self.order = _csc_pattern(self.rows, self.cols, (self.n_rows, self.n_vars))
        self.box_limit = box_limit
        self.lower = np.full(self.n_rows, -np.inf)
        if box_limit is not None:
            self.lower[self.n_rows - self.n_box:] = -box_limit
        self.hessian = sp.kron(sp.identity(n_robots), sp.csc_matrix(2.0 * cost_block), format="csc")
        self.hessian_block = 2.0 * np.asarray(cost_block, dtype=float)
        self.slack_penalty = SLACK_WEIGHT * np.trace(cost_block) / 2
        # _assemble_rows writes the non-box part of these every call; the box rows' part is fixed
        self.data = np.ones(self.rows.size)  # the box rows' coefficients: identity
        self.upper = np.full(self.n_rows, np.inf if box_limit is None else box_limit)
        self.q = np.empty(self.n_vars)
        self.solver: _Solver | None = None
        self.slack_solver: _Solver | None = None
        self._slack_order: np.ndarray | None = None

    def solve(self, data: np.ndarray, upper: np.ndarray, q: np.ndarray) -> np.ndarray | None:
        """The exact optimum (n_vars,) for row data (nonzeros in our order) and upper bounds, or None."""
        matrix_values = data[self.order]
        if self.solver is None:  # set up with real data: OSQP's scaling is computed here
            self.A.data = matrix_values
            self.solver = _Solver(self.hessian, q, self.A, self.lower, upper)
        else:
            self.solver.update(q, upper, matrix_values)
        solution = self.solver.run()
        if solution is None:
            self.solver.restart(self.n_vars, self.n_rows)
        return solution

    def solve_with_slack(self, data: np.ndarray, upper: np.ndarray, q: np.ndarray) -> np.ndarray | None:
        """The same QP with a_r . u - s_r <= b_r, s >= 0 on each collision row and slack_penalty * s^2."""
        n_slack = self.n_collision
        slack_data = np.concatenate((data, -np.ones(n_slack), np.ones(n_slack)))
        if self.slack_solver is None:
            rows = np.concatenate((self.rows, np.arange(n_slack), self.n_rows + np.arange(n_slack)))
            slack_columns = self.n_vars + np.arange(n_slack)
            cols = np.concatenate((self.cols, slack_columns, slack_columns))
            matrix, self._slack_order = _csc_pattern(rows, cols, (self.n_rows + n_slack, self.n_vars + n_slack))
            matrix.data = slack_data[self._slack_order]
            hessian = sp.block_diag((self.hessian, 2 * self.slack_penalty * sp.identity(n_slack)), format="csc")
            self.slack_solver = _Solver(hessian, np.concatenate((q, np.zeros(n_slack))), matrix,
                                        np.concatenate((self.lower, np.zeros(n_slack))),
                                        np.concatenate((upper, np.full(n_slack, np.inf))))
        else:
            self.slack_solver.update(np.concatenate((q, np.zeros(n_slack))),
                                     np.concatenate((upper, np.full(n_slack, np.inf))), slack_data[self._slack_order])
        solution = self.slack_solver.run()
        if solution is None:
            self.slack_solver.restart(self.n_vars + n_slack, self.n_rows + n_slack)
            return None
        return solution[: self.n_vars]


class _SafetyQP:
    """min sum_k (u_k - u_hat_k)^T W (u_k - u_hat_k) under collision, boundary and box rows.

    One per certificate callable: holds the row constants (gain, radius, boundary sides, wheel
    disturbance, box), caches a _FixedProblem per (robot count, obstacle count) and counts outcomes
    in `stats`.
    """

    def __init__(self, cost_block: np.ndarray, barrier_gain: float, safety_radius: float,
                 sides: np.ndarray = NO_SIDES, disturbance: float = 0.0, box_limit: float | None = None):
        self.cost_block = np.asarray(cost_block, dtype=float)
        self.barrier_gain, self.safety_radius = float(barrier_gain), float(safety_radius)
        self.sides, self.disturbance, self.box_limit = sides, float(disturbance), box_limit
        self.stats = CertificateStats()
        self._problems: dict[tuple[int, int], _FixedProblem] = {}

    def __call__(self, u_hat: np.ndarray, points: np.ndarray, input_maps: np.ndarray,
                 obstacles: np.ndarray = NO_OBSTACLES) -> tuple[np.ndarray, str]:
        """Filter u_hat (2, N) for points (2, N) whose velocities are input_maps (N, 2, 2) @ u_k, with
        obstacle points (2, M). Returns (u (2, N), outcome), outcome one of 'skipped', 'solved', 'slack', 'failed'."""
        self.stats.calls += 1
        n_robots, n_obstacles = u_hat.shape[1], obstacles.shape[1]
        problem = self._problems.get((n_robots, n_obstacles))
        if problem is None:
            problem = _FixedProblem(n_robots, n_obstacles, 4 if self.sides.size else 0, self.box_limit,
                                    self.cost_block)
            self._problems[(n_robots, n_obstacles)] = problem
        u_flat = np.ascontiguousarray(u_hat.T, dtype=float).ravel()  # [u_1x, u_1y, u_2x, ...]: robot k owns 2k, 2k+1
        verdict = _assemble_rows(np.ascontiguousarray(points, dtype=float), np.ascontiguousarray(input_maps, dtype=float),
                                 u_flat, np.ascontiguousarray(obstacles, dtype=float), self.sides, self.disturbance,
                                 self.barrier_gain, self.safety_radius,
                                 np.inf if self.box_limit is None else self.box_limit,
                                 problem.hessian_block, problem.data, problem.upper, problem.q)
        if verdict == NOT_FINITE:
            self.stats.failed += 1
            return np.zeros_like(u_hat, dtype=float), "failed"
        if verdict == FEASIBLE:  # u_hat satisfies every row: the zero-cost point is the optimum
            self.stats.skipped_feasible += 1
            return np.array(u_hat, dtype=float), "skipped"
        solution = problem.solve(problem.data, problem.upper, problem.q)
        outcome = "solved"
        if solution is None:
            solution = problem.solve_with_slack(problem.data, problem.upper, problem.q)
            outcome = "slack"
        if solution is None:
            self.stats.failed += 1
            return np.zeros_like(u_hat, dtype=float), "failed"
        if outcome == "solved":
            self.stats.solved += 1
        else:
            self.stats.slack_used += 1
        return solution.reshape(n_robots, 2).T.copy(), outcome


@functools.lru_cache(maxsize=64)
def _identity_maps(n: int) -> np.ndarray:
    """(n, 2, 2) identities: a single integrator's decision variable is its point's velocity (cached)."""
    maps = np.ascontiguousarray(np.broadcast_to(np.eye(2), (n, 2, 2)))
    maps.setflags(write=False)
    return maps


# ---------------------------------------------------------------------------------------------
# rps factories

def _check_certificate_arguments(barrier_gain, safety_radius, magnitude_limit=0.2) -> None:
    if not barrier_gain > 0:
        raise ValueError(f"barrier_gain must be positive, got {barrier_gain!r}")
    if not safety_radius >= 0.12:
        raise ValueError(f"safety_radius must be >= 0.12 m (the robot diameter), got {safety_radius!r}")
    if not 0 < magnitude_limit <= 0.2:
        raise ValueError(f"magnitude_limit must be in (0, 0.2] m/s, got {magnitude_limit!r}")


def _single_integrator_certificate(barrier_gain, safety_radius, magnitude_limit, boundary_points):
    _check_certificate_arguments(barrier_gain, safety_radius, magnitude_limit)
    sides = NO_SIDES if boundary_points is None else _shrunk_sides(boundary_points, safety_radius)
    qp = _SafetyQP(np.eye(2), barrier_gain, safety_radius, sides)

    def f(dxi, x):
        """dxi (2, N) m/s nominal velocities, x (2, N) m positions -> (2, N) m/s safe velocities."""
        dxi = limit_magnitude(dxi, magnitude_limit)
        return qp(dxi, x[:2], _identity_maps(dxi.shape[1]))[0]

    f.stats = qp.stats
    return f


def create_single_integrator_barrier_certificate(barrier_gain=100, safety_radius=0.17, magnitude_limit=0.2):
    """Pairwise collision avoidance for single integrators (rps): min |u - dxi|^2, dxi norm-clipped first.

    -> f(dxi (2, N) m/s, x (2, N) m) -> (2, N) m/s, with f.stats
    """
    return _single_integrator_certificate(barrier_gain, safety_radius, magnitude_limit, None)


def create_single_integrator_barrier_certificate_with_boundary(barrier_gain=100, safety_radius=0.17, magnitude_limit=0.2,
                                                               boundary_points=ARENA):
    """As create_single_integrator_barrier_certificate, plus rps's 4 boundary rows per robot.

    boundary_points: [x_min, x_max, y_min, y_max] m. -> f(dxi (2, N), x (2, N)) -> (2, N), with f.stats
    """
    return _single_integrator_certificate(barrier_gain, safety_radius, magnitude_limit, boundary_points)


def _unicycle_certificate(si_barrier_cert, projection_distance):
    # rps: filter the velocity of the point projection_distance ahead, at radius R + l, map back
    si_to_uni_dyn, uni_to_si_states = create_si_to_uni_mapping(projection_distance=projection_distance)
    uni_to_si_dyn = create_uni_to_si_dynamics(projection_distance=projection_distance)

    def f(dxu, x):
        """dxu (2, N) [v m/s; w rad/s], x (3, N) poses -> (2, N) safe unicycle velocities."""
        return si_to_uni_dyn(si_barrier_cert(uni_to_si_dyn(dxu, x), uni_to_si_states(x)), x)

    f.stats = si_barrier_cert.stats
    return f


def create_unicycle_barrier_certificate(barrier_gain=100, safety_radius=0.12, projection_distance=0.05, magnitude_limit=0.2):
    """Unicycle certificate of rps: the single-integrator certificate at the projected point, radius R + l.

    -> f(dxu (2, N), x (3, N)) -> (2, N), with f.stats
    """
    return _unicycle_certificate(create_single_integrator_barrier_certificate(
        barrier_gain=barrier_gain, safety_radius=safety_radius + projection_distance,
        magnitude_limit=magnitude_limit), projection_distance)


def create_unicycle_barrier_certificate_with_boundary(barrier_gain=100, safety_radius=0.12, projection_distance=0.05,
                                                      magnitude_limit=0.2, boundary_points=ARENA):
    """As create_unicycle_barrier_certificate, plus the boundary rows (at the projected point, radius R + l).

    -> f(dxu (2, N), x (3, N)) -> (2, N), with f.stats
    """
    return _unicycle_certificate(create_single_integrator_barrier_certificate_with_boundary(
        barrier_gain=barrier_gain, safety_radius=safety_radius + projection_distance,
        magnitude_limit=magnitude_limit, boundary_points=boundary_points), projection_distance)


def _differential_drive_certificate(disturbance, wheel_vel_limit, base_length, wheel_radius, projection_distance,
                                    barrier_gain, safety_radius, boundary_points):
    _check_certificate_arguments(barrier_gain, safety_radius)
    if not (disturbance >= 0 and wheel_vel_limit > 0 and base_length > 0 and wheel_radius > 0 and projection_distance > 0):
        raise ValueError("disturbance must be >= 0; wheel_vel_limit, base_length, wheel_radius, "
                         "projection_distance must be positive")
    sides = NO_SIDES if boundary_points is None else _shrunk_sides(boundary_points, safety_radius)
    l = projection_distance
    wheels_to_unicycle = np.array([[wheel_radius / 2, wheel_radius / 2],
                                   [-wheel_radius / base_length, wheel_radius / base_length]])  # D
    unicycle_to_wheels = _inverse_2x2(wheels_to_unicycle)
    weighted = wheels_to_unicycle * np.array([[1.0], [l]])  # (v - v_hat)^2 + l^2 (w - w_hat)^2 in wheel speeds
    # rows read -h_dot <= gain h^3 + min over the wheel disturbance box corners (+-d, +-d) of h_dot . delta
    qp = _SafetyQP(_times_2x2(weighted.T, weighted), barrier_gain, safety_radius, sides, disturbance=disturbance,
                   box_limit=float(wheel_vel_limit))
    wheel_inside_limit = wheel_vel_limit * (1 - 1e-9)

    def robust_barriers(dxu, x, obstacles=NO_OBSTACLES):
        """dxu (2, N) [v; w] nominal, x (3, N) poses, obstacles (2, M) m points -> (2, N) safe [v; w]."""
        wheels_hat, points, input_maps = _wheel_space(np.ascontiguousarray(dxu, dtype=float),
                                                      np.ascontiguousarray(x, dtype=float), l,
                                                      wheels_to_unicycle, unicycle_to_wheels)
        wheels, outcome = qp(wheels_hat, points, input_maps, obstacles if obstacles.size else NO_OBSTACLES)
        if outcome == "skipped":
            return np.array(dxu, dtype=float)  # exactly the nominal command, no round trip through D
        # the solver may end 1e-9 over an active wheel limit; keep the round trip through (v, w) and
        # the world's per-wheel check (strict >) under it
        return _times_2x2(wheels_to_unicycle, np.minimum(np.maximum(wheels, -wheel_inside_limit), wheel_inside_limit))

    robust_barriers.stats = qp.stats
    return robust_barriers


def _times_2x2(m: np.ndarray, x: np.ndarray) -> np.ndarray:
    """m (2, 2) @ x (2, N) as two products and a sum per entry: numpy's matmul goes to BLAS, whose kernel
    (and so its rounding) is chosen per CPU (docs/design.md, "The same bits on every CPU")."""
    return np.stack((m[0, 0] * x[0] + m[0, 1] * x[1], m[1, 0] * x[0] + m[1, 1] * x[1]))


def _inverse_2x2(m: np.ndarray) -> np.ndarray:
    """The inverse of a 2x2 matrix by its adjugate (LAPACK's, like BLAS's, is chosen per CPU)."""
    det = m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]
    return np.array([[m[1, 1], -m[0, 1]], [-m[1, 0], m[0, 0]]]) / det


@numba.njit(cache=True, nogil=True)
def _wheel_space(dxu, x, l, wheels_to_unicycle, unicycle_to_wheels):
    """The robust certificate's inputs from commands dxu (2, N) and poses x (3, N): wheel speeds
    D^-1 dxu (2, N), the points l ahead of the centres (2, N), and G_k = M_k D (N, 2, 2), which maps
    robot k's wheel speeds to its point's velocity (M_k = [[cos, -l sin], [sin, l cos]])."""
    n = x.shape[1]
    wheels, points, maps = np.empty((2, n)), np.empty((2, n)), np.empty((n, 2, 2))
    for k in range(n):
        c, s = math.cos(x[2, k]), math.sin(x[2, k])
        points[0, k], points[1, k] = x[0, k] + l * c, x[1, k] + l * s
        for b in range(2):
            maps[k, 0, b] = c * wheels_to_unicycle[0, b] - l * s * wheels_to_unicycle[1, b]
            maps[k, 1, b] = s * wheels_to_unicycle[0, b] + l * c * wheels_to_unicycle[1, b]
            wheels[b, k] = unicycle_to_wheels[b, 0] * dxu[0, k] + unicycle_to_wheels[b, 1] * dxu[1, k]
    return wheels, points, maps


def create_unicycle_differential_drive_barrier_certificate(max_num_obstacle_points=100, max_num_robots=30, disturbance=5,
                                                           wheel_vel_limit=12.5, base_length=0.105, wheel_radius=0.016,
                                                           projection_distance=0.05, barrier_gain=150, safety_radius=0.17):
    """Robust wheel-space certificate (MATLAB create_uni_barrier_certificate2) without the boundary rows.

    -> robust_barriers(dxu (2, N), x (3, N), obstacles=np.empty(0) (2, M)) -> (2, N), with .stats
    """
    return _differential_drive_certificate(disturbance, wheel_vel_limit, base_length, wheel_radius,
                                           projection_distance, barrier_gain, safety_radius, None)


def create_unicycle_differential_drive_barrier_certificate_with_boundary(
        max_num_obstacle_points=100, max_num_robots=30, disturbance=5, wheel_vel_limit=12.5, base_length=0.105,
        wheel_radius=0.016, projection_distance=0.05, barrier_gain=150, safety_radius=0.17, boundary_points=ARENA):
    """Robust wheel-space certificate with the arena boundary (rps): the one the paper's Algorithm 1 uses.

    Decision variable: wheel speeds phi (2, N) rad/s, |phi| <= wheel_vel_limit; objective
    (v - v_hat)^2 + l^2 (w - w_hat)^2; pair rows robust to a wheel disturbance box (+-d, +-d);
    boundary rows at the projected points. Primal infeasible -> slack on the pair rows -> zeros.
    -> robust_barriers(dxu (2, N), x (3, N), obstacles=np.empty(0) (2, M)) -> (2, N), with .stats
    """
    return _differential_drive_certificate(disturbance, wheel_vel_limit, base_length, wheel_radius,
                                           projection_distance, barrier_gain, safety_radius, boundary_points)
