"""Run an unmodified rps script on the drop-in: `rps.*` imports resolve to qrts_swarm.robotarium.*.

    run_script(Path("go_to_point_si.py"), args=[], seed=1, figure=False, real_time=False, certificates="osqp")
    end_state()   # the last Robotarium's poses, iterations, errors

A meta-path finder answers every `rps` and `rps.X` import with this package's module of the same
path (rps.robotarium -> qrts_swarm.robotarium.robotarium, rps.utilities.graph -> ...utilities.graph):
every module of rps 2.1's package has one. `certificates="rps"` answers rps.utilities.barrier_certificates,
.transformations, .controllers and .sensors with rps 2.1's own code (qrts_swarm.robotarium.rps21: cvxopt, its loops)
and gives the Robotarium (its charger drive, its step) the same, so a run computes what rps 2.1 computes.
A module rps 2.1 does not have is loaded from the script's own rps tree when the script lives in one
(a user's addition to a clone); else the import fails naming the module.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import random
import runpy
import sys
from pathlib import Path

import numpy as np

PACKAGE = "qrts_swarm.robotarium"
# what answers these rps modules under --certificates rps: rps 2.1's own code (the drop-in's is vectorised,
# an ulp from it, and a certificate can grow an ulp to millimetres: rps21/__init__.py)
RPS21 = {f"rps.utilities.{name}": f"{PACKAGE}.rps21.{name}"
         for name in ("barrier_certificates", "transformations", "controllers", "sensors")}


class NotOffered(ImportError):
    """An rps module the drop-in does not provide (and the script's rps tree does not either), or a
    certificate module whose solver is not installed: a usage error, one line."""


class _Alias(importlib.abc.Loader):
    def __init__(self, target: str):
        self.target = target

    def create_module(self, spec):
        return importlib.import_module(self.target)

    def exec_module(self, module):
        pass  # the target module ran when it was imported


class RpsFinder(importlib.abc.MetaPathFinder):
    """`rps[.X]` -> qrts_swarm.robotarium[.X]; else the file under rps_root (the script's rps tree), if any."""

    def __init__(self, rps_root: Path | None, certificates: str = "osqp"):
        self.rps_root = rps_root
        self.answers = RPS21 if certificates == "rps" else {}

    def find_spec(self, fullname, path=None, target=None):
        if fullname != "rps" and not fullname.startswith("rps."):
            return None
        ours = self.answers.get(fullname, PACKAGE + fullname[3:])
        if _offered(ours):
            spec = importlib.util.spec_from_loader(fullname, _Alias(ours), is_package=hasattr(
                importlib.import_module(ours), "__path__"))
            return spec
        if self.rps_root is not None:
            base = self.rps_root.joinpath(*fullname.split(".")[1:])
            if (base / "__init__.py").exists():
                return importlib.util.spec_from_file_location(fullname, base / "__init__.py",
                                                              submodule_search_locations=[str(base)])
            if base.with_suffix(".py").exists():
                return importlib.util.spec_from_file_location(fullname, base.with_suffix(".py"))
        raise NotOffered(f"{fullname} is not a module of rps 2.1, so the qrts-swarm drop-in (qrts_swarm.robotarium) "
                         f"does not offer it")


def _offered(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except ModuleNotFoundError:  # a parent is not ours either
        return False


def _rps_root(script: Path) -> Path | None:
    """The `rps` folder the script lives in (rps 2.1's examples do), or None."""
    for parent in script.resolve().parents:
        if parent.name == "rps":
            return parent
    return None


def use_certificates(name: str):
    """Give the Robotarium (charger drive, step) `name`'s numerical code: "osqp", the drop-in's, or "rps",
    rps 2.1's own (NotOffered if cvxopt is missing); returns the certificate module."""
    from qrts_swarm.core.dynamics import unicycle_step
    from qrts_swarm.robotarium.robotarium import Robotarium
    from qrts_swarm.robotarium.utilities import barrier_certificates, controllers, sensors

    if name == "osqp":
        Robotarium.CERTIFICATES, Robotarium.CONTROLLERS, Robotarium.SENSORS = barrier_certificates, controllers, sensors
        Robotarium.EULER_STEP = staticmethod(unicycle_step)
        return barrier_certificates
    try:
        from qrts_swarm.robotarium import rps21
        from qrts_swarm.robotarium.rps21 import barrier_certificates as rps_certificates
    except ModuleNotFoundError as exc:
        if exc.name != "cvxopt":
            raise
        raise NotOffered("--certificates rps runs rps 2.1's own certificate code, which needs cvxopt: "
                         "pip install cvxopt (or pip install 'qrts-swarm[rps]')") from exc
    from qrts_swarm.robotarium.rps21 import controllers as rps_controllers, sensors as rps_sensors

    Robotarium.CERTIFICATES, Robotarium.CONTROLLERS, Robotarium.SENSORS = rps_certificates, rps_controllers, rps_sensors
    Robotarium.EULER_STEP = staticmethod(rps21.euler_step)
    return rps_certificates


def end_state() -> dict:
    """The last Robotarium's final poses, iteration count and error counts (for --record)."""
    from qrts_swarm.robotarium.robotarium_abc import ARobotarium

    r = ARobotarium.last_created
    if r is None:
        return {"poses": None, "iterations": 0, "drive_iterations": 0, "errors": {}}
    return {"poses": np.asarray(r._poses).tolist(), "iterations": int(getattr(r, "_iteration", 0)),
            "drive_iterations": int(getattr(r, "drive_iterations", 0)),
            "errors": {k: int(v) for k, v in getattr(r, "_errors", {}).items()}}


def _no_idle_redraw(canvas, *args, **kwargs):
    """Headless: no window shows an idle redraw (scripts' per-step figures cost minutes); savefig still renders."""


def run_script(script: Path, args: list[str], seed: int | None, figure: bool, real_time: bool,
               certificates: str = "osqp") -> None:
    """Run script as __main__ with the rps imports redirected; figure False: Agg, every figure built but never
    redrawn (the Robotarium's nor the script's draw_idle; savefig renders);
    real_time False: no throttle; seed: Python's random and numpy's global generator seeded first;
    certificates: "osqp" (the drop-in's) or "rps" (rps 2.1's cvxopt code; NotOffered if cvxopt is missing)."""
    if not figure:
        import matplotlib
        from matplotlib.backend_bases import FigureCanvasBase

        matplotlib.use("Agg")
        FigureCanvasBase.draw_idle = _no_idle_redraw
    from qrts_swarm.robotarium.robotarium import Robotarium

    Robotarium.REDRAW, Robotarium.REAL_TIME = figure, real_time
    use_certificates(certificates)
    for name in [m for m in sys.modules if m == "rps" or m.startswith("rps.")]:
        del sys.modules[name]  # an installed rps (the PyPI one) must not answer
    sys.meta_path.insert(0, RpsFinder(_rps_root(script), certificates))
    if seed is not None:
        random.seed(seed)
        np.random.seed(seed)
    sys.argv = [str(script), *args]
    sys.path.insert(0, str(script.resolve().parent))
    runpy.run_path(str(script), run_name="__main__")
