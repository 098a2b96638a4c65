"""Learning through bad links: the swarm under loss, short range and churn, in process at full speed
(the link model makes that exact), and one bus run per mode under loss against its in-process twin.

    results = run_resilience(Path("runs/resilience"))               # the full grid (docs/resilience.md)
    results = run_resilience(Path("runs/resilience"), quick=True)    # CI sizes

Declared before the data (issue 14), not tuned after:
- every run is the reproduction study's arm `figures` (epsilon 0.2, docs/results.md) with the
  condition's `aggregation` and `links`; seeds 0-4; 80k iterations (16 episodes of 5000): the study's
  8-agent runs converge by ~20-30k (docs/results.md), which leaves room for a 2.5x slower condition, and
  the grid must fit 90 minutes on 2 cores (declared at 120k; cut to 80k before any of these runs had
  finished, when the first runs measured 1.4x slower than the estimate); the churn runs and their
  churn-free references train 300k iterations (60 episodes), so that two replacements (at 100k and
  200k) each have 100k to recover;
- final greedy SRP: 6 greedy episodes per seed (30 per condition) from the tables the learners hold
  at the end, from random poses in the arena (the study's Table 2 protocol at fewer episodes);
- convergence: metrics.convergence_iteration (90 % of the rise of the smoothed MCR), the median
  over seeds (a seed that never converges counts as later than all that do), as in the study;
- the grid: loss 0 / 10 / 30 / 50 % for coordinator, p2p and relay at 4 and 8 agents; range
  0.3 / 0.5 / 1.0 m / unlimited for p2p and relay at 8 agents; churn (a quarter of the learners
  replaced every 100k iterations) against none, p2p and coordinator at 8 agents, 300k iterations;
- headline figures (docs/resilience.json), all at 8 agents: loss30 = loss-free coordinator minus
  p2p at 30 % loss (SRP points) and p2p's median convergence over the coordinator's; relay_speedup =
  p2p's median convergence over relay's at the shortest range where both converge (relay_range_m);
  churn_srp_gap_points = p2p without churn minus p2p with it; bus_loss30_tick_ratio = a p2p bus run's
  ticks/s at 30 % loss over the same run's without loss (the bus part: BUS_RUNS).
"""

from __future__ import annotations

import dataclasses
import json
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from qrts_swarm.engine import rundir
from qrts_swarm.ops.analysis import executors
from qrts_swarm.ops.analysis.experiments import JOBS, RunSpec, estimate_wall_s, run_jobs, run_resumable
from qrts_swarm.ops.analysis.study import REPRODUCTION_ARM, arm_file, log_invocation, median_iteration, _ratio, _spread

RESILIENCE_SCHEMA = "qrts-swarm/resilience/1"
MODES = ("coordinator", "p2p", "relay")
LOSSES = (0.0, 0.1, 0.3, 0.5)
RANGES = (0.3, 0.5, 1.0, 0.0)  # metres; 0 = unlimited
HEADLINE = ("loss30", "relay_speedup", "relay_range_m", "churn_srp_gap_points", "bus_loss30_tick_ratio")
RESULTS_FIELDS = ("command", "quick", "protocol", "jobs", "wall_s", "host", "seeds", *HEADLINE, "conditions", "bus", "runs")


@dataclass(frozen=True)
class ResilienceProtocol:
    iterations: int = 5000
    episodes: int = 16  # 80k iterations per run
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    evaluation_episodes: int = 6
    agents: tuple[int, ...] = (4, 8)
    churn_every: int = 100_000
    churn_episodes: int = 60  # 300k iterations: the churn runs and their references
    bus_agents: int = 4
    bus_iterations: int = 1500  # one episode per bus run
    bus_deadline_s: float = 2.0


FULL = ResilienceProtocol()
QUICK = ResilienceProtocol(iterations=1000, episodes=4, seeds=(0, 1), evaluation_episodes=2, agents=(4,),
                           churn_every=2000, churn_episodes=5, bus_agents=3, bus_iterations=300)
# ticks/s of one worker by (aggregation, agents): medians of the full grid's runs (two workers on this 2-core
# machine, other work beside them; docs/resilience.md), for --dry-run's estimate
MEASURED_TICKS_PER_S = {("coordinator", 4): 4113, ("coordinator", 8): 2610, ("p2p", 4): 4437, ("p2p", 8): 3301,
                        ("relay", 4): 3603, ("relay", 8): 2059}


@dataclass(frozen=True)
class Condition:
    name: str
    aggregation: str
    agents: int
    loss: float = 0.0
    comm_range: float = 0.0
    churn: bool = False
    long: bool = False  # the churn runs' length (protocol.churn_episodes)

    def changes(self, protocol: ResilienceProtocol) -> dict[str, Any]:
        links: dict[str, Any] = {"loss": self.loss, "comm_range": self.comm_range}
        if self.churn:
            links["churn_every"] = protocol.churn_every
        return {**json.loads(arm_file(REPRODUCTION_ARM).read_text()), "aggregation": self.aggregation, "links": links}


def conditions(protocol: ResilienceProtocol) -> list[Condition]:
    """Every condition of the grid, each once (the loss-free unlimited-range runs serve loss and range alike)."""
    found: dict[str, Condition] = {}
    headline = max(protocol.agents)
    for mode in MODES:
        for n in protocol.agents:
            for loss in LOSSES:
                found.setdefault(f"{mode}_a{n}_loss{loss:g}", Condition(f"{mode}_a{n}_loss{loss:g}", mode, n, loss=loss))
    for mode in ("p2p", "relay"):
        for r in RANGES:
            name = f"{mode}_a{headline}_loss0" if r == 0 else f"{mode}_a{headline}_range{r:g}"
            found.setdefault(name, Condition(name, mode, headline, comm_range=r))
    for mode in ("p2p", "coordinator"):
        for churn in (False, True):
            name = f"{mode}_a{headline}_{'churn' if churn else 'steady'}"
            found[name] = Condition(name, mode, headline, churn=churn, long=True)
    return list(found.values())


@dataclass(frozen=True)
class _ModeRun(RunSpec):
    """A RunSpec whose time estimate is the grid's measured rate of its aggregation and robot count."""

    def estimated_s(self, ticks_per_s: dict[int, float] | None = None) -> float:
        rate = MEASURED_TICKS_PER_S.get((self.changes["aggregation"], self.agents))
        return self.ticks() / rate if rate else super().estimated_s(ticks_per_s)


def plan(protocol: ResilienceProtocol) -> list[RunSpec]:
    runs = [_ModeRun(f"{c.name}_s{seed}", c.agents, 1, protocol.churn_episodes if c.long else protocol.episodes,
                     protocol.iterations, seed=seed, evaluation_episodes=protocol.evaluation_episodes,
                     changes=c.changes(protocol))
            for c in conditions(protocol) for seed in protocol.seeds]
    return sorted(runs, key=lambda s: -s.estimated_s())


def estimate_resilience_wall_s(protocol: ResilienceProtocol, jobs: int) -> float:
    return estimate_wall_s(plan(protocol), jobs)


# ---- the bus part: one run per mode under 30 % loss, and the same without loss --------------------

BUS_LOSSES = (0.0, 0.3)


def bus_runs(protocol: ResilienceProtocol) -> list[dict[str, Any]]:
    return [{"name": f"bus_{mode}_loss{loss:g}", "aggregation": mode, "loss": loss}
            for mode in MODES for loss in BUS_LOSSES]


def run_bus(spec: dict[str, Any], protocol: ResilienceProtocol) -> dict[str, Any]:
    """`qrts-swarm run --engine bus` and then `--engine inprocess` of one condition: the bus run's ticks/s, its
    barrier counters and whether both end with the same tables."""
    changes = {**json.loads(arm_file(REPRODUCTION_ARM).read_text()), "aggregation": spec["aggregation"],
               "links": {"loss": spec["loss"]}}
    summaries, agents = {}, []
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "config.json"
        rundir.write_json(config, changes)
        for engine in ("bus", "inprocess"):
            out = Path(tmp) / engine
            command = [sys.executable, "-m", "qrts_swarm.cli.main", "run", "--engine", engine, "--config", str(config),
                       "--agents", str(protocol.bus_agents), "--episodes", "1", "--iterations",
                       str(protocol.bus_iterations), "--seed", "3", "--out", str(out), "--quiet"]
            if engine == "bus":
                command += ["--deadline", str(protocol.bus_deadline_s)]
            subprocess.run(command, check=True, capture_output=True, timeout=900)
            summaries[engine] = json.loads((out / "summary.json").read_text())
            if engine == "bus":
                agents = [json.loads(p.read_text()) for p in sorted((out / "nodes").glob("agent-*.json"))]
    bus, twin = summaries["bus"], summaries["inprocess"]
    return {**spec, "agents": protocol.bus_agents, "ticks": protocol.bus_iterations,
            "bus_ticks_per_s": bus["ticks_per_s"], "inprocess_ticks_per_s": twin["ticks_per_s"],
            "tables_equal": (bus["q_swarm_sha256"], bus["q_local_sha256"]) == (twin["q_swarm_sha256"], twin["q_local_sha256"]),
            "deadline_misses": bus["deadline_misses"], "agents_missed": sum(a.get("missed", 0) for a in agents)}


def run_bus_recorded(spec: dict[str, Any], protocol: ResilienceProtocol) -> dict[str, Any]:
    """run_bus's result with the protocol it ran, which decides whether a later invocation may reuse it."""
    return {**run_bus(spec, protocol), "protocol": dataclasses.asdict(protocol)}


def bus_processes(spec: dict[str, Any], protocol: ResilienceProtocol) -> int:
    """The processes of one bus run, the CPUs it reserves: launcher, router, world, agents, the coordinator."""
    return 3 + protocol.bus_agents + (spec["aggregation"] == "coordinator")


def run_bus_resumable(protocol: ResilienceProtocol, run_dir: Path, progress: bool,
                      executor: executors.Executor | None = None) -> dict[str, dict[str, Any]]:
    results, fresh = {}, []
    for spec in bus_runs(protocol):
        path = run_dir / f"{spec['name']}.json"
        try:
            saved = json.loads(path.read_text())
            if saved.get("protocol") == json.loads(json.dumps(dataclasses.asdict(protocol))):  # tuples saved as lists
                results[spec["name"]] = saved
                continue
        except (OSError, ValueError):
            pass
        fresh.append(executors.Job(spec["name"], run_bus_recorded, (spec, protocol), 2 * protocol.bus_iterations,
                                   cpus=bus_processes(spec, protocol)))  # one node holds the whole bus run
    results.update(run_jobs(fresh, executor or executors.LocalExecutor(JOBS), progress, run_dir,
                            note=lambda r: f"{r['bus_ticks_per_s']} ticks/s, tables equal: {r['tables_equal']}"))
    return {spec["name"]: results[spec["name"]] for spec in bus_runs(protocol)}


# ---- the whole command -------------------------------------------------------------------------

def run_resilience(out: Path, *, quick: bool = False, jobs: int = JOBS, progress: bool = True,
                   command: str = "", executor: executors.Executor | None = None) -> dict[str, Any]:
    """Run (or resume) the in-process grid and the bus runs into <out>/runs/, then write <out>/results.json."""
    protocol = QUICK if quick else FULL
    start = time.perf_counter()
    executor = executor or executors.LocalExecutor(jobs)
    run_results, reused = run_resumable(plan(protocol), out / "runs", jobs, progress, executor=executor)
    bus = run_bus_resumable(protocol, out / "runs", progress, executor)
    wall_s = time.perf_counter() - start
    results = assemble(run_results, bus, protocol, quick=quick, jobs=jobs, wall_s=wall_s, command=command)
    results["reused_runs"] = reused
    results["executor"] = executor.describe()
    results["invocations"] = log_invocation(out / "invocations.json", command, wall_s,
                                            sorted(set(run_results) - set(reused)))
    out.mkdir(parents=True, exist_ok=True)
    rundir.write_json(out / "results.json", results)
    rundir.write_json(out / "resilience.json", contract(results))
    return results


def contract(results: dict[str, Any]) -> dict[str, Any]:
    """docs/resilience.json: the figures scripts read (issue 14's contract), from a full run's results."""
    return {"command": results["command"], "seeds": results["seeds"], **{k: results[k] for k in HEADLINE}}


def _summary(c: Condition, runs: list[dict[str, Any]]) -> dict[str, Any]:
    convergence = [r["convergence_iteration"] for r in runs]
    return {"aggregation": c.aggregation, "agents": c.agents, "loss": c.loss, "comm_range": c.comm_range,
            "churn": c.churn, "srp_final": _spread([r["evaluation"]["srp_mean"] for r in runs]),
            "srp_train": _spread([r["srp_train"] for r in runs]), "mcr_final": _spread([r["mcr_final"] for r in runs]),
            "convergence_iteration": {"median": median_iteration(convergence), "by_seed": convergence},
            "ticks_per_s": _spread([r["ticks_per_s"] for r in runs])}


def assemble(run_results: dict[str, dict[str, Any]], bus: dict[str, dict[str, Any]], protocol: ResilienceProtocol,
             *, quick: bool, jobs: int, wall_s: float, command: str) -> dict[str, Any]:
    found = {c.name: _summary(c, [run_results[f"{c.name}_s{s}"] for s in protocol.seeds]) for c in conditions(protocol)}
    n = max(protocol.agents)
    srp = lambda name: found[name]["srp_final"]["mean"]
    conv = lambda name: found[name]["convergence_iteration"]["median"]
    reference = f"coordinator_a{n}_loss0"
    loss30 = {"srp_gap_points": round(srp(reference) - srp(f"p2p_a{n}_loss0.3"), 3),
              "convergence_ratio": _ratio(conv(f"p2p_a{n}_loss0.3"), conv(reference))}
    relay_range = None
    for r in sorted(x for x in RANGES if x > 0) + [0.0]:  # the shortest range where both converge
        suffix = "loss0" if r == 0 else f"range{r:g}"
        if conv(f"p2p_a{n}_{suffix}") is not None and conv(f"relay_a{n}_{suffix}") is not None:
            relay_range = r
            break
    relay_suffix = None if relay_range is None else ("loss0" if relay_range == 0 else f"range{relay_range:g}")
    p2p_bus = {loss: bus.get(f"bus_p2p_loss{loss:g}") for loss in BUS_LOSSES}
    return {
        "schema": RESILIENCE_SCHEMA,
        "command": command,
        "quick": quick,
        "protocol": dataclasses.asdict(protocol),
        "jobs": jobs,
        "wall_s": round(wall_s, 1),
        "host": socket.gethostname(),
        "seeds": list(protocol.seeds),
        "loss30": loss30,
        "relay_speedup": None if relay_suffix is None else _ratio(conv(f"p2p_a{n}_{relay_suffix}"),
                                                                  conv(f"relay_a{n}_{relay_suffix}")),
        "relay_range_m": relay_range,
        "churn_srp_gap_points": round(srp(f"p2p_a{n}_steady") - srp(f"p2p_a{n}_churn"), 3),
        "bus_loss30_tick_ratio": None if None in p2p_bus.values() else
        round(p2p_bus[0.3]["bus_ticks_per_s"] / p2p_bus[0.0]["bus_ticks_per_s"], 3),
        "conditions": found,
        "bus": bus,
        "runs": run_results,
    }
