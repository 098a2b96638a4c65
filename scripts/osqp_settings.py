"""Do other OSQP settings solve the training's certificate QPs faster? (docs/performance.md)

Records every QP the robust certificate solves in an 8-agent training run, then re-solves the
same sequence (warm-started, as in training) under each setting and prints the time per solve,
the median ADMM iterations and the largest distance from a tight reference solution.

    python scripts/osqp_settings.py --ticks 3000
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from qrts_swarm.core import certificates
from qrts_swarm.core.config import Config
from qrts_swarm.engine.train import train

SETTINGS = {
    "ours (certificates.OSQP_SETTINGS)": {},
    "check_termination 5": dict(check_termination=5),
    "polish_refine_iter 1": dict(polish_refine_iter=1),
    "scaling 3": dict(scaling=3),
    "rho 1.0": dict(rho=1.0),
    "rho 0.01": dict(rho=0.01),
    "adaptive_rho off": dict(adaptive_rho=False),
    "eps 1e-4": dict(eps_abs=1e-4, eps_rel=1e-4),
}
REFERENCE = dict(eps_abs=1e-9, eps_rel=1e-9, polishing=False)


def record(ticks: int, seed: int) -> list[tuple]:
    """(problem, data, upper, q) of every QP the certificate solved in a training run."""
    recorded = []
    solve = certificates._FixedProblem.solve

    def spy(problem, data, upper, q):
        recorded.append((problem, data.copy(), upper.copy(), q.copy()))
        return solve(problem, data, upper, q)

    certificates._FixedProblem.solve = spy
    try:
        train(Config(agents=8, episodes=1, iterations=ticks, seed=seed))
    finally:
        certificates._FixedProblem.solve = solve
    return recorded


def replay(recorded: list[tuple], settings: dict) -> tuple[float, float, list]:
    """(us per solve, median iterations, solutions) of the recorded QPs on a fresh solver with settings."""
    first = recorded[0][0]
    saved = dict(certificates.OSQP_SETTINGS)
    certificates.OSQP_SETTINGS.update(settings)
    try:
        problem = certificates._FixedProblem(first.n_vars // 2, 0, 4, first.box_limit, first.hessian_block / 2)
        problem.solve(*recorded[0][1:])  # the solver is set up (with these settings) on the first call
    finally:
        certificates.OSQP_SETTINGS.clear()
        certificates.OSQP_SETTINGS.update(saved)
    solutions, iterations = [], []
    start = time.perf_counter()
    for _, data, upper, q in recorded:
        solutions.append(problem.solve(data, upper, q))
        iterations.append(problem.solver._solver.info.iter)
    return (time.perf_counter() - start) / len(recorded) * 1e6, float(np.median(iterations)), solutions


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=3000, help="training ticks to record (default 3000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3, help="replays per setting; the median is printed")
    args = parser.parse_args(argv)
    if args.ticks < 10 or args.repeats < 1:
        parser.error("--ticks must be >= 10 and --repeats >= 1")
    recorded = record(args.ticks, args.seed)
    if not recorded:
        print("no QP was solved in this run: try more --ticks", file=sys.stderr)
        return 1
    reference = replay(recorded, REFERENCE)[2]
    print(f"{len(recorded)} QPs of {recorded[0][0].n_rows} rows from {args.ticks} ticks")
    for name, settings in SETTINGS.items():
        runs = [replay(recorded, settings) for _ in range(args.repeats)]
        us = sorted(run[0] for run in runs)[len(runs) // 2]
        iterations, solutions = runs[0][1], runs[0][2]
        failed = sum(s is None for s in solutions)
        error = max((np.abs(s - r).max() for s, r in zip(solutions, reference) if s is not None and r is not None),
                    default=float("nan"))
        print(f"{name:36s} {us:6.1f} us per update + solve   median iterations {iterations:5.0f}   "
              f"max |x - reference| {error:.1e}   unsolved {failed}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
