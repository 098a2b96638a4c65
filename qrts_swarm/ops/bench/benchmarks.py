"""Benchmarks: our hot paths beside the Robotarium simulator (rps) on the same inputs, as JSON.

    report = run_benchmarks(quick=True, only=["certificate"])   # one dict, json.dumps-able
    qrts-swarm bench --json --quick --only certificate          # the same from the CLI

Every figure is the median of repeated runs with its min and max. Where rps does the same job,
ours and theirs run interleaved (ours, theirs, ours, theirs, ...) so machine noise hits both,
and `ratio` = theirs median / ours median (> 1: ours is faster).

Adding a benchmark: decorate `def bench_x(quick: bool) -> dict` with @benchmark("x"). The result
holds "cases", a list of dicts, each with the figures as {"median", "min", "max"} dicts. Every
benchmark is in this module, the distributed ones too: bus_lockstep, bus_bytes and bus_memory run
`qrts-swarm run --engine bus` in a subprocess and read its summary.json (ticks/s from the world's
own clock, which starts at the first tick, so process start-up is excluded) and the processes'
VmHWM from /proc.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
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


# 0.35 m: every pair of neighbours and the boundary interact, and the QP stays feasible (at 0.3 m the
# robust certificate is infeasible for 20+ robots, docs/design.md "Barrier certificates", and the
# slack QP would be timed instead)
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


SCALE_CASES = ((8, 1), (16, 2), (64, 8), (256, 32))  # (robots, sites): 8 robots per arena
SCALE_GOALS = {64: 8.5, 256: 34.0}  # issue "swarms past the paper": at most this many times the 8-robot tick
BUS_SCALE_AGENTS = (8, 16, 32, 64)  # on the bus, 8 agents per site (--quick: the first two)
BUS_SCALE_GOAL = 1.25  # CPU per agent-tick at 64 agents: at most this many times the 8-agent figure
BUS_SCALE_TICKS_PER_S = 30.0  # 64 agents on 8 sites: the Robotarium's real time (33 ms a step)
BUS_SCALE_AGENT_MIB = 60.0  # each agent process at most


@benchmark("scale")
def bench_scale(quick: bool) -> dict:
    """In-process tick at 8 robots per site as the swarm grows, beside the 8-robot, 1-site tick (interleaved)."""
    from qrts_swarm.engine.train import train

    iterations, repeats = (100, 3) if quick else (500, 5)
    cases = []
    for aggregation in ("coordinator", "p2p"):
        configs = [Config(agents=n, sites=k, episodes=1, iterations=iterations, aggregation=aggregation)
                   for n, k in SCALE_CASES]
        train(configs[0].replace(iterations=10))  # compiled kernels loaded before the first timing
        samples: list[list[float]] = [[] for _ in configs]
        for _ in range(repeats):
            for cfg, times in zip(configs, samples):
                times.append(1e3 * train(cfg).wall_s / iterations)
        base = statistics.median(samples[0])
        for cfg, times in zip(configs, samples):
            ratio = statistics.median(times) / base
            goal = SCALE_GOALS.get(cfg.agents)
            cases.append({"aggregation": aggregation, "robots": cfg.agents, "sites": cfg.sites,
                          "ms_per_tick": summary(times), "ratio_to_8": ratio, "goal_ratio": goal,
                          "met": None if goal is None else ratio <= goal})
    return {"description": "train(Config(agents=N, sites=N/8)): ms per tick, and its ratio to 8 robots on 1 site; "
                           "bus: `run --engine bus --sites N/8 --staleness 1`, CPU per agent-tick (the main-loop CPU of "
                           "every world, coordinator and agent, plus the router's over the world's loop, / agents / ticks), its "
                           "ratio to 8 agents, ticks/s and agent memory",
            "cases": cases, "bus_cases": _bus_scale(quick)}


def _bus_scale(quick: bool) -> list[dict]:
    """The bus side of `scale`: one run per size and mode, the sizes one after the other (a run of 64 processes
    takes the 2 cores for minutes; the CPU figures are per agent-tick, which the machine's load moves little)."""
    iterations, sizes = (100, BUS_SCALE_AGENTS[:2]) if quick else (500, BUS_SCALE_AGENTS)
    cases = []
    for aggregation in BUS_AGGREGATIONS:
        base = None
        for agents in sizes:
            try:
                run, peaks = bus_run(agents, aggregation, iterations, staleness=1, sites=agents // 8)
            except RuntimeError as exc:  # a size this machine cannot run is a result too: said, not hidden
                cases.append({"aggregation": aggregation, "agents": agents, "sites": agents // 8, "staleness": 1,
                              "iterations": iterations, "error": str(exc)[:600]})
                continue
            cpu = cpu_ms_per_tick(run)
            if "router_cpu_s" in run:  # every process's CPU: above MESH_UP_TO processes the router carries every message
                cpu["router"] = round(1000 * run["router_cpu_s"] / max(1, run["iterations"]), 3)
                cpu["total"] = round(cpu["total"] + cpu["router"], 3)
            per_agent_tick = cpu["total"] / agents  # the world(s), the coordinator, the agents and the router
            base = per_agent_tick if base is None else base
            agent_mib = [kb / 1024 for name, kb in peaks.items() if name.startswith("a") and name[1:].isdigit()]
            case = {"aggregation": aggregation, "agents": agents, "sites": agents // 8, "staleness": 1,
                    "iterations": iterations, "ticks_per_s": run["ticks_per_s"],
                    "cpu_ms_per_agent_tick": round(per_agent_tick, 3), "cpu_ratio_to_8": round(per_agent_tick / base, 3),
                    "cpu_ms_per_tick_by_role": cpu, "agent_mib_max": round(max(agent_mib), 1) if agent_mib else None,
                    "deadline_misses": run.get("deadline_misses")}
            if agents == 64:
                case["goals"] = {
                    "cpu_ratio_to_8": {"goal": BUS_SCALE_GOAL, "met": case["cpu_ratio_to_8"] <= BUS_SCALE_GOAL},
                    "ticks_per_s": {"goal": BUS_SCALE_TICKS_PER_S, "met": run["ticks_per_s"] >= BUS_SCALE_TICKS_PER_S},
                    "agent_mib_max": {"goal": BUS_SCALE_AGENT_MIB, "met": bool(agent_mib) and max(agent_mib) <= BUS_SCALE_AGENT_MIB}}
            cases.append(case)
    return cases


# phase -> (module, class, method) timed around each call; inclusive times (step holds avoidance and observe)
TICK_PHASES = {
    "learner observe (state, reward, eq. 2)": ("qrts_swarm.core.learner", "Learners", "observe"),
    "swarm table update (eq. 3)": ("qrts_swarm.engine.swarm_views", "CoordinatorViews", "update"),
    "learner decide (epsilon-greedy on Q')": ("qrts_swarm.core.learner", "Learners", "decide"),
    "world step": ("qrts_swarm.core.world", "World", "step"),
    "  world observe (rays, inside, nearby)": ("qrts_swarm.core.world", "World", "observe"),
    "  avoidance + robust certificate": ("qrts_swarm.core.avoidance", "CollisionAvoidance", "__call__"),
    "    OSQP update (matrix refactorisation)": ("qrts_swarm.core.certificates", "_Solver", "update"),
    "    OSQP solve (ADMM + polish)": ("qrts_swarm.core.certificates", "_Solver", "run"),
}


@benchmark("tick_breakdown")
def bench_tick_breakdown(quick: bool) -> dict:
    """Where one in-process 8-agent tick's time goes: the wall time of each phase, timed around every
    call train() makes (perf_counter_ns; the timer's own cost is inside each phase); us per tick."""
    import importlib

    from qrts_swarm.engine.train import train

    iterations, repeats = (500, 1) if quick else (3000, 3)
    totals: dict[str, list[float]] = {phase: [] for phase in TICK_PHASES}
    totals["  rest of the step (wheel clip, violation counts, Euler)"], totals["tick (train wall time)"] = [], []
    originals = []
    spent = dict.fromkeys(TICK_PHASES, 0)

    def timed(phase, method):
        def call(*args, **kwargs):
            start = time.perf_counter_ns()
            try:
                return method(*args, **kwargs)
            finally:
                spent[phase] += time.perf_counter_ns() - start
        return call

    train(Config(agents=8, episodes=1, iterations=50))  # warm: compiled kernels loaded, solvers set up
    try:
        for phase, (module, cls, name) in TICK_PHASES.items():
            owner = getattr(importlib.import_module(module), cls)
            originals.append((owner, name, getattr(owner, name)))
            setattr(owner, name, timed(phase, getattr(owner, name)))
        for seed in range(repeats):
            spent.update(dict.fromkeys(spent, 0))
            result = train(Config(agents=8, episodes=1, iterations=iterations, seed=seed))
            per_tick = {phase: ns / 1e3 / result.ticks for phase, ns in spent.items()}
            for phase, us in per_tick.items():
                totals[phase].append(us)
            step = per_tick["world step"] - per_tick["  world observe (rays, inside, nearby)"] \
                - per_tick["  avoidance + robust certificate"]
            totals["  rest of the step (wheel clip, violation counts, Euler)"].append(step)
            totals["tick (train wall time)"].append(result.wall_s * 1e6 / result.ticks)
    finally:
        for owner, name, method in originals:
            setattr(owner, name, method)
    return {"description": "train(Config(agents=8, episodes=1, iterations=I, seed=s)), each phase's wall time "
                           "per tick (us); indented phases are inside the one above (world observe: both "
                           "the call inside step and the episode's first)",
            "cases": [{"phase": phase, "us_per_tick": summary(samples)} for phase, samples in totals.items()]}


BUS_AGENTS = (1, 4, 8)
BUS_AGGREGATIONS = ("coordinator", "p2p")
MEMORY_POLL_S = 0.2
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")  # /proc/<pid>/stat counts CPU time in these


def bus_run(agents: int, aggregation: str, iterations: int, seed: int = 0,
            staleness: int = 0, sites: int = 1) -> tuple[dict, dict[str, int]]:
    """One `qrts-swarm run --engine bus` in a subprocess: (its summary.json, peak VmHWM in kB by node name
    (router, world, coordinator, a0, ...), sampled from /proc while it runs; VmHWM only grows)."""
    with tempfile.TemporaryDirectory(prefix="qrts-bench-") as tmp:
        out = Path(tmp) / "run"
        proc = subprocess.Popen([sys.executable, "-m", "qrts_swarm", "run", "--engine", "bus", "--quiet",
                                 "--agents", str(agents), "--episodes", "1", "--iterations", str(iterations),
                                 "--aggregation", aggregation, "--seed", str(seed), "--staleness", str(staleness),
                                 "--sites", str(sites), "--out", str(out)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        peaks: dict[str, int] = {}
        router_cpu: list[tuple[float, float]] = []  # (time, the router's CPU s so far): it writes no node file
        while proc.poll() is None:
            for name, (kb, cpu_s) in _children_hwm(proc.pid).items():
                peaks[name] = max(kb, peaks.get(name, 0))
                if name == "router":
                    router_cpu.append((time.monotonic(), cpu_s))
            time.sleep(MEMORY_POLL_S)
        if proc.returncode != 0:  # the run directory goes with the temporary folder: keep the logs' tails
            logs = "".join(f"\n{log.name}: {log.read_text(errors='replace')[-300:]}" for log in (out / "logs").glob("*.log"))
            raise RuntimeError(f"bus run failed ({proc.returncode}): {proc.stderr.read().decode()[-1000:]}{logs}")
        summary = json.loads((out / "summary.json").read_text())
        summary["node_cpu_s"] = {path.stem: json.loads(path.read_text()).get("cpu_s_loop") for path in (out / "nodes").glob("*.json")}
        if router_cpu:  # over the world's loop as the nodes' own figures are: from wall_s before its last sample
            end, total = router_cpu[-1]
            begun = next((cpu_s for at, cpu_s in router_cpu if at >= end - summary["wall_s"]), total)
            summary["router_cpu_s"] = total - begun
        return summary, peaks


def cpu_ms_per_tick(summary: dict) -> dict[str, float]:
    """CPU (user + system, every thread) per tick by role from each node's main-loop start (imports and
    set-up left out), from a bus_run summary: agents summed, and in total."""
    ticks = max(1, summary["iterations"])
    by_role: dict[str, float] = {}
    for node, cpu_s in summary["node_cpu_s"].items():
        if cpu_s is not None:
            role = node.split("-", 1)[0]
            by_role[role] = by_role.get(role, 0.0) + 1000 * cpu_s / ticks
    by_role["total"] = sum(by_role.values())
    return {role: round(ms, 3) for role, ms in sorted(by_role.items())}


def _children_hwm(parent: int) -> dict[str, tuple[int, float]]:
    """(VmHWM kB, CPU s so far) of the direct children of `parent`, named by their role (`--id` for agents)."""
    found = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            status = Path(f"/proc/{entry}/status").read_text()
            args = Path(f"/proc/{entry}/cmdline").read_bytes().decode().split("\0")
            stat = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()  # after the name, which may hold spaces
        except OSError:
            continue
        fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
        if int(fields.get("PPid", "0")) != parent or "VmHWM" not in fields or "qrts_swarm" not in args:
            continue
        role = args[args.index("qrts_swarm") + 1]
        name = args[args.index("--id") + 1] if "--id" in args else \
            f"{role}-{args[args.index('--site') + 1]}" if "--site" in args else role
        found[name] = (int(fields["VmHWM"].split()[0]), (int(stat[11]) + int(stat[12])) / CLOCK_TICKS)  # utime + stime
    return found


@benchmark("bus_lockstep")
def bench_bus_lockstep(quick: bool) -> dict:
    """Lockstep ticks/s of the distributed run (one process per agent on Zenoh) beside train() on the
    same configuration, interleaved; ratio = bus median / in-process median (< 1: the bus is slower)."""
    from qrts_swarm.engine.train import train

    iterations, repeats = (300, 1) if quick else (1000, 3)
    cases = []
    for aggregation in BUS_AGGREGATIONS:
        for agents in BUS_AGENTS:
            cpu: list[dict[str, float]] = []

            def bus() -> float:
                run = bus_run(agents, aggregation, iterations)[0]
                cpu.append(cpu_ms_per_tick(run))
                return run["ticks_per_s"]

            def inprocess() -> float:
                result = train(Config(agents=agents, episodes=1, iterations=iterations, aggregation=aggregation))
                return result.ticks / result.wall_s

            bus_samples, inprocess_samples = interleaved(bus, inprocess, repeats)
            bus_s, inprocess_s = summary(bus_samples), summary(inprocess_samples)
            cases.append({"agents": agents, "aggregation": aggregation, "iterations": iterations, "unit": "ticks/s",
                          "bus": bus_s, "inprocess": inprocess_s, "ratio": bus_s["median"] / inprocess_s["median"],
                          "bus_cpu_ms_per_tick": {role: round(float(np.median([c[role] for c in cpu])), 3) for role in cpu[0]}})
    return {"description": "lockstep ticks/s, `qrts-swarm run --engine bus` (world's clock, from its first tick) "
                           "vs train() in process, same Config; bus_cpu_ms_per_tick: CPU of each role's processes "
                           "(agents summed) per tick, from each node's main-loop start", "cases": cases}


# the lockstep orders: exact (rows of tick t decided on at t) and pipelined (`--staleness 1`: at t + 1)
BUS_ORDERS = {"lockstep": 0, "pipelined": 1}


@benchmark("bus_ceiling")
def bench_bus_ceiling(quick: bool) -> dict:
    """The bus engine beside a bare replay of its own traffic (bus/ceiling.py: the same processes, keys,
    session options, payload sizes and waits, no learning, no physics, no codec) on Zenoh, and the same loop
    over multiprocessing pipes (the local floor), interleaved; ratio = bus median / Zenoh replay median."""
    from qrts_swarm.bus.ceiling import Plan, replay
    from qrts_swarm.core.config import LinkConfig
    from qrts_swarm.nodes.sharing import carries_rows

    iterations, repeats = (300, 1) if quick else (1000, 3)
    cases = []
    for order, staleness in BUS_ORDERS.items():
        for aggregation in BUS_AGGREGATIONS:
            for agents in BUS_AGENTS:
                cfg = Config(agents=agents, aggregation=aggregation, links=LinkConfig(staleness=staleness))
                plan = Plan(aggregation, agents, staleness, carried=carries_rows(cfg))
                samples: dict[str, list[float]] = {"bus": [], "zenoh": [], "pipes": []}
                cpu: dict[str, list[dict]] = {"bus": [], "zenoh": [], "pipes": []}
                for _ in range(repeats):
                    run = bus_run(agents, aggregation, iterations, staleness=staleness)[0]
                    samples["bus"].append(run["ticks_per_s"])
                    cpu["bus"].append(cpu_ms_per_tick(run))
                    for transport in ("zenoh", "pipes"):
                        replayed = replay(plan, transport, iterations)
                        samples[transport].append(replayed["ticks_per_s"])
                        cpu[transport].append(replayed["cpu_ms_per_tick"])
                figures = {name: summary(values) for name, values in samples.items()}
                cases.append({"order": order, "staleness": staleness, "aggregation": aggregation, "agents": agents,
                              "carried": plan.carried, "iterations": iterations, "unit": "ticks/s",
                              "payload_bytes": plan.sizes(), **figures,
                              "cpu_ms_per_tick": {name: {role: round(float(np.median([c[role] for c in runs])), 3)
                                                         for role in runs[0]} for name, runs in cpu.items()},
                              "ratio": figures["bus"]["median"] / figures["zenoh"]["median"]})
    return {"description": "ticks/s: `qrts-swarm run --engine bus` (world's clock) vs a bare replay of its traffic "
                           "(bus/ceiling.py) on Zenoh and on multiprocessing pipes, same agents and order; "
                           "ratio = bus / Zenoh replay", "cases": cases}


@benchmark("bus_bytes")
def bench_bus_bytes(quick: bool) -> dict:
    """Bytes and messages sent on the bus per tick per agent (every node's `out` counters) beside
    publishing each agent's whole table every tick; ratio = whole tables / ours (> 1: ours sends less)."""
    from qrts_swarm.bus.codec import encode
    from qrts_swarm.core.state import N_ACTIONS, N_STATES

    iterations = 300 if quick else 1000
    whole = len(encode("table", tick=0, owner="a0", q=np.zeros((N_STATES, N_ACTIONS))))
    cases = []
    for aggregation in BUS_AGGREGATIONS:
        for agents in BUS_AGENTS:
            sent = bus_run(agents, aggregation, iterations)[0]
            ticks, out = sent["iterations"], sent["bus"]["out"]
            per = ticks * agents
            lockstep_kinds = {k: v for k, v in out.items() if k in ("tick", "act", "q_rows", "qsw_rows")}
            case = {"agents": agents, "aggregation": aggregation, "ticks": ticks,
                    "bytes_per_tick_per_agent": sum(v["bytes"] for v in out.values()) / per,
                    "messages_per_tick_per_agent": sum(v["messages"] for v in out.values()) / per,
                    "lockstep_bytes_per_tick_per_agent": sum(v["bytes"] for v in lockstep_kinds.values()) / per,
                    "by_kind_bytes_per_tick_per_agent": {k: v["bytes"] / per for k, v in sorted(out.items())},
                    "whole_table_bytes": whole}
            case["ratio"] = whole / case["lockstep_bytes_per_tick_per_agent"]
            # knowledge alone: the row messages, against each agent's whole table (and Q_sw's share of each)
            case["knowledge_bytes_per_tick_per_agent"] = sum(out.get(k, {"bytes": 0})["bytes"] for k in ("q_rows", "qsw_rows")) / per
            case["whole_knowledge_bytes_per_agent"] = whole * (1 + 1 / agents if aggregation == "coordinator" else 1)
            case["knowledge_ratio"] = case["whole_knowledge_bytes_per_agent"] / case["knowledge_bytes_per_tick_per_agent"]
            cases.append(case)
    return {"description": "bytes/messages put on the bus per tick per agent (all kinds; lockstep kinds: tick, "
                           "act, q_rows, qsw_rows) vs one whole 162x3 float64 table per agent per tick, same codec; "
                           "knowledge: q_rows + qsw_rows vs each agent's whole table (+ Q_sw / N with a coordinator); "
                           "one run each (the traffic is deterministic but for metrics)", "cases": cases}


@benchmark("bus_memory")
def bench_bus_memory(quick: bool) -> dict:
    """Peak resident memory (VmHWM) of the world server, the coordinator and the agent processes."""
    iterations, repeats = (300, 1) if quick else (1000, 3)
    cases = []
    for agents in (4, 8):
        world, coordinator, agent = [], [], []
        for _ in range(repeats):
            peaks = bus_run(agents, "coordinator", iterations)[1]
            world.append(peaks["world"] / 1024)
            coordinator.append(peaks["coordinator"] / 1024)
            agent.extend(kb / 1024 for name, kb in peaks.items() if name.startswith("a") and name[1:].isdigit())
        cases.append({"agents": agents, "aggregation": "coordinator", "iterations": iterations, "unit": "MiB",
                      "world": summary(world), "coordinator": summary(coordinator), "agent": summary(agent)})
    return {"description": "VmHWM of each process of a coordinator-mode bus run, sampled every "
                           f"{MEMORY_POLL_S} s (agent: over every agent process of every run)", "cases": cases}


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


@benchmark("rps_scripts")
def bench_rps_scripts(quick: bool) -> dict:
    """rps 2.1's example scripts under rps 2.1 and through `qrts-swarm rps` (default OSQP, and --certificates rps),
    side by side (ops/bench/rps_scripts.py; QRTS_RPS_EXAMPLES names a folder of more examples)."""
    from qrts_swarm.ops.bench.rps_scripts import compare_examples

    return compare_examples(quick)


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
            if "script" in case:
                from qrts_swarm.ops.bench.rps_scripts import format_case

                lines.append(format_case(case))
            elif "ours" in case:
                o, t = case["ours"], case["theirs"]
                lines.append(f"  N={case['robots']:>3}  ours {o['median']:9.1f} [{o['min']:.1f}-{o['max']:.1f}]  "
                             f"rps {t['median']:9.1f} [{t['min']:.1f}-{t['max']:.1f}] {case['unit']}  "
                             f"ratio {case['ratio']:.1f}x  {_outcomes(case)}")
            elif "zenoh" in case:
                b, z, p = case["bus"], case["zenoh"], case["pipes"]
                lines.append(f"  {case['order']:>9} {case['aggregation']:>11} agents={case['agents']}  bus {b['median']:7.0f} "
                             f"[{b['min']:.0f}-{b['max']:.0f}]  zenoh replay {z['median']:7.0f} [{z['min']:.0f}-{z['max']:.0f}]  "
                             f"pipes {p['median']:7.0f} ticks/s  bus/zenoh {case['ratio']:.2f}  "
                             f"CPU ms/tick bus {case['cpu_ms_per_tick']['bus']['total']:.2f} "
                             f"zenoh {case['cpu_ms_per_tick']['zenoh']['total']:.2f}")
            elif "bus" in case:
                b, i = case["bus"], case["inprocess"]
                lines.append(f"  {case['aggregation']:>11} agents={case['agents']}  bus {b['median']:7.0f} "
                             f"[{b['min']:.0f}-{b['max']:.0f}]  inprocess {i['median']:7.0f} [{i['min']:.0f}-{i['max']:.0f}] "
                             f"ticks/s  ratio {case['ratio']:.2f}")
            elif "whole_table_bytes" in case:
                lines.append(f"  {case['aggregation']:>11} agents={case['agents']}  "
                             f"{case['bytes_per_tick_per_agent']:7.0f} B and {case['messages_per_tick_per_agent']:.2f} msgs "
                             f"per tick per agent (lockstep {case['lockstep_bytes_per_tick_per_agent']:.0f} B)  "
                             f"whole table {case['whole_table_bytes']} B  ratio {case['ratio']:.1f}x  knowledge "
                             f"{case['knowledge_bytes_per_tick_per_agent']:.0f} B, ratio {case['knowledge_ratio']:.1f}x")
            elif "world" in case:
                w, c, a = case["world"], case["coordinator"], case["agent"]
                lines.append(f"  agents={case['agents']}  world {w['median']:.1f} [{w['min']:.1f}-{w['max']:.1f}]  "
                             f"coordinator {c['median']:.1f}  agent {a['median']:.1f} [{a['min']:.1f}-{a['max']:.1f}] MiB")
            elif "ratio_to_8" in case:
                t = case["ms_per_tick"]
                goal = "" if case["goal_ratio"] is None else \
                    f"  goal <= {case['goal_ratio']}x: {'met' if case['met'] else 'not met'}"
                lines.append(f"  {case['aggregation']:>11} robots={case['robots']:>3} sites={case['sites']:>2}  "
                             f"{t['median']:8.2f} ms/tick [{t['min']:.2f}-{t['max']:.2f}]  "
                             f"{case['ratio_to_8']:6.2f}x the 8-robot tick{goal}")
            elif "phase" in case:
                t = case["us_per_tick"]
                lines.append(f"  {case['phase']:<58} {t['median']:7.1f} us [{t['min']:.1f}-{t['max']:.1f}]")
            else:
                s = case["ticks_per_s"]
                lines.append(f"  agents={case['agents']}  {s['median']:8.0f} ticks/s [{s['min']:.0f}-{s['max']:.0f}]  "
                             f"{case['agent_iterations_per_s']['median']:8.0f} agent-iterations/s")
        for case in result.get("bus_cases", []):  # scale's bus side
            if "error" in case:
                lines.append(f"  bus {case['aggregation']:>11} agents={case['agents']:>2} sites={case['sites']}  "
                             f"did not run: {case['error'][:200]}")
                continue
            goals = "".join(f"  {name} goal {g['goal']}: {'met' if g['met'] else 'not met'}"
                            for name, g in case.get("goals", {}).items())
            lines.append(f"  bus {case['aggregation']:>11} agents={case['agents']:>2} sites={case['sites']}  "
                         f"{case['cpu_ms_per_agent_tick']:6.2f} ms CPU per agent-tick ({case['cpu_ratio_to_8']:.2f}x "
                         f"the 8-agent figure)  {case['ticks_per_s']:6.1f} ticks/s  agent <= {case['agent_mib_max']} MiB"
                         + goals)
    return "\n".join(lines)
