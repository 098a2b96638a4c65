"""The reproduction study: does Q-RTS sharing make the swarm learn faster? Both readings of the
paper where it is ambiguous, over seeds, with a convergence measure that works on noisy curves.

    results = run_study(Path("runs/study"))               # the full grid (docs/results.md)
    results = run_study(Path("runs/study"), quick=True)    # CI sizes

An ARM is a named config change over Config()'s defaults, stored as a `run --config` file in
qrts_swarm/data/arms/<name>.json, so anyone can train one arm alone:

    text                 the paper's text: epsilon 0.8 is the probability of a RANDOM action
    figures              the paper's figures: 0.8 is the probability of the GREEDY action, i.e. epsilon 0.2
    figures_independent  figures, but independent learners (no swarm table): the sharing test
    figures_cert2        figures, with MATLAB create_uni_barrier_certificate2's defaults (gain 150, radius
                         0.12 m, projection 0.03 m, disturbance 7 rad/s, no arena boundary)
    figures_local        figures, with the certificate only on the robots Algorithm 1 took over

Declared before the data (issue 12), not tuned after:
- the reproduction arm is `figures` (REPRODUCTION_ARM): the only reading under which the paper's
  Fig. 9 training SRP (90-98 %) is reachable; the certificate and independent arms are its ablations;
- every run trains 500k iterations (100 episodes of 5000), half the paper's 1M: measured before
  the study, both readings plateau within ~50k, and the full grid must fit 120 minutes on 2 cores;
- Table 2 is 20 greedy episodes per seed and start (5 seeds: 100 episodes per arm, the paper's
  count), from random poses in the arena and, for the two readings, from poses inside the track;
  its figure is the mean over seeds of each seed's mean, the std across seeds beside the
  per-seed episode std;
- convergence is metrics.convergence_iteration (90 % of the rise of the smoothed MCR) and, kept
  beside it, metrics.settled_iteration; per configuration the median over seeds, a seed that never
  converges counted as later than every seed that does;
- the sharing speed-up is the independent learners' median convergence iteration over Q-RTS's,
  same robots, in the reproduction arm (Matta et al. 2019 claim at least 1.49x).
"""

from __future__ import annotations

import dataclasses
import json
import socket
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from qrts_swarm.engine import rundir
from qrts_swarm.ops.analysis import executors
from qrts_swarm.ops.analysis.experiments import JOBS, PAPER, RunSpec, estimate_wall_s, run_resumable

STUDY_SCHEMA = "qrts-swarm/study/1"
REPRODUCTION_ARM = "figures"
REPRODUCTION_WHY = ("the figures' reading (epsilon 0.2) is the only one under which the paper's Fig. 9 training SRP "
                    "(90-98 %) is reachable at all; chosen before the study's data, the other arms are its ablations")
SHARING_ANCHOR = 1.49  # Matta et al. 2019: Q-RTS converges at least 1.49x faster than Q-learning


@dataclass(frozen=True)
class Arm:
    name: str
    summary: str
    agents: tuple[int, ...]
    both_starts: bool = False  # Table 2 also from poses inside the track
    post_hoc: str = ""  # why an arm was added after the study's data: reported as a diagnostic, not a verdict

    @property
    def changes(self) -> dict[str, Any]:
        """The arm's config change, the same file `qrts-swarm run --config` reads."""
        return json.loads(arm_file(self.name).read_text())


def arm_file(name: str) -> Path:
    return Path(str(resources.files("qrts_swarm") / "data" / "arms" / f"{name}.json"))


ARMS: dict[str, Arm] = {a.name: a for a in [
    Arm("text", "the paper's text: epsilon 0.8 = probability of a random action", (1, 4, 8), True),
    Arm("figures", "the paper's figures: 0.8 = probability of the greedy action, i.e. epsilon 0.2", (1, 4, 8), True),
    Arm("figures_independent", "figures' reading, independent learners (no swarm table)", (4, 8)),
    Arm("figures_cert2", "figures' reading, MATLAB certificate2 defaults (0.12 m, 0.03 m, d = 7, no boundary)", (4, 8)),
    Arm("figures_local", "figures' reading, the certificate only on robots in collision avoidance", (4, 8)),
    Arm("figures_cert2_boundary", "figures_cert2 with the arena boundary rows kept", (8,),
        post_hoc="added after the data: both certificate arms drop the boundary rows for most robots, and their "
                 "robots spent ~25-35 % of robot-ticks outside the arena; this arm separates the certificate's "
                 "parameters from the boundary"),
]}


@dataclass(frozen=True)
class StudyProtocol:
    iterations: int = 5000  # per episode
    episodes: int = 100  # 500k iterations per run
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    evaluation_episodes: int = 20  # per seed and start: 100 per arm over 5 seeds
    srp_episodes: int = 100  # Fig. 9: the first 100 training episodes


FULL = StudyProtocol()
QUICK = StudyProtocol(iterations=1000, episodes=4, seeds=(0, 1), evaluation_episodes=2, srp_episodes=4)


def run_name(arm: str, agents: int, seed: int) -> str:
    return f"{arm}_a{agents}_s{seed}"


def plan(protocol: StudyProtocol) -> list[RunSpec]:
    """Every run of the grid, largest first."""
    runs = [RunSpec(run_name(arm.name, n, seed), n, 1, protocol.episodes, protocol.iterations, seed=seed,
                    evaluation_episodes=protocol.evaluation_episodes, changes=arm.changes,
                    extra_evaluation_starts=("track",) if arm.both_starts else ())
            for arm in ARMS.values() for n in arm.agents for seed in protocol.seeds]
    return sorted(runs, key=lambda s: -s.estimated_s())


def run_study(out: Path, *, quick: bool = False, jobs: int = JOBS, progress: bool = True,
              command: str = "", executor: executors.Executor | None = None) -> dict[str, Any]:
    """Run (or resume) the grid into <out>/runs/, then write <out>/results.json and the figures."""
    from qrts_swarm.ops.analysis import figures

    protocol = QUICK if quick else FULL
    runs = plan(protocol)
    start = time.perf_counter()
    executor = executor or executors.LocalExecutor(jobs)
    run_results, reused = run_resumable(runs, out / "runs", jobs, progress, executor=executor)
    wall_s = time.perf_counter() - start
    results = assemble(run_results, protocol, quick=quick, jobs=jobs, wall_s=wall_s, command=command)
    results["reused_runs"] = reused
    results["executor"] = executor.describe()
    results["invocations"] = log_invocation(out / "invocations.json", command, wall_s,
                                             sorted(set(run_results) - set(reused)))
    out.mkdir(parents=True, exist_ok=True)
    figures.write_study_figures(results, out)
    rundir.write_json(out / "results.json", results)
    return results


def read_invocations(path: Path) -> list[dict[str, Any]]:
    """<out>/invocations.json's entries ([] if there is none or it is unreadable)."""
    try:
        log = json.loads(path.read_text())
    except (OSError, ValueError):
        return []
    return log if isinstance(log, list) else []


def log_invocation(path: Path, command: str, wall_s: float, ran: list[str]) -> list[dict[str, Any]]:
    """Append this invocation (its command, wall time and the runs it trained) to <out>/invocations.json, so a
    study resumed over several invocations keeps every wall time; returns the whole list."""
    log = read_invocations(path)
    if ran or not log:  # an invocation that only read finished runs back adds nothing to the wall time
        log.append({"command": command, "wall_s": round(wall_s, 1), "runs": len(ran)})
        rundir.write_json(path, log)
    return log


def estimate_study_wall_s(protocol: StudyProtocol, jobs: int) -> float:
    return estimate_wall_s(plan(protocol), jobs)


# ---- results.json ----------------------------------------------------------------------------

def median_iteration(values: list[int | None]) -> float | None:
    """Median over seeds with a seed that never converged counted as later than all that did; None if
    the median itself falls on such a seed."""
    ranked = sorted(values, key=lambda v: np.inf if v is None else v)
    n = len(ranked)
    middle = ranked[(n - 1) // 2:n // 2 + 1]
    if not middle or any(v is None for v in middle):
        return None
    return float(np.mean(middle))


def _spread(values: list[float]) -> dict[str, Any]:
    array = np.asarray(values, dtype=float)
    return {"mean": round(float(array.mean()), 3),
            "std": round(float(array.std(ddof=1)), 3) if array.size > 1 else 0.0,
            "min": round(float(array.min()), 3), "max": round(float(array.max()), 3),
            "by_seed": [round(float(v), 3) for v in array]}


def _table2(runs: list[dict[str, Any]], key: str) -> dict[str, Any]:
    entry = _spread([r[key]["srp_mean"] for r in runs])
    entry["episode_std_by_seed"] = [r[key]["srp_std"] for r in runs]
    entry["episodes"] = sum(r[key]["episodes"] for r in runs)
    return entry


def _convergence(values: list[int | None], agents: int) -> dict[str, Any]:
    median = median_iteration(values)
    return {"median": median, "by_seed": values,
            "median_agent_experience": None if median is None else median * agents}


def summarize_arm(arm: Arm, runs_by_agents: dict[int, list[dict[str, Any]]], seeds: tuple[int, ...]) -> dict[str, Any]:
    summary: dict[str, Any] = {"summary": arm.summary, "post_hoc": arm.post_hoc, "config": arm.changes, "config_file": f"qrts_swarm/data/arms/{arm.name}.json",
                               "seeds": list(seeds), "agents": list(arm.agents)}
    for key in ("srp_final", *(("srp_final_track",) if arm.both_starts else ()), "convergence_iteration",
                "convergence_iteration_settled", "srp_train", "mcr_final", "avoidance_share", "outside_arena_share"):
        summary[key] = {}
    for n, runs in runs_by_agents.items():
        k = str(n)
        summary["srp_final"][k] = _table2(runs, "evaluation")
        if arm.both_starts:
            summary["srp_final_track"][k] = _table2(runs, "evaluation_track")
        summary["convergence_iteration"][k] = _convergence([r["convergence_iteration"] for r in runs], n)
        summary["convergence_iteration_settled"][k] = _convergence([r["convergence_iteration_settled"] for r in runs], n)
        summary["srp_train"][k] = _spread([r["srp_train"] for r in runs])
        summary["mcr_final"][k] = _spread([r["mcr_final"] for r in runs])
        summary["avoidance_share"][k] = _spread([r["avoidance_share"] for r in runs])
        summary["outside_arena_share"][k] = _spread([r["violations"]["boundary"] / (r["ticks"] * n) for r in runs])
    return summary


def _ratio(slow: float | None, fast: float | None) -> float | None:
    return None if slow is None or fast is None or fast == 0 else round(slow / fast, 3)


def assemble(run_results: dict[str, dict[str, Any]], protocol: StudyProtocol, *, quick: bool, jobs: int,
             wall_s: float, command: str) -> dict[str, Any]:
    arms = {}
    for arm in ARMS.values():
        by_agents = {n: [run_results[run_name(arm.name, n, s)] for s in protocol.seeds] for n in arm.agents}
        arms[arm.name] = summarize_arm(arm, by_agents, protocol.seeds)
    reproduction, independent = arms[REPRODUCTION_ARM], arms["figures_independent"]
    conv = {n: reproduction["convergence_iteration"][n]["median"] for n in ("1", "4", "8")}
    speedup = {n: _ratio(independent["convergence_iteration"][n]["median"], conv[n]) for n in ("4", "8")}
    by_seed_speedup = {n: [_ratio(i, q) for i, q in zip(independent["convergence_iteration"][n]["by_seed"],
                                                         reproduction["convergence_iteration"][n]["by_seed"])]
                       for n in ("4", "8")}
    return {
        "schema": STUDY_SCHEMA,
        "command": command,
        "quick": quick,
        "protocol": dataclasses.asdict(protocol),
        "jobs": jobs,
        "wall_s": round(wall_s, 1),
        "cpu_s": round(sum(r["train_wall_s"] + sum(r[k]["wall_s"] for k in r if k.startswith("evaluation"))
                           for r in run_results.values()), 1),
        "host": socket.gethostname(),
        "paper": PAPER,
        "reproduction_arm": REPRODUCTION_ARM,
        "reproduction_why": REPRODUCTION_WHY,
        "srp_final": {n: {k: v[k] for k in ("mean", "std")} for n, v in reproduction["srp_final"].items()},
        "convergence_iteration": conv,
        "sharing_speedup": speedup,
        "sharing_speedup_by_seed": by_seed_speedup,
        "sharing_anchor": SHARING_ANCHOR,
        "one_agent_over_swarm": {n: _ratio(conv["1"], conv[n]) for n in ("4", "8")},
        "arms": arms,
        "runs": run_results,
    }
