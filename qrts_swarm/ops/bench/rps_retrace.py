"""The drop-in with rps 2.1's own certificates (its barrier_certificates.py, cvxopt at reltol 1e-2, from
third_party/) in place of OSQP: a diagnosis, not a way to run scripts. A script that retraces its rps 2.1
run here (same iterations and error counts, poses to 1e-6 m) meets rps 2.1 in everything but the
certificate solver, so whatever differs under `qrts-swarm rps` is the solver's rounding.

    python -m qrts_swarm.ops.bench.rps_retrace --seed 1 --record end.json SCRIPT.py

Needs cvxopt (the `test` extra); headless and unthrottled, as `qrts-swarm rps --no-figure --fast`.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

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


def main() -> None:
    from qrts_swarm.ops.bench.rps_reference import parse_arguments
    from qrts_swarm.robotarium.runner import end_state, run_script

    options = parse_arguments()

    use_rps2_certificates()
    try:
        run_script(Path(options.script), options.args, seed=options.seed, figure=False, real_time=False)
    finally:
        Path(options.record).write_text(json.dumps(end_state()))


if __name__ == "__main__":
    main()
