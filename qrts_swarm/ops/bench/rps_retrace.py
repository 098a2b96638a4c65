"""How far the drop-in's OSQP certificates answer from rps 2.1's own cvxopt ones, on rps 2.1's trajectory: a
diagnosis. The script runs as `qrts-swarm rps --no-figure --fast --certificates rps` runs it (rps 2.1's
certificate code, so it retraces rps 2.1), and with QRTS_ROUNDING every certificate call (the factories'
functions and `_solve_qp`) is also answered by the drop-in's OSQP certificate on the same input; the file
gets, per function, the calls and the median / 99th percentile / largest |cvxopt - OSQP| of the answers
(m/s, and rad/s for unicycle ones).

    QRTS_ROUNDING=rounding.json python -m qrts_swarm.ops.bench.rps_retrace --seed 1 --record end.json SCRIPT.py

Needs cvxopt (the `rps` or `test` extra).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np


def measure_rounding(module) -> dict[str, list[float]]:
    """Wrap rps 2.1's certificate functions in module (in place, so the charger drive's too) so each call is also
    answered by the drop-in's OSQP one (whose answer is dropped: the run stays rps 2.1's); returns the
    |difference| per call, per name."""
    import qrts_swarm.robotarium.utilities.barrier_certificates as ours

    differences: dict[str, list[float]] = {}

    def beside(name, theirs, mine):
        def answer(*args, **kwargs):
            answered, osqp = theirs(*args, **kwargs), mine(*args, **kwargs)
            gap = np.nan if answered is None or osqp is None else float(np.max(np.abs(answered - osqp)))
            differences.setdefault(name, []).append(gap)
            return answered
        return answer

    for name in [n for n in dir(module) if n.startswith("create_") and "barrier" in n]:
        def factory(*args, _name=name, **kwargs):
            return beside(_name, getattr(module, "_rps_" + _name)(*args, **kwargs), getattr(ours, _name)(*args, **kwargs))
        setattr(module, "_rps_" + name, getattr(module, name))
        setattr(module, name, factory)
    module._solve_qp = beside("_solve_qp", module._solve_qp, ours._solve_qp)
    return differences


def rounding_summary(differences: dict[str, list[float]]) -> dict:
    return {name: {"calls": len(gaps), "median": float(np.nanmedian(gaps)), "p99": float(np.nanpercentile(gaps, 99)),
                   "max": float(np.nanmax(gaps))} for name, gaps in differences.items()}


def main() -> None:
    from qrts_swarm.ops.bench.rps_reference import parse_arguments
    from qrts_swarm.robotarium.runner import end_state, run_script, use_certificates

    options = parse_arguments()
    rounding = os.environ.get("QRTS_ROUNDING")
    differences = measure_rounding(use_certificates("rps")) if rounding else None
    try:
        run_script(Path(options.script), options.args, seed=options.seed, figure=False, real_time=False,
                   certificates="rps")
    finally:
        Path(options.record).write_text(json.dumps(end_state()))
        if rounding:
            Path(rounding).write_text(json.dumps(rounding_summary(differences), indent=1))


if __name__ == "__main__":
    main()
