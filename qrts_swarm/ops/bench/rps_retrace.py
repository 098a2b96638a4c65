"""The drop-in with rps 2.1's own certificates (its barrier_certificates.py, cvxopt at reltol 1e-2, from
third_party/) in place of OSQP: a diagnosis, not a way to run scripts. A script that retraces its rps 2.1
run here (same iterations and error counts, poses to 1e-6 m) meets rps 2.1 in everything but the
certificate solver, so whatever differs under `qrts-swarm rps` is the solver's rounding.

    python -m qrts_swarm.ops.bench.rps_retrace --seed 1 --record end.json SCRIPT.py
    QRTS_ROUNDING=rounding.json python -m qrts_swarm.ops.bench.rps_retrace ...   # and how far OSQP's answers are

With QRTS_ROUNDING every certificate call (the factories' functions and `_solve_qp`) is also answered by
the drop-in's OSQP certificate on the same input, and the file gets, per function, the calls and the
median / 99th percentile / largest |cvxopt - OSQP| of the answers (m/s, and rad/s for unicycle ones).
Needs cvxopt (the `test` extra); headless and unthrottled, as `qrts-swarm rps --no-figure --fast`.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path

import numpy as np

RPS2_CERTIFICATES = (Path(__file__).resolve().parents[3] / "third_party" / "robotarium_python_simulator-2.1.0" / "rps"
                     / "utilities" / "barrier_certificates.py")
OURS = "qrts_swarm.robotarium.utilities.barrier_certificates"


def use_rps2_certificates() -> None:
    """Answer `rps.utilities.barrier_certificates` (and the charger drive's certificate) with rps 2.1's module."""
    from qrts_swarm.robotarium import robotarium, runner

    finder = runner.RpsFinder(None)
    sys.meta_path.insert(0, finder)  # its `from rps.utilities.transformations import ...` gets the drop-in's
    try:
        spec = importlib.util.spec_from_file_location(OURS, RPS2_CERTIFICATES)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.meta_path.remove(finder)
    sys.modules[OURS] = module
    robotarium.create_uni_barrier_certificate = module.create_uni_barrier_certificate


def measure_rounding(module) -> dict[str, list[float]]:
    """Wrap rps 2.1's certificate functions in module so each call is also answered by the drop-in's OSQP
    one (whose answer is dropped: the run stays rps 2.1's); returns the |difference| per call, per name."""
    import qrts_swarm.robotarium.robotarium as robotarium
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
    robotarium.create_uni_barrier_certificate = module.create_uni_barrier_certificate
    return differences


def rounding_summary(differences: dict[str, list[float]]) -> dict:
    return {name: {"calls": len(gaps), "median": float(np.nanmedian(gaps)), "p99": float(np.nanpercentile(gaps, 99)),
                   "max": float(np.nanmax(gaps))} for name, gaps in differences.items()}


def main() -> None:
    from qrts_swarm.ops.bench.rps_reference import parse_arguments
    from qrts_swarm.robotarium.runner import end_state, run_script

    options = parse_arguments()

    use_rps2_certificates()
    rounding = os.environ.get("QRTS_ROUNDING")
    differences = measure_rounding(sys.modules[OURS]) if rounding else None
    try:
        run_script(Path(options.script), options.args, seed=options.seed, figure=False, real_time=False)
    finally:
        Path(options.record).write_text(json.dumps(end_state()))
        if rounding:
            Path(rounding).write_text(json.dumps(rounding_summary(differences), indent=1))


if __name__ == "__main__":
    main()
