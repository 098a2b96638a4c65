"""Run an rps script under the real rps (2.1) as `qrts-swarm rps` runs it on the drop-in: the same seed,
headless and unthrottled, and the same end-state record. Standalone (stdlib, numpy, rps): it runs
in the rps 2.1 environment, where qrts_swarm is not installed.

    .venv-rps2/bin/python qrts_swarm/ops/bench/rps_reference.py --seed 1 --record end.json SCRIPT.py

Headless here is what --no-figure does on the drop-in: Agg, the figures built, the per-step redraws
(ARobotarium._draw_robots, every canvas's draw_idle) skipped; unthrottled: sim_in_real_time=False.
"""

import argparse
import json
import random
import runpy
import sys

import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402
from matplotlib.backend_bases import FigureCanvasBase  # noqa: E402

created = []


def parse_arguments():
    """--seed S --record FILE SCRIPT [ARGS]: this runner's and rps_retrace.py's command line."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--record", required=True)
    parser.add_argument("script")
    parser.add_argument("args", nargs=argparse.REMAINDER)
    return parser.parse_args()


def main():
    import rps.robotarium  # here, not at the top: rps_retrace.py imports parse_arguments without rps 2.1
    import rps.robotarium_abc

    options = parse_arguments()
    robotarium_init = rps.robotarium.Robotarium.__init__

    def init(self, **kwargs):
        created.append(self)
        robotarium_init(self, **{**kwargs, "sim_in_real_time": False})
        self.drive_iterations = self._iteration  # the charger drive's steps (its __init__ runs the drive)

    rps.robotarium.Robotarium.__init__ = init
    rps.robotarium_abc.ARobotarium._draw_robots = lambda self: None
    FigureCanvasBase.draw_idle = lambda canvas, *args, **kwargs: None  # as runner.py: no idle redraws headless
    random.seed(options.seed)
    np.random.seed(options.seed)
    sys.argv = [options.script, *options.args]
    try:
        runpy.run_path(options.script, run_name="__main__")
    finally:
        r = created[-1] if created else None
        state = {"poses": None if r is None else np.asarray(r._poses).tolist(),
                 "iterations": 0 if r is None else int(r._iteration),
                 "drive_iterations": 0 if r is None else int(getattr(r, "drive_iterations", 0)),
                 "errors": {} if r is None else {k: int(v) for k, v in r._errors.items()}}
        with open(options.record, "w") as out:
            json.dump(state, out)


if __name__ == "__main__":
    main()
