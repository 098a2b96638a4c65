"""Benchmarks: our hot paths beside the Robotarium simulator (rps) on the same inputs, as JSON.

    report = run_benchmarks(quick=True, only=["certificate"])   # one dict, json.dumps-able
    qrts-swarm bench --json --quick --only certificate          # the same from the CLI

Every figure is the median of repeated runs with its min and max. Where rps does the same job,
ours and theirs run interleaved (ours, theirs, ours, theirs, ...) so machine noise hits both,
and `ratio` = theirs median / ours median (> 1: ours is faster).

Adding a benchmark: decorate `def bench_x(quick: bool) -> dict` with @benchmark("x"). The result
holds "cases", a list of dicts, each with the figures as {"median", "min", "max"} dicts. The
distributed lockstep ("bus": ticks/s, bytes per tick, process memory) registers here, from the
module that builds the distributed nodes.
"""

from __future__ import annotations

import contextlib
import io
import os
import platform
import statistics
import time
from typing import Callable

import numpy as np

from qrts_swarm.core.config import Config

# name -> function(quick) -> result dict; the order of registration is the order of the report
REGISTRY: dict[str, Callable[[bool], dict]] = {}


def benchmark(name: str):
    """Register `function(quick: bool) -> dict` as benchmark `name`."""
    def register(function):
        REGISTRY[name] = function
        return function
    return register


def summary(samples: list[float]) -> dict:
    """{"median", "min", "max", "n"} of the samples."""
    return {"median": statistics.median(samples), "min": min(samples), "max": max(samples), "n": len(samples)}


def interleaved(ours: Callable[[], float], theirs: Callable[[], float], repeats: int) -> tuple[list, list]:
    """Alternate ours() and theirs() `repeats` times (each returns one figure, e.g. seconds per call)."""
    ours_samples, theirs_samples = [], []
    for _ in range(repeats):
        ours_samples.append(ours())
        theirs_samples.append(theirs())
    return ours_samples, theirs_samples


def compared(ours_samples: list[float], theirs_samples: list[float], unit: str) -> dict:
    """Ours and theirs side by side; ratio = theirs median / ours median (a time: > 1 means ours is faster)."""
    ours, theirs = summary(ours_samples), summary(theirs_samples)
    return {"unit": unit, "ours": ours, "theirs": theirs, "ratio": theirs["median"] / ours["median"]}


def per_call(function: Callable[[], object], calls: int) -> Callable[[], float]:
    """A sampler: the mean wall time of `calls` calls of function, in microseconds."""
    def sample() -> float:
        start = time.perf_counter()
        for _ in range(calls):
            function()
        return (time.perf_counter() - start) / calls * 1e6
    return sample


def machine_info() -> dict:
    """Where the figures come from: core count, CPU model and the versions that matter."""
    import osqp
    info = {"nproc": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
            "cpu": _cpu_model(), "python": platform.python_version(), "numpy": np.__version__,
            "osqp": osqp.__version__}
    for module in ("cvxopt", "scipy"):
        try:
            info[module] = __import__(module).__version__
        except ImportError:
            info[module] = None
    return info


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


# ---------------------------------------------------------------------------------------------
# The benchmarks

ROBOT_COUNTS = (4, 8, 20, 50)


def _rps_certificate(n_robots: int):
    from rps.utilities.barrier_certificates import \
        create_unicycle_differential_drive_barrier_certificate_with_boundary
    return create_unicycle_differential_drive_barrier_certificate_with_boundary(max_num_robots=max(30, n_robots))


@benchmark("world_step")
def bench_world_step(quick: bool) -> dict:
    """One world step (dynamics, 4 sensor rays per robot, robust certificate with boundary) beside
    rps's Robotarium.step + its certificate, both from the same poses with the same random actions."""
    from rps.robotarium import Robotarium

    from qrts_swarm.core.streams import world_rng
    from qrts_swarm.core.world import World

    steps, repeats = (20, 3) if quick else (100, 7)
    cases = []
    for n in ROBOT_COUNTS:
        cfg = Config(agents=n)
        world = World(cfg, n, world_rng(0))
        world.reset()
        actions = np.random.default_rng(n).integers(0, 3, size=(steps, n))
        velocities = world._action_velocities
        with contextlib.redirect_stdout(io.StringIO()):  # rps prints a banner
            robotarium = Robotarium(number_of_robots=n, show_figure=False, initial_conditions=world.poses.copy(),
                                    sim_in_real_time=False)
        rps_certificate = _rps_certificate(n)

        def ours():
            for a in actions:
                world.step(a)

        def theirs():
            for a in actions:
                x = robotarium.get_poses()
                robotarium.set_velocities(np.arange(n), rps_certificate(velocities[:, a], x))
                robotarium.step()

        ours_us, theirs_us = interleaved(per_call(ours, 1), per_call(theirs, 1), repeats)
        case = compared([t / steps for t in ours_us], [t / steps for t in theirs_us], "us per step")
        case.update(robots=n, certificate_outcomes=world.avoidance.stats.to_dict())
        cases.append(case)
    return {"description": "one world step, ours: World.step; theirs: rps Robotarium.step + "
                           "create_unicycle_differential_drive_barrier_certificate_with_boundary",
            "note": "rps has no range sensors: our step also casts 4 rays per robot and classifies "
                    "inside/nearby, theirs does not; no sensor comparison is made",
            "cases": cases}


# 0.35 m: every pair of neighbours and the boundary interact, and the QP stays feasible (at 0.3 m
# the robust certificate is infeasible for 20+ robots, DESIGN.md §2, and the slack QP is timed instead)
GRID_SPACING = 0.35


def certificate_inputs(n: int, count: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """`count` (nominal (2, n), poses (3, n)) with constraints active: robots on a jittered grid
    GRID_SPACING apart around the arena centre, random headings, driving ahead."""
    rng = np.random.default_rng(seed)
    cols = int(np.ceil(np.sqrt(n * 1.6)))
    rows = int(np.ceil(n / cols))
    gx, gy = np.meshgrid(GRID_SPACING * (np.arange(cols) - (cols - 1) / 2),
                         GRID_SPACING * (np.arange(rows) - (rows - 1) / 2))
    grid = np.vstack((gx.ravel(), gy.ravel()))[:, :n]
    inputs = []
    for _ in range(count):
        poses = np.vstack((grid + rng.uniform(-0.03, 0.03, grid.shape), rng.uniform(-np.pi, np.pi, n)))
        nominal = np.vstack((np.full(n, 0.15), rng.uniform(-1.0, 1.0, n)))
        inputs.append((nominal, poses))
    return inputs


@benchmark("certificate")
def bench_certificate(quick: bool) -> dict:
    """The robust certificate alone: our OSQP (warm, reused per robot count) beside rps's cvxopt."""
    from qrts_swarm.core.certificates import create_unicycle_differential_drive_barrier_certificate_with_boundary

    calls, repeats = (10, 3) if quick else (40, 7)
    cases = []
    for n in ROBOT_COUNTS:
        inputs = certificate_inputs(n, calls, seed=n)
        ours_certificate = create_unicycle_differential_drive_barrier_certificate_with_boundary()
        rps_certificate = _rps_certificate(n)
        ours_certificate(*inputs[0])  # set up and warm the solver for this robot count
        cycle = {"ours": 0, "theirs": 0}

        def call(certificate, key):
            def one():
                nominal, poses = inputs[cycle[key] % calls]
                cycle[key] += 1
                return certificate(nominal, poses)
            return one

        ours_us, theirs_us = interleaved(per_call(call(ours_certificate, "ours"), calls),
                                         per_call(call(rps_certificate, "theirs"), calls), repeats)
        case = compared(ours_us, theirs_us, "us per call")
        case.update(robots=n, outcomes=ours_certificate.stats.to_dict())
        cases.append(case)
    return {"description": "create_unicycle_differential_drive_barrier_certificate_with_boundary, "
                           "ours (OSQP, warm) vs rps (cvxopt), same poses and nominal velocities, "
                           f"robots on a grid {GRID_SPACING} m apart (constraints active)",
            "cases": cases}


@benchmark("train")
def bench_train(quick: bool) -> dict:
    """In-process training throughput (qrts_swarm.engine.train.train), 1 episode."""
    from qrts_swarm.engine.train import train

    iterations, repeats = (1000, 3) if quick else (5000, 3)
    cases = []
    for agents in (1, 4, 8):
        ticks_per_s = []
        for _ in range(repeats):
            result = train(Config(agents=agents, episodes=1, iterations=iterations))
            ticks_per_s.append(result.ticks / result.wall_s)
        cases.append({"agents": agents, "iterations": iterations, "ticks_per_s": summary(ticks_per_s),
                      "agent_iterations_per_s": summary([agents * t for t in ticks_per_s])})
    return {"description": "train(Config(agents=A, episodes=1, iterations=I)): ticks/s and agent-iterations/s",
            "cases": cases}


def run_benchmarks(quick: bool = False, only: list[str] | None = None,
                   progress: Callable[[str], None] | None = None) -> dict:
    """Run the selected benchmarks (all by default): {"machine", "quick", "benchmarks": {name: result}}."""
    names = list(REGISTRY) if not only else list(only)
    unknown = [name for name in names if name not in REGISTRY]
    if unknown:
        raise KeyError(f"unknown benchmark(s) {unknown}; known: {list(REGISTRY)}")
    report = {"schema": 1, "machine": machine_info(), "quick": quick, "benchmarks": {}}
    for name in names:
        if progress is not None:
            progress(name)
        start = time.perf_counter()
        result = REGISTRY[name](quick)
        result["wall_s"] = time.perf_counter() - start
        report["benchmarks"][name] = result
    return report


def _outcomes(case: dict) -> str:
    outcomes = case.get("outcomes") or case.get("certificate_outcomes") or {}
    return " ".join(f"{k}={v}" for k, v in outcomes.items() if v and k != "calls")


def format_report(report: dict) -> str:
    """A plain-text table of a report (for humans; scripts read the JSON)."""
    m = report["machine"]
    lines = [f"machine: {m['nproc']} cores, {m['cpu']}; python {m['python']}, numpy {m['numpy']}, "
             f"osqp {m['osqp']}, cvxopt {m['cvxopt']}" + (" (quick)" if report["quick"] else "")]
    for name, result in report["benchmarks"].items():
        lines.append(f"\n{name}: {result['description']}")
        if "note" in result:
            lines.append(f"  note: {result['note']}")
        for case in result["cases"]:
            if "ratio" in case:
                o, t = case["ours"], case["theirs"]
                lines.append(f"  N={case['robots']:>3}  ours {o['median']:9.1f} [{o['min']:.1f}-{o['max']:.1f}]  "
                             f"rps {t['median']:9.1f} [{t['min']:.1f}-{t['max']:.1f}] {case['unit']}  "
                             f"ratio {case['ratio']:.1f}x  {_outcomes(case)}")
            else:
                s = case["ticks_per_s"]
                lines.append(f"  agents={case['agents']}  {s['median']:8.0f} ticks/s [{s['min']:.0f}-{s['max']:.0f}]  "
                             f"{case['agent_iterations_per_s']['median']:8.0f} agent-iterations/s")
    return "\n".join(lines)
