"""The Robotarium's barrier certificates (rps names, arguments, defaults and shapes), solved with OSQP.

Each factory returns a callable with rps's call signature; switching an rps script means only
switching its imports (see qrts_swarm.robotarium):

    si_barrier_cert = create_single_integrator_barrier_certificate_with_boundary()
    dxi = si_barrier_cert(dxi, x[:2])                       # (2, N) m/s, (2, N) m -> (2, N) m/s
    uni_barrier_cert = create_unicycle_differential_drive_barrier_certificate_with_boundary()
    dxu = uni_barrier_cert(dxu, x)                          # (2, N) [v; w], (3, N) poses -> (2, N)

Every certificate is the quadratic program (DESIGN.md §2)

    min  sum_k (u_k - u_hat_k)^T W (u_k - u_hat_k)       u_k: robot k's 2 decision variables
    s.t. one collision row per pair i < j (and per robot-obstacle point): a . u <= b,
         b = gain * h^3 with h = |e|^2 - R^2, e = p_i - p_j (the robust certificate subtracts the
         worst case of the wheel disturbance box); four boundary rows per robot (with_boundary);
         |u| <= wheel limit (robust certificate only).

How it is solved (and why it is fast):
- the rows are assembled with numpy over all pairs at once (np.triu_indices), never a Python loop;
- the sparsity pattern is fixed per robot count (every pair always present), so one OSQP solver
  per robot count is set up once and afterwards only updated (Ax, q, l, u) and warm-started;
- if u_hat already satisfies every row it IS the optimum (the objective is zero there), so it is
  returned unchanged without a solve: the common case when robots are apart;
- collision rows are divided by their norm (same feasible set), so the solver tolerance and the
  slack are in units of the decision variable (m/s, or rad/s of a wheel);
- when the QP is infeasible (the robust certificate with disturbance 5 can be: a row of robots
  ~0.29 m apart, DESIGN.md §2), it is solved again with a slack s >= 0 on every collision row and a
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
from dataclasses import asdict, dataclass

import numpy as np
import osqp
import scipy.sparse as sp

from qrts_swarm.core.controllers import create_si_to_uni_mapping, create_uni_to_si_dynamics, limit_magnitude

ARENA = np.array([-1.6, 1.6, -1.0, 1.0])  # x_min, x_max, y_min, y_max (m), rps's boundary_points

# ADMM to 1e-5, then polishing (an exact solve on the detected active set): measured violation
# <= ~1e-8 (normalised rows), the same optimum as eps 1e-9, and 25% faster than eps 1e-7.
OSQP_SETTINGS = dict(eps_abs=1e-5, eps_rel=1e-5, polishing=True, warm_starting=True, verbose=False,
                     max_iter=20000)
# If polishing fails, the ADMM iterations continue (warm) to this tolerance instead.
TIGHT_TOLERANCE = dict(eps_abs=1e-8, eps_rel=1e-8)
_POLISH_SUCCEEDED = 1
# Cost of one unit of slack squared, relative to the cost of changing a command by one unit squared.
SLACK_WEIGHT = 1e4

# Relative safety margin of the exact row screening of the robust certificate (see may_bind).
SCREEN_MARGIN = 1e-9

_SOLVED = osqp.SolverStatus.OSQP_SOLVED
# +y, -y, +x, -x: rps's order of the four boundary rows of each robot
_BOUNDARY_DIRECTIONS = np.array([[0.0, 1.0], [0.0, -1.0], [1.0, 0.0], [-1.0, 0.0]])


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

@functools.lru_cache(maxsize=64)
def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(first, second): every pair i < j of n robots in rps's order (cached: the same every tick)."""
    first, second = np.triu_indices(n, 1)
    first.setflags(write=False), second.setflags(write=False)
    return first, second


def _distance_gradient(offsets: np.ndarray, input_maps: np.ndarray | None) -> np.ndarray:
    """d|e|^2/du for each row: 2 e^T G, (P, 2). offsets e (2, P); input_maps G (P, 2, 2) maps a robot's
    decision variable to its point's velocity (None: the variable is the point's velocity)."""
    gradient = 2.0 * offsets.T
    if input_maps is None:
        return gradient
    return np.einsum("pk,pkl->pl", gradient, input_maps)


def _squared_norms(offsets: np.ndarray) -> np.ndarray:
    """|e|^2 of each column of offsets (2, P), (P,) (by hand: einsum costs ~5 us on arrays this small)."""
    return offsets[0] * offsets[0] + offsets[1] * offsets[1]


def _barrier_bound(offsets: np.ndarray, barrier_gain: float, safety_radius: float) -> np.ndarray:
    """gain * h^3 with h = |e|^2 - R^2 for offsets e (2, P): the allowed rate of approach, (P,)."""
    h = _squared_norms(offsets) - safety_radius**2
    return barrier_gain * h**3


def _pair_rows(points: np.ndarray, input_maps: np.ndarray | None, barrier_gain: float,
               safety_radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Rows -dh/dt <= gain h^3 for every pair i < j (rps's order) of points (2, N).

    Returns coefficients (P, 4) on [u_i, u_j] and bounds (P,), P = N(N-1)/2.
    """
    first, second = _pairs(points.shape[1])
    offsets = points[:, first] - points[:, second]
    if input_maps is None:
        gradient = 2.0 * offsets.T
        coefficients = np.hstack((-gradient, gradient))
    else:  # [-2 e^T G_i, 2 e^T G_j]: both robots of every pair in one gather; e^T G summed by hand
        maps = input_maps[_pair_robots(points.shape[1])]  # (P, 2, 2, 2); einsum costs ~10x on arrays this small
        coefficients = (2.0 * offsets[0])[:, None, None] * maps[:, :, 0] + (2.0 * offsets[1])[:, None, None] * maps[:, :, 1]
        coefficients[:, 0] *= -1.0
        coefficients = coefficients.reshape(-1, 4)
    return coefficients, _barrier_bound(offsets, barrier_gain, safety_radius)


@functools.lru_cache(maxsize=64)
def _pair_robots(n: int) -> np.ndarray:
    """(P, 2) [i, j] of every pair i < j of n robots (_pairs, stacked for one gather)."""
    robots = np.stack(_pairs(n), axis=1)
    robots.setflags(write=False)
    return robots


def _boundary_rows(gaps: np.ndarray, input_maps: np.ndarray | None,
                   barrier_gain: float) -> tuple[np.ndarray, np.ndarray]:
    """rps's four rows per robot keeping its point inside the rectangle shrunk by R/2, from the
    point's gaps (N, 4) to the sides (_boundary_gaps).

    Row +y reads  dy/dt <= 0.4 gain (y_max - R/2 - y)^3, and likewise -y, +x, -x.
    Returns coefficients (N, 4, 2) on u_k and bounds (N, 4).
    """
    if input_maps is None:
        coefficients = np.broadcast_to(_BOUNDARY_DIRECTIONS, (gaps.shape[0], 4, 2))
    else:  # dir^T G for dir = +-e_y, +-e_x: G's rows, signed (a gather, not a product with zeros)
        coefficients = input_maps[:, _GAP_AXES] * _BOUNDARY_SIGNS
    return coefficients, 0.4 * barrier_gain * gaps**3


def _shrunk_sides(boundary_points, safety_radius: float) -> np.ndarray:
    """(4,) [y_max - R/2, -y_min - R/2, x_max - R/2, -x_min - R/2] of boundary_points [x_min, x_max, y_min, y_max]."""
    x_min, x_max, y_min, y_max = np.asarray(boundary_points, dtype=float)
    margin = safety_radius / 2
    return np.array([y_max - margin, -y_min - margin, x_max - margin, -x_min - margin])


# +y, -y, +x, -x sides: the coordinate each gap reads and its sign (gap = side - y, side + y, ...)
_GAP_AXES = np.array([1, 1, 0, 0])
_GAP_SIGNS = np.array([-1.0, 1.0, -1.0, 1.0])
_BOUNDARY_SIGNS = -_GAP_SIGNS[:, None]  # row +y of a robot is +(G's row y), row -y is -(G's row y), ...


def _boundary_gaps(points: np.ndarray, sides: np.ndarray) -> np.ndarray:
    """(N, 4) distance of points (2, N) to the +y, -y, +x, -x sides (_shrunk_sides): y_max - R/2 - y, ..."""
    return sides + _GAP_SIGNS * points[_GAP_AXES].T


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
    ~40 us of Python per tick (an importlib lookup per update, a namespace of every info field per solve)."""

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
        self._solver.solve()
        info = self._solver.info
        if info.status_val == _SOLVED and info.status_polish != _POLISH_SUCCEEDED:
            self.osqp.update_settings(**TIGHT_TOLERANCE)
            self._solver.solve()
            self.osqp.update_settings(eps_abs=OSQP_SETTINGS["eps_abs"], eps_rel=OSQP_SETTINGS["eps_rel"])
        return np.array(self._solver.solution.x) if self._solver.info.status_val == _SOLVED else None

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
        n_general_nonzeros = self.rows.size - self.n_box
        # where each non-box row starts in our row-major data vector (for np.add.reduceat)
        self.row_starts = np.flatnonzero(np.diff(self.rows[:n_general_nonzeros], prepend=-1))
        self.general_cols = self.cols[:n_general_nonzeros]
        self.box_limit = box_limit
        self.lower = np.full(self.n_rows, -np.inf)
        self.upper_box = np.array([]) if box_limit is None else np.full(self.n_box, box_limit)
        self.box_data = np.ones(self.n_box)  # the box rows' coefficients (identity)
        if box_limit is not None:
            self.lower[self.n_rows - self.n_box:] = -box_limit
        self.hessian = sp.kron(sp.identity(n_robots), sp.csc_matrix(2.0 * cost_block), format="csc")
        self.hessian_block = 2.0 * np.asarray(cost_block, dtype=float)
        self.slack_penalty = SLACK_WEIGHT * np.trace(cost_block) / 2
        self.solver: _Solver | None = None
        self.slack_solver: _Solver | None = None
        self._slack_order: np.ndarray | None = None

    def row_values(self, data: np.ndarray, u_flat: np.ndarray) -> np.ndarray:
        """a_r . u of every non-box row: the sparse product A u summed in its own order (by column),
        so each value is bit for bit A @ u (up to the sign of a zero), without rebuilding A."""
        return np.add.reduceat(data[: self.general_cols.size] * u_flat[self.general_cols], self.row_starts)

    def linear_cost(self, u_flat: np.ndarray) -> np.ndarray:
        """q = -H u_hat for the block-diagonal H, in the sparse product's order (from 0.0, column by
        column), so q is bit for bit -(self.hessian @ u_flat)."""
        u = u_flat.reshape(-1, 2)
        h = self.hessian_block
        return -(0.0 + u[:, :1] * h[:, 0] + u[:, 1:] * h[:, 1]).ravel()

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

    One per certificate callable: caches a _FixedProblem per (robot count, obstacle count) and
    counts outcomes in `stats`.
    """

    def __init__(self, cost_block: np.ndarray, box_limit: float | None = None):
        self.cost_block = np.asarray(cost_block, dtype=float)
        self.box_limit = box_limit
        self.stats = CertificateStats()
        self._problems: dict[tuple[int, int], _FixedProblem] = {}

    def count_screened(self) -> None:
        """A caller proved, without calling the QP, that u_hat satisfies every row (and returns it)."""
        self.stats.calls += 1
        self.stats.skipped_feasible += 1

    def __call__(self, u_hat: np.ndarray, collision_coefficients: list[np.ndarray],
                 collision_bounds: list[np.ndarray], boundary_coefficients: np.ndarray | None = None,
                 boundary_bounds: np.ndarray | None = None, n_obstacles: int = 0) -> tuple[np.ndarray, str]:
        """Filter u_hat (2, N). collision_* are [pair rows (P, 4), (P,)] and optionally
        [obstacle rows (N*M, 2), (N*M,)]; boundary_* are (N, 4, 2), (N, 4) or None.
        Returns (u (2, N), outcome) with outcome one of 'skipped', 'solved', 'slack', 'failed'."""
        self.stats.calls += 1
        n_robots = u_hat.shape[1]
        u_flat = u_hat.T.ravel()  # [u_1x, u_1y, u_2x, ...]: robot k owns entries 2k, 2k+1
        coefficients, bounds = [], []
        for c, b in zip(collision_coefficients, collision_bounds):
            if len(b):  # a lone robot has no pair rows: empty blocks add nothing to the problem
                c = c.reshape(len(b), -1)
                # unit-norm collision rows: same feasible set; tolerance and slack in units of u
                norms = np.sqrt(np.add.reduce(c * c, axis=1))  # np.linalg.norm(c, axis=1), without its checks
                scale = np.where(norms > 1e-12, 1.0 / np.maximum(norms, 1e-12), 1.0)
                coefficients.append((c * scale[:, None]).ravel()), bounds.append(b * scale)
        if boundary_coefficients is not None:
            coefficients.append(np.ravel(boundary_coefficients)), bounds.append(np.ravel(boundary_bounds))
        problem = self._problems.get((n_robots, n_obstacles))
        if problem is None:
            rows_per_robot = 0 if boundary_coefficients is None else 4
            problem = _FixedProblem(n_robots, n_obstacles, rows_per_robot, self.box_limit, self.cost_block)
            self._problems[(n_robots, n_obstacles)] = problem
        coefficients.append(problem.box_data)
        row_data = np.concatenate(coefficients)
        upper = np.concatenate(bounds)
        if not np.isfinite(row_data.sum() + upper.sum() + u_flat.sum()):  # a nan or inf anywhere makes the sum one (our rows are < 1e7)
            self.stats.failed += 1
            return np.zeros_like(u_hat, dtype=float), "failed"

        # Exactness shortcut: if u_hat satisfies every row, the zero-cost point u_hat is the optimum.
        box_ok = self.box_limit is None or np.abs(u_flat).max() <= self.box_limit
        if box_ok and (problem.row_values(row_data, u_flat) <= upper).all():
            self.stats.skipped_feasible += 1
            return np.array(u_hat, dtype=float), "skipped"

        upper_all = np.concatenate((upper, problem.upper_box))
        q = problem.linear_cost(u_flat)
        solution = problem.solve(row_data, upper_all, q)
        outcome = "solved"
        if solution is None:
            solution = problem.solve_with_slack(row_data, upper_all, q)
            outcome = "slack"
        if solution is None:
            self.stats.failed += 1
            return np.zeros_like(u_hat, dtype=float), "failed"
        if outcome == "solved":
            self.stats.solved += 1
        else:
            self.stats.slack_used += 1
        return solution.reshape(n_robots, 2).T.copy(), outcome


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
    sides = None if boundary_points is None else _shrunk_sides(boundary_points, safety_radius)
    qp = _SafetyQP(cost_block=np.eye(2))

    def f(dxi, x):
        """dxi (2, N) m/s nominal velocities, x (2, N) m positions -> (2, N) m/s safe velocities."""
        dxi = limit_magnitude(dxi, magnitude_limit)
        pair_coefficients, pair_bounds = _pair_rows(x, None, barrier_gain, safety_radius)
        boundary = (None, None) if sides is None else _boundary_rows(_boundary_gaps(x, sides), None, barrier_gain)
        return qp(dxi, [pair_coefficients], [pair_bounds], *boundary)[0]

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
    sides = None if boundary_points is None else _shrunk_sides(boundary_points, safety_radius)
    l = projection_distance
    wheels_to_unicycle = np.array([[wheel_radius / 2, wheel_radius / 2],
                                   [-wheel_radius / base_length, wheel_radius / base_length]])  # D
    unicycle_to_wheels = np.linalg.inv(wheels_to_unicycle)
    weighted = np.diag([1.0, l]) @ wheels_to_unicycle  # (v - v_hat)^2 + l^2 (w - w_hat)^2 in wheel speeds
    qp = _SafetyQP(cost_block=weighted.T @ weighted, box_limit=float(wheel_vel_limit))
    wheel_inside_limit = wheel_vel_limit * (1 - 1e-9)

    # Exact screening. A row a . phi <= b holds for every phi in the wheel box |phi| <= L (L the wheel
    # limit) iff L |a|_1 <= b. With G_k = M_k D = R(theta_k) diag(1, l) D and e' = R(theta_k)^T e,
    # |e^T G_k|_1 = max(r |e'_1|, 2 r l |e'_2| / base) <= r kappa |e|, kappa = max(1, 2 l / base). So
    #   a pair row (a = [-2 e^T G_i, 2 e^T G_j], b = gain h^3 - d |a|_1) holds on the whole box
    #   if (L + d) 4 r kappa |e| <= gain h^3, h > 0;
    #   a boundary row (a = dir^T G_k, |dir| = 1, b = 0.4 gain gap^3) if L r kappa <= 0.4 gain gap^3.
    # If every row passes and u_hat is in the box, u_hat is feasible: it is the optimum (cost 0), and
    # the full check would have said so too. SCREEN_MARGIN dwarfs the ~1e-15 relative rounding of
    # the full check, so a screened row also passes it in floating point.
    kappa = max(1.0, 2 * l / base_length)
    pair_reach = (wheel_vel_limit + disturbance) * 4 * wheel_radius * kappa * (1 + SCREEN_MARGIN)
    boundary_reach = wheel_vel_limit * wheel_radius * kappa * (1 + SCREEN_MARGIN)

    def may_bind(points: np.ndarray, gaps: np.ndarray | None) -> bool:
        """False only if no pair or boundary row can bind anywhere in the wheel box (bound above)."""
        # (the left sides are positive, so each test also requires gap > 0, h > 0)
        if gaps is not None and not (boundary_reach <= 0.4 * barrier_gain * gaps**3).all():
            return True
        first, second = _pairs(points.shape[1])
        offsets = points[:, first] - points[:, second]
        distance2 = _squared_norms(offsets)
        return not (pair_reach * np.sqrt(distance2) <= barrier_gain * (distance2 - safety_radius**2)**3).all()

    def with_worst_disturbance(coefficients, bounds):
        # rows read -h_dot <= gain h^3 + min over the box corners (+-d, +-d) of h_dot . delta
        return coefficients, bounds - disturbance * np.abs(coefficients).sum(axis=1)

    def robust_barriers(dxu, x, obstacles=np.empty(0), *, screening=True):
        """dxu (2, N) [v; w] nominal, x (3, N) poses, obstacles (2, M) m points -> (2, N) safe [v; w].

        screening=False builds and checks every row even when none can bind (the reference for tests)."""
        n_robots = dxu.shape[1]
        cos_h, sin_h = np.cos(x[2]), np.sin(x[2])
        points = x[:2] + l * np.array((cos_h, sin_h))
        wheels_hat = unicycle_to_wheels @ dxu
        n_obstacles = obstacles.shape[1] if obstacles.size else 0
        gaps = None if sides is None else _boundary_gaps(points, sides)
        if (screening and not n_obstacles and (np.abs(wheels_hat) <= wheel_vel_limit).all()
                and not may_bind(points, gaps)):
            qp.count_screened()
            return np.array(dxu, dtype=float)
        # G_k = M_k D maps robot k's wheel speeds to its projected point's velocity
        rotations = np.empty((n_robots, 2, 2))
        rotations[:, 0, 0], rotations[:, 0, 1] = cos_h, -l * sin_h
        rotations[:, 1, 0], rotations[:, 1, 1] = sin_h, l * cos_h
        input_maps = rotations @ wheels_to_unicycle
        coefficients, bounds = [], []
        c, b = with_worst_disturbance(*_pair_rows(points, input_maps, barrier_gain, safety_radius))
        coefficients.append(c), bounds.append(b)
        if n_obstacles:
            robot = np.repeat(np.arange(n_robots), n_obstacles)
            offsets = points[:, robot] - np.tile(obstacles, n_robots)
            c, b = with_worst_disturbance(-_distance_gradient(offsets, input_maps[robot]),
                                          _barrier_bound(offsets, barrier_gain, safety_radius))
            coefficients.append(c), bounds.append(b)
        boundary = (None, None) if gaps is None else _boundary_rows(gaps, input_maps, barrier_gain)
        wheels, outcome = qp(wheels_hat, coefficients, bounds, *boundary, n_obstacles=n_obstacles)
        if outcome == "skipped":
            return np.array(dxu, dtype=float)  # exactly the nominal command, no round trip through D
        # the solver may end 1e-9 over an active wheel limit; keep the round trip through (v, w) and
        # the world's per-wheel check (strict >) under it
        return wheels_to_unicycle @ np.minimum(np.maximum(wheels, -wheel_inside_limit), wheel_inside_limit)

    robust_barriers.stats = qp.stats
    return robust_barriers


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
