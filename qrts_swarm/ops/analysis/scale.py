"""Does sharing keep paying as the swarm grows? Q-RTS from 1 to 64 robots against independent learners, over
seeds, on one arena up to 8 robots and on sites of 8 beyond (issue 25).

    results = run_scale(Path("runs/scale"))               # the full grid (docs/scale.md)
    results = run_scale(Path("runs/scale"), quick=True)    # CI sizes

Declared before the data, not tuned after:
- N = 1, 2, 4, 8, 16, 32, 64 robots: up to 8 (SITE_SIZE) in one arena, from 16 on N / 8 sites of 8 (Config.sites);
- arms: `qrts` (Q-RTS with the coordinator) and `independent` (no swarm table) at every N, both the
  reproduction study's arm `figures` (epsilon 0.2, today's default; docs/results.md); `crowd`, Q-RTS with 16
  robots in one arena; `fleet`, 64 robots on 8 sites, p2p with the relay, a 0.5 m radio range inside a site
  and 30 % loss on every link between two sites (no loss inside one);
- seeds 0-4; the fleet arm seeds 0-1 only, and last: its tick costs ~5x a 64-robot coordinator tick (the relay
  forwards what it hears, N^2 rows to N receivers): 5 seeds of it would take the grid past 120 minutes on 2 cores;
- 150,000 iterations per run (30 episodes of 5000). The pilot: the reproduction study's 500k curves
  (docs/results.json, 1, 4 and 8 robots, both arms) cut at 150k keep the declared plateau rule below at every
  size, with medians of the convergence iteration within the seeds' spread of the 500k figures;
- plateau rule, checked on every (arm, N) of the grid: the smoothed MCR's late rise (the mean of its last
  10 % minus the mean over 60-70 % of the run) is at most a quarter (PLATEAU_LATE_RISE) of its whole rise
  (the convergence rule's MCR_end - MCR_0), median over seeds;
- convergence: metrics.convergence_iteration (90 % of the rise of the smoothed MCR), per arm and N the median
  over seeds, a seed that never converges later than every seed that does (study.median_iteration); in agent
  experience too (iterations x N);
- sharing speed-up at N: independent's median over qrts's, and seed by seed; goal >= 1.49 (Matta et al.
  2019) at every N >= 4;
- alpha: minus the least-squares slope of log(median convergence) on log(N) over N >= 2 in the qrts arm; its
  95 % interval from 2000 (BOOTSTRAP) resamples of the seeds (with replacement, at every N independently),
  percentile; a resample whose median falls on never-converged seeds is left out and counted. Goal: alpha > 0
  with the interval above 0;
- knee: the first N such that the doubling N -> 2N shortens qrts's median convergence by less than half of
  what N / 2 -> N did (null: none up to 64);
- Table 2 per site: 2 greedy episodes per seed and start (ScaleProtocol.evaluation_episodes), from random poses in the arena
  and from poses inside the track; SRP mean over seeds of each seed's mean, each site's alone beside it.
  Goal: qrts at 64 on 8 sites within 2 points (SRP_GAP_POINTS) of qrts at 8 in one arena (arena start); the crowd
  arm's SRP beside the 16-robot one on 2 sites.
"""

from __future__ import annotations

import dataclasses
import math
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from qrts_swarm.engine import rundir
from qrts_swarm.ops.analysis import executors
from qrts_swarm.ops.analysis.experiments import JOBS, RunSpec, estimate_wall_s, finished_run, run_resumable
from qrts_swarm.ops.analysis.study import REPRODUCTION_ARM, SHARING_ANCHOR, Arm, log_invocation, median_iteration, \
    read_invocations, _ratio, _spread

SCALE_SCHEMA = "qrts-swarm/scale/1"
SITE_SIZE = 8  # robots per arena from 16 on
PLATEAU_LATE_RISE = 0.25
BOOTSTRAP = 2000
SRP_GAP_POINTS = 2.0
FLEET_LINKS = {"comm_range": 0.5, "inter_site_loss": 0.3}
BASE = Arm(REPRODUCTION_ARM, "", ()).changes  # epsilon 0.2: the study's reproduction arm


@dataclass(frozen=True)
class ScaleProtocol:
    agents: tuple[int, ...] = (1, 2, 4, 8, 16, 32, 64)
    site_size: int = SITE_SIZE
    crowd: int = 16  # robots in one arena
    fleet: int = 64
    iterations: int = 5000  # per episode
    episodes: int = 30  # 150k iterations per run
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    fleet_seeds: tuple[int, ...] = (0, 1)
    evaluation_episodes: int = 2  # per seed and start, each of every robot of every site

    def sites(self, n: int) -> int:
        return 1 if n <= self.site_size else math.ceil(n / self.site_size)


FULL = ScaleProtocol()
QUICK = ScaleProtocol(agents=(1, 2, 4, 8), site_size=4, crowd=8, fleet=8, iterations=1000, episodes=3, seeds=(0, 1),
                      fleet_seeds=(0,), evaluation_episodes=1)

# ms a tick of one worker, two workers busy on this 2-core machine (scripts/scale_tick_rates.py, two at once), for
# --dry-run; other sizes on the line MS_PER_TICK_LINE (intercept, per robot)
MEASURED_MS_PER_TICK = {("coordinator", 1, 1): 0.19, ("coordinator", 4, 1): 0.26, ("coordinator", 8, 1): 0.33,
                        ("coordinator", 16, 2): 0.57, ("coordinator", 16, 1): 0.66, ("coordinator", 32, 4): 0.94,
                        ("coordinator", 64, 8): 2.47, ("independent", 1, 1): 0.15, ("independent", 8, 1): 0.30,
                        ("independent", 64, 8): 2.14, ("relay", 64, 8): 12.0}
MS_PER_TICK_LINE = (0.17, 0.03)


def arm_changes(arm: str, n: int, protocol: ScaleProtocol) -> dict[str, Any]:
    """The config change of `arm` at `n` robots over Config()'s defaults (a `run --config` file's content)."""
    sites = 1 if arm == "crowd" else protocol.sites(n)
    changes: dict[str, Any] = {**BASE, "sites": sites}
    if arm == "independent":
        changes["aggregation"] = "independent"
    if arm == "fleet":
        loss = FLEET_LINKS["inter_site_loss"]
        changes["aggregation"] = "relay"
        changes["links"] = {"comm_range": FLEET_LINKS["comm_range"],
                            "site_loss": [{"sites": [a, b], "loss": loss} for a in range(sites) for b in range(a + 1, sites)]}
    return changes


def arms(protocol: ScaleProtocol) -> dict[str, tuple[tuple[int, ...], tuple[int, ...]]]:
    """Each arm's robot counts and seeds."""
    return {"qrts": (protocol.agents, protocol.seeds), "independent": (protocol.agents, protocol.seeds),
            "crowd": ((protocol.crowd,), protocol.seeds), "fleet": ((protocol.fleet,), protocol.fleet_seeds)}


def run_name(arm: str, n: int, seed: int) -> str:
    return f"{arm}_n{n}_s{seed}"


@dataclass(frozen=True)
class _ScaleRun(RunSpec):
    """A RunSpec whose time estimate is the measured tick of its aggregation, robots and sites (else a line in N)."""

    def estimated_s(self, ticks_per_s: dict[int, float] | None = None) -> float:
        key = (self.changes.get("aggregation", "coordinator"), self.agents, self.changes["sites"])
        return self.ticks() * MEASURED_MS_PER_TICK.get(key, MS_PER_TICK_LINE[0] + MS_PER_TICK_LINE[1] * self.agents) / 1000


def plan(protocol: ScaleProtocol) -> list[RunSpec]:
    """Every run, largest first, the fleet arm last: an interrupted grid has answered the sharing question."""
    runs = [_ScaleRun(run_name(arm, n, seed), n, 1, protocol.episodes, protocol.iterations, seed=seed,
                      evaluation_episodes=protocol.evaluation_episodes, changes=arm_changes(arm, n, protocol),
                      extra_evaluation_starts=("track",))
            for arm, (sizes, seeds) in arms(protocol).items() for n in sizes for seed in seeds]
    return sorted(runs, key=lambda s: (s.name.startswith("fleet"), -s.estimated_s()))


def estimate_scale_wall_s(protocol: ScaleProtocol, jobs: int) -> float:
    return estimate_wall_s(plan(protocol), jobs)


def run_scale(out: Path, *, quick: bool = False, jobs: int = JOBS, progress: bool = True, command: str = "",
              executor: executors.Executor | None = None, finished_only: bool = False) -> dict[str, Any]:
    """Run (or resume) the grid into <out>/runs/, then write <out>/scale.json and the figures. `finished_only`:
    train nothing, assemble the runs already finished (a grid still running, or cut short: `missing_runs`)."""
    protocol = QUICK if quick else FULL
    start = time.perf_counter()
    if finished_only:
        executor = None
        run_results = {spec.name: done for spec in plan(protocol) if (done := finished_run(out / "runs", spec))}
        reused = sorted(run_results)
    else:
        executor = executor or executors.LocalExecutor(jobs)
        run_results, reused = run_resumable(plan(protocol), out / "runs", jobs, progress, executor=executor)
    wall_s = time.perf_counter() - start
    results = assemble(run_results, protocol, quick=quick, command=command)
    results["wall_s"] = round(wall_s, 1)
    results["executor"] = executor.describe() if executor is not None else None
    results["reused_runs"] = reused
    if finished_only:  # trains nothing: the grid's own invocations (a running grid logs its own when it ends)
        results["invocations"] = read_invocations(out / "invocations.json")
    else:
        results["invocations"] = log_invocation(out / "invocations.json", command, wall_s,
                                                 sorted(set(run_results) - set(reused)))
    out.mkdir(parents=True, exist_ok=True)
    from qrts_swarm.ops.analysis import scale_report  # matplotlib: only once every run is in

    scale_report.write_scale_figures(results, out)
    rundir.write_json(out / "scale.json", results)
    return results


# ---- scale.json --------------------------------------------------------------------------------

def late_rise(run: dict[str, Any]) -> float | None:
    """The smoothed MCR's rise over the run's last 30-40 %, as a fraction of its whole rise (None: no rise)."""
    iteration = np.asarray(run["mcr_iteration"], dtype=float)
    curve = np.asarray(run["mcr_smoothed"], dtype=float)
    ticks = run["ticks"]
    first = int(np.searchsorted(iteration, run["mcr_window"] // 2))
    end = curve[-max(1, round(0.1 * curve.size)):].mean()
    if first >= curve.size or not end > curve[first]:
        return None
    middle = curve[(iteration >= 0.6 * ticks) & (iteration < 0.7 * ticks)].mean()
    return float((end - middle) / (end - curve[first]))


def _arm_at(runs: list[dict[str, Any]], n: int, sites: int) -> dict[str, Any]:
    converged = [r["convergence_iteration"] for r in runs]
    median = median_iteration(converged)
    rises = [late_rise(r) for r in runs]
    known = [v for v in rises if v is not None]
    entry = {
        "sites": sites,
        "convergence_iteration": {"median": median, "by_seed": converged},
        "convergence_agent_experience": {"median": None if median is None else median * n,
                                         "by_seed": [None if c is None else c * n for c in converged]},
        "srp_final": _spread([r["evaluation"]["srp_mean"] for r in runs]),
        "srp_final_track": _spread([r["evaluation_track"]["srp_mean"] for r in runs]),
        "srp_train": _spread([r["srp_train"] for r in runs]),
        "mcr_final": _spread([r["mcr_final"] for r in runs]),
        "late_rise": {"median": round(float(np.median(known)), 3) if known else None,
                      "by_seed": [None if v is None else round(v, 3) for v in rises]},
    }
    entry["plateau"] = entry["late_rise"]["median"] is not None and entry["late_rise"]["median"] <= PLATEAU_LATE_RISE
    if sites > 1:  # each site's robots alone: the mean over seeds of each seed's site SRP
        for key, start in (("srp_final_by_site", "evaluation"), ("srp_final_track_by_site", "evaluation_track")):
            by_site = np.asarray([r[start]["srp_mean_by_site"] for r in runs], dtype=float)
            entry[key] = [round(float(v), 3) for v in by_site.mean(axis=0)]
    return entry


def log_slope(n: list[int], values: list[float]) -> float:
    return float(np.polyfit(np.log(n), np.log(values), 1)[0])


def alpha(by_seed: dict[int, list[int | None]], rng: np.random.Generator, resamples: int = BOOTSTRAP) -> dict[str, Any]:
    """Convergence ~ N^-alpha over N >= 2: the estimate from the medians, and a seed bootstrap's 95 % interval."""
    sizes = sorted(n for n in by_seed if n >= 2)
    medians = {n: median_iteration(by_seed[n]) for n in sizes}
    fitted = [n for n in sizes if medians[n] is not None]
    estimate = -log_slope(fitted, [medians[n] for n in fitted]) if len(fitted) >= 2 else None
    draws, undefined = [], 0
    for _ in range(resamples if len(sizes) >= 2 else 0):  # a line needs two sizes
        resampled = [median_iteration(list(rng.choice(np.asarray(by_seed[n], dtype=object), len(by_seed[n]))))
                     for n in sizes]
        if any(m is None for m in resampled):
            undefined += 1
            continue
        draws.append(-log_slope(sizes, resampled))
    ci = [round(float(v), 3) for v in np.percentile(draws, [2.5, 97.5])] if draws else None
    return {"estimate": None if estimate is None else round(estimate, 3), "ci95": ci, "fitted_n": fitted,
            "resamples": resamples, "resamples_undefined": undefined}


def knee(medians: dict[int, float | None]) -> int | None:
    """The first N at which doubling to 2N gains less than half of what N / 2 -> N gained (iterations)."""
    sizes = sorted(medians)
    for before, n, after in zip(sizes, sizes[1:], sizes[2:]):
        if None in (medians[before], medians[n], medians[after]) or not before * 2 == n == after // 2:
            continue  # a never-converged median, or a size missing from a grid still running
        if medians[n] - medians[after] < 0.5 * (medians[before] - medians[n]):
            return n
    return None


def assemble(run_results: dict[str, dict[str, Any]], protocol: ScaleProtocol, *, quick: bool,
             command: str) -> dict[str, Any]:
    by_n: dict[str, dict[str, Any]] = {}
    missing = [spec.name for spec in plan(protocol) if spec.name not in run_results]
    for arm, (sizes, seeds) in arms(protocol).items():
        for n in sizes:
            if any(run_name(arm, n, s) in missing for s in seeds):
                continue  # an (arm, N) is reported once all its seeds have run
            runs = [run_results[run_name(arm, n, s)] for s in seeds]
            entry = _arm_at(runs, n, runs[0]["spec"]["changes"]["sites"])
            entry["config"] = arm_changes(arm, n, protocol)
            by_n.setdefault(str(n), {})[arm] = entry
    both = [n for n in protocol.agents if {"qrts", "independent"} <= set(by_n.get(str(n), {}))]
    qrts = {n: by_n[str(n)]["qrts"]["convergence_iteration"] for n in both}
    independent = {n: by_n[str(n)]["independent"]["convergence_iteration"] for n in both}
    speedup = {str(n): {"median": _ratio(independent[n]["median"], qrts[n]["median"]),
                        "by_seed": [_ratio(i, q) for i, q in zip(independent[n]["by_seed"], qrts[n]["by_seed"])]}
               for n in both}
    fitted = alpha({n: qrts[n]["by_seed"] for n in both}, np.random.default_rng(0))
    big, one_site = max(protocol.agents), protocol.site_size
    srp_big, srp_site = (by_n.get(str(n), {}).get("qrts", {}).get("srp_final", {}).get("mean") for n in (big, one_site))
    gap = None if srp_big is None or srp_site is None else round(srp_site - srp_big, 3)
    goals = {
        "sharing": {"rule": f"speed-up >= {SHARING_ANCHOR} at every N >= 4",
                    "short": {n: s["median"] for n, s in speedup.items()
                              if int(n) >= 4 and (s["median"] is None or s["median"] < SHARING_ANCHOR)}},
        "alpha": {"rule": "alpha > 0 with its 95 % interval above 0",
                  "met": fitted["ci95"] is not None and fitted["estimate"] is not None and fitted["estimate"] > 0
                  and fitted["ci95"][0] > 0},
        "sites_srp": {"rule": f"qrts at {big} on {protocol.sites(big)} sites within {SRP_GAP_POINTS:g} points of qrts "
                              f"at {one_site} in one arena (arena start)",
                      "gap_points": gap, "met": None if gap is None else gap <= SRP_GAP_POINTS},
    }
    goals["sharing"]["met"] = not goals["sharing"]["short"] if len(both) == len(protocol.agents) else None
    if len(both) < len(protocol.agents):
        goals["alpha"]["met"] = None  # judged on the whole grid only
    return {
        "schema": SCALE_SCHEMA,
        "command": command,
        "quick": quick,
        "protocol": dataclasses.asdict(protocol),
        "rules": {"plateau_late_rise": PLATEAU_LATE_RISE, "bootstrap": BOOTSTRAP, "srp_gap_points": SRP_GAP_POINTS,
                  "sharing_anchor": SHARING_ANCHOR, "fleet_links": FLEET_LINKS},
        "host": socket.gethostname(),
        "cpu_s": round(sum(r["train_wall_s"] + r["evaluation"]["wall_s"] + r["evaluation_track"]["wall_s"]
                           for r in run_results.values()), 1),
        "complete": not missing,
        "n": by_n,
        "sharing_speedup": speedup,
        "alpha": fitted,
        "knee": knee({n: qrts[n]["median"] for n in both}),
        "goals": goals,
        "missing_runs": missing,
        "runs": run_results,
    }
