"""rps 2.1's rps.utilities.barrier_certificates on OSQP: the same quadratic programs, solved exactly.

Each certificate is rps 2.1's QP, min ||u - u_hat||^2 subject to
  one row per pair i < j:        -2 e^T u_i + 2 e^T u_j <= gain h^3,  e = x_i - x_j, h = |e|^2 - R^2
  (with_boundary) 4 per robot:   e.g. u_y <= 0.4 gain (y_max - R/2 - y)^3
  8 per robot, |u| <= limit:     an octagon, rps's bounds (the first row's limit * 1 without the
                                 boundary, every other limit * cos(pi/8): rps's numbers, kept)
and the unicycle certificates run it on the point projection_distance ahead at radius R + 2 l.
The problem of each robot count is the core's _FixedProblem (qrts_swarm.core.certificates: one
warm-started OSQP solver per robot count, the sparsity fixed); this module only writes its rows.
Differences from rps 2.1 (cvxopt, reltol 1e-2): a nominal input that satisfies every row is
returned unchanged (it is the optimum; cvxopt returns a point ~1e-3 from it), and every answer is
the exact optimum. A QP OSQP finds infeasible is solved again with a penalised slack on the pair rows
(the core's), as cvxopt at feastol 1e-2 answers a barely infeasible one; only if that fails too,
rps 2.1's fallback: a warning and zero velocities.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import scipy.sparse as sp

from qrts_swarm.core.certificates import _FixedProblem, _Solver
from qrts_swarm.robotarium.utilities.transformations import create_si_to_uni_mapping, create_uni_to_si_mapping

_COS = math.cos(math.pi / 8)
_R2 = 1 / math.sqrt(2)
OCTAGON = np.array([[1, 0], [_R2, _R2], [0, 1], [-_R2, _R2], [-1, 0], [-_R2, -_R2], [0, -1], [_R2, -_R2]])
WALLS = np.array([[0, 1], [0, -1], [1, 0], [-1, 0]])  # +y, -y, +x, -x: rps's order


def _solve_qp(N, vhat, A, b):
    """min ||v - vhat||^2 s.t. A v <= b for v (2, N) (columns stacked, rps's order): v, or None if unsolved."""
    n = 2 * N
    solver = _Solver(sp.csc_matrix(2.0 * np.eye(n)), -2.0 * np.asarray(vhat, dtype=float).reshape(-1, order="F"),
                     sp.csc_matrix(np.asarray(A, dtype=float)), np.full(len(b), -np.inf), np.asarray(b, dtype=float))
    solution = solver.run()
    return None if solution is None else np.reshape(solution, (2, N), order="F")


class _SingleIntegratorQP:
    """rps 2.1's single-integrator certificate QP for any robot count (one _FixedProblem each)."""

    def __init__(self, safety_radius, barrier_gain, magnitude_limit, boundary_points, name):
        self.radius, self.gain, self.name = float(safety_radius), float(barrier_gain), name
        self.boundary = None if boundary_points is None else np.asarray(boundary_points, dtype=float)
        octagon_bounds = np.full(8, magnitude_limit * _COS)
        if self.boundary is None:
            octagon_bounds[0] = magnitude_limit  # rps 2.1 writes the +x row without the cos(pi/8)
        self.directions = OCTAGON if self.boundary is None else np.vstack((WALLS, OCTAGON))
        self.octagon_bounds = octagon_bounds
        self._problems: dict[int, _FixedProblem] = {}

    def __call__(self, dxi, x):
        n = dxi.shape[1]
        if n < 2:
            return dxi
        problem = self._problems.get(n)
        if problem is None:
            problem = self._problems[n] = _FixedProblem(n, 0, len(self.directions), None, np.eye(2))
        first, second = np.triu_indices(n, 1)  # rps's pair order
        e = x[:2, first] - x[:2, second]
        h = e[0] ** 2 + e[1] ** 2 - self.radius ** 2
        norm = 2 * math.sqrt(2) * np.sqrt(e[0] ** 2 + e[1] ** 2)  # of the row [-2e, 2e]
        scale = np.where(norm > 1e-12, 1 / np.where(norm > 1e-12, norm, 1), 1.0)  # same rows, unit length
        pair_rows = np.vstack((-2 * e, 2 * e)) * scale  # (4, P)
        pair_bounds = self.gain * h ** 3 * scale
        per_robot = np.broadcast_to(self.directions, (n, *self.directions.shape))  # (N, K, 2)
        if self.boundary is None:
            robot_bounds = np.broadcast_to(self.octagon_bounds, (n, 8))
        else:
            x_min, x_max, y_min, y_max = self.boundary
            margin = self.radius / 2
            gaps = np.vstack((y_max - margin - x[1, :n], x[1, :n] - y_min - margin,
                              x_max - margin - x[0, :n], x[0, :n] - x_min - margin)).T  # (N, 4)
            robot_bounds = np.hstack((0.4 * self.gain * gaps ** 3, np.broadcast_to(self.octagon_bounds, (n, 8))))
        data = np.concatenate((pair_rows.T.ravel(), per_robot.ravel()))
        upper = np.concatenate((pair_bounds, np.ravel(robot_bounds)))
        u_hat = np.ascontiguousarray(dxi.T, dtype=float).ravel()
        pair_values = np.einsum("kp,kp->p", pair_rows, np.vstack((dxi[:, first], dxi[:, second])))
        robot_values = np.einsum("nkd,dn->nk", per_robot, dxi)
        if np.all(pair_values <= pair_bounds) and np.all(robot_values <= robot_bounds):
            return np.array(dxi, dtype=float)  # every row holds: u_hat is the optimum
        finite = np.all(np.isfinite(upper))
        solution = problem.solve(data, upper, -2.0 * u_hat) if finite else None
        if solution is None and finite:  # cvxopt (feastol 1e-2) answers a barely infeasible QP: so does the slack QP
            solution = problem.solve_with_slack(data, upper, -2.0 * u_hat)
        if solution is None:
            warnings.warn(f"{self.name}: QP failed. Commanding zero velocities.")
            return np.zeros((2, n))
        return solution.reshape(n, 2).T.copy()


def create_si_barrier_certificate(safety_radius=0.15, barrier_gain=100.0, magnitude_limit=0.2):
    """Pairwise collision avoidance for single integrators: f(dxi (2, N), x (2+, N)) -> (2, N)."""
    return _SingleIntegratorQP(safety_radius, barrier_gain, magnitude_limit, None, "create_si_barrier_certificate")


def create_si_barrier_certificate_with_boundary(safety_radius=0.15, barrier_gain=100.0, magnitude_limit=0.2,
                                                boundary_points=None):
    """As create_si_barrier_certificate, plus 4 boundary rows per robot (default [-1.7, 1.7, -1.1, 1.1])."""
    return _SingleIntegratorQP(safety_radius, barrier_gain, magnitude_limit,
                               np.array([-1.7, 1.7, -1.1, 1.1]) if boundary_points is None else boundary_points,
                               "create_si_barrier_certificate_with_boundary")


def _unicycle(si_barrier, projection_distance, name):
    si_uni_dyn, uni_si_states = create_si_to_uni_mapping(projection_distance=projection_distance)
    uni_si_dyn, _ = create_uni_to_si_mapping(projection_distance=projection_distance)

    def barrier_unicycle(dxu, x, obstacles=None):
        n = dxu.shape[1]
        if n < 2:
            return dxu
        xi, dxi = uni_si_states(x), uni_si_dyn(dxu, x)
        if obstacles is not None and obstacles.size > 0:  # rps 2.1: obstacle points as robots told to stand still
            xi, dxi = np.hstack((xi, obstacles)), np.hstack((dxi, np.zeros((2, obstacles.shape[1]))))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            dxi_safe = si_barrier(dxi, xi)
        if any("QP failed" in str(w.message) for w in caught):
            warnings.warn(f"{name}: Safety QP failed. Commanding zero velocities.")
            return np.zeros((2, n))
        return si_uni_dyn(dxi_safe[:, :n], x)

    return barrier_unicycle


def create_uni_barrier_certificate(barrier_gain=100.0, safety_radius=0.15, projection_distance=0.05,
                                   velocity_magnitude_limit=0.2):
    """The si certificate on the projected points at radius R + 2 l: f(dxu (2, N), x (3, N)) -> (2, N)."""
    return _unicycle(create_si_barrier_certificate(safety_radius + 2 * projection_distance, barrier_gain,
                                                   velocity_magnitude_limit),
                     projection_distance, "create_uni_barrier_certificate")


def create_uni_barrier_certificate_with_boundary(safety_radius=0.12, barrier_gain=150.0, projection_distance=0.03,
                                                 velocity_magnitude_limit=0.2, boundary_points=None):
    """As create_uni_barrier_certificate with the arena's boundary rows (default [-1.6, 1.6, -1, 1]) and
    obstacle points: f(dxu (2, N), x (3, N), obstacles=None (2, M)) -> (2, N)."""
    boundary = np.array([-1.6, 1.6, -1.0, 1.0]) if boundary_points is None else boundary_points
    return _unicycle(create_si_barrier_certificate_with_boundary(safety_radius + 2 * projection_distance,
                                                                 barrier_gain, velocity_magnitude_limit, boundary),
                     projection_distance, "create_uni_barrier_certificate_with_boundary")
