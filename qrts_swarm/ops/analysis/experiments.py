"""The paper's experiments (Canese et al. 2024, §2.6 and §3) as data, and one runner.

    results = run_experiments(["paper"], out=Path("runs/paper"))            # the full protocol
    results = run_experiments(["table2"], out=Path("runs/t2"), quick=True)  # smoke-test sizes

Every experiment is a list of runs (RunSpec). A run trains one configuration with
engine.train and, if asked, evaluates its trained tables afterwards (Table 2, Fig. 10); runs that
several experiments share (the D = 1 runs of Figs. 6-9 and Table 2) are run once. Runs go to an
executor (ops/analysis/executors.py: this machine's spawned worker processes, or a Ray cluster), largest
first; each worker sends back only small data: the movmean-smoothed MCR downsampled, per-episode SRP, the
evaluation figures and the tables' sha256. The figures
(ops/analysis/figures.py) and results.json are drawn from those results alone, so `report` can redraw them.
Each finished run is also written to <out>/runs/<name>.json: the same command run again after an
interruption (Ctrl-C, a crash, a reboot) redoes only the runs that had not finished.

Design decisions (docs/results.md repeats them):
- Table 2: the trained local tables of the 1/4/8-agent D = 1 runs warm-start
  EVALUATION episodes of `iterations` ticks with epsilon = 0 (training=False), from new random
  poses (seed + EVALUATION_SEED_OFFSET); SRP (eq. 5) per episode, mean +- std (ddof 1, MATLAB std).
- Fig. 10 (dynamic track): 4 agents, D = 1, trained on the first track (dynamic_train_episodes),
  then `dynamic_repeats` evaluation runs of 2 x iterations ticks, epsilon 0, with the track
  switched in the middle of each run without a reset, so the robots are on the old track when it
  moves (the paper's "in the middle of the simulation"). Per-iteration MCR and SRP are means over
  agents and repeats.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from qrts_swarm import __version__
from qrts_swarm.core.config import Config, LearningConfig
from qrts_swarm.core.metrics import curve_figures, mcr, srp, srp_per_episode
from qrts_swarm.core.tracks import create_track
from qrts_swarm.engine import rundir
from qrts_swarm.ops.analysis import executors
from qrts_swarm.ops.analysis.executors import Job

RESULTS_SCHEMA = "qrts-swarm/experiments/1"
EVALUATION_SEED_OFFSET = 1  # evaluation episodes start from poses the training never saw
CURVE_POINTS = 500  # points kept of each smoothed MCR curve: a 1M curve at k >= 15,000 loses nothing
TRAJECTORY_POINTS = 400  # poses kept of each robot's Fig. 10 trajectory
JOBS = 2  # worker processes unless told: one per core of the 2-core machines the documented runs use
# Cost model for ordering runs and estimating wall time: seconds per tick = base + per agent, a
# least-squares fit to the ticks/s of the full paper run's configurations (docs/results.md, two workers).
SECONDS_PER_TICK = (8.1e-5, 1.6e-5)

# The paper's figures, to print beside ours (Table 2; §3.3; §3.4).
PAPER = {
    "srp_final": {"1": {"mean": 92.66, "std": 1.83}, "4": {"mean": 98.29, "std": 1.12},
                  "8": {"mean": 99.63, "std": 0.49}},
    "convergence_iteration": {"1": 1_000_000, "4": 650_000, "8": 500_000},
    "srp_landmarks": {"1": "improves after 30 episodes, reaches 90 % after 95",
                      "4": "improves after 15 episodes, reaches 93 %",
                      "8": "reaches 98 %, peaks after 45 episodes"},
}


@dataclass(frozen=True)
class Protocol:
    """The sizes of the experiments: the paper's (FULL) or a smoke test's (QUICK)."""

    iterations: int = 5000  # per episode ("simulation")
    episodes: int = 200  # 200 x 5000 = 1M iterations per configuration
    step_delays: tuple[int, ...] = (0, 1, 2, 3, 4, 5)  # Figs. 6-7
    srp_episodes: int = 100  # Fig. 9: the first 100 training episodes
    evaluation_episodes: int = 100  # Table 2
    dynamic_train_episodes: int = 100  # Fig. 10: training on the first track (500k ticks)
    dynamic_repeats: int = 10  # Fig. 10: evaluation runs of 2 x iterations, switch in the middle


FULL = Protocol()
QUICK = Protocol(iterations=1000, episodes=10, step_delays=(0, 1, 5), srp_episodes=10, evaluation_episodes=5,
                 dynamic_train_episodes=10, dynamic_repeats=2)


@dataclass(frozen=True)
class RunSpec:
    """One configuration to train (and, optionally, evaluate)."""

    name: str
    agents: int
    step_delay: int
    episodes: int
    iterations: int
    track: str = "ellipse"
    evaluation_episodes: int = 0  # Table 2: greedy episodes from the trained tables
    switch_to: str | None = None  # Fig. 10: the track that replaces `track` mid-run
    dynamic_repeats: int = 0
    seed: int = 0
    changes: dict = dataclasses.field(default_factory=dict)  # config changes over the base (a study arm)
    extra_evaluation_starts: tuple[str, ...] = ()  # Table 2 again from these Config.RESETS: "evaluation_<start>"

    def config(self) -> Config:
        cfg = Config(agents=self.agents, iterations=self.iterations, episodes=self.episodes, track=self.track,
                     seed=self.seed, aggregation="coordinator", learning=LearningConfig(step_delay=self.step_delay))
        return Config.from_dict(_merged(cfg.to_dict(), self.changes)) if self.changes else cfg

    def ticks(self) -> int:
        """Every tick this run simulates: training, evaluations and dynamic repeats."""
        evaluations = self.evaluation_episodes * (1 + len(self.extra_evaluation_starts))
        return self.iterations * (self.episodes + evaluations + 2 * self.dynamic_repeats)

    def estimated_s(self, ticks_per_s: dict[int, float] | None = None) -> float:
        rate = (ticks_per_s or {}).get(self.agents)
        if rate:
            return self.ticks() / rate
        return self.ticks() * (SECONDS_PER_TICK[0] + SECONDS_PER_TICK[1] * self.agents)


def _merged(base: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    """`base` with the (nested) keys of `changes` replaced."""
    merged = dict(base)
    for key, value in changes.items():
        merged[key] = _merged(base[key], value) if isinstance(value, dict) and isinstance(base.get(key), dict) else value
    return merged


# ---- the experiments, top to bottom ----------------------------------------------------------

def training_run(agents: int, step_delay: int, p: Protocol, seed: int, evaluate: bool = False) -> RunSpec:
    return RunSpec(f"agents{agents}_d{step_delay}", agents, step_delay, p.episodes, p.iterations, seed=seed,
                   evaluation_episodes=p.evaluation_episodes if evaluate else 0)


def dynamic_run(name: str, first: str, second: str, p: Protocol, seed: int) -> RunSpec:
    return RunSpec(name, 4, 1, p.dynamic_train_episodes, p.iterations, track=first, switch_to=second,
                   dynamic_repeats=p.dynamic_repeats, seed=seed)


@dataclass(frozen=True)
class Experiment:
    name: str
    paper: str  # where it is in the paper
    figure: str  # the PNG it draws
    summary: str  # one line for --help
    runs: Callable[[Protocol, int], list[RunSpec]]


EXPERIMENTS: dict[str, Experiment] = {e.name: e for e in [
    Experiment("step-delay-1", "Fig. 6", "fig6_step_delay_1.png",
               "1 agent, step delay D = 0..5: MCR (movmean k = 50,000)",
               lambda p, seed: [training_run(1, d, p, seed) for d in p.step_delays]),
    Experiment("step-delay-4", "Fig. 7", "fig7_step_delay_4.png",
               "4 agents (Q-RTS, coordinator), D = 0..5: MCR (k = 15,000)",
               lambda p, seed: [training_run(4, d, p, seed) for d in p.step_delays]),
    Experiment("agents", "Fig. 8", "fig8_agents.png",
               "1, 4, 8 agents at D = 1: MCR and convergence iteration",
               lambda p, seed: [training_run(n, 1, p, seed) for n in (1, 4, 8)]),
    Experiment("srp", "Fig. 9", "fig9_srp.png",
               "1, 4, 8 agents at D = 1: SRP per episode over the first 100 training episodes",
               lambda p, seed: [training_run(n, 1, p, seed) for n in (1, 4, 8)]),
    Experiment("table2", "Table 2", "table2.png",
               "final SRP mean +- std over 100 greedy episodes from the trained 1/4/8-agent tables",
               lambda p, seed: [training_run(n, 1, p, seed, evaluate=True) for n in (1, 4, 8)]),
    Experiment("dynamic", "Fig. 10", "fig10_dynamic.png",
               "4 agents, D = 1: the track moves far away (a) or changes shape (b) mid-run",
               lambda p, seed: [dynamic_run("dynamic_far", "far_a1", "far_a2", p, seed),
                                dynamic_run("dynamic_shape", "shape_b1", "shape_b2", p, seed)]),
]}
ALL = "paper"  # every experiment above


def plan(names: list[str], protocol: Protocol, seed: int) -> list[RunSpec]:
    """The runs the experiments need, each once (a shared run evaluates if any experiment asks), largest first."""
    selected = list(EXPERIMENTS) if ALL in names else names
    runs: dict[str, RunSpec] = {}
    for name in selected:
        for spec in EXPERIMENTS[name].runs(protocol, seed):
            known = runs.get(spec.name)
            if known is not None:
                spec = dataclasses.replace(known, evaluation_episodes=max(known.evaluation_episodes,
                                                                          spec.evaluation_episodes))
            runs[spec.name] = spec
    return sorted(runs.values(), key=lambda s: -s.estimated_s())


def estimate_wall_s(runs: list[RunSpec], jobs: int, ticks_per_s: dict[int, float] | None = None) -> float:
    """Wall time of `runs` on `jobs` workers, each in the order given to the first free worker (how the pool runs
    them; the plans give them largest first)."""
    free_at = [0.0] * max(1, jobs)
    for spec in runs:
        worker = free_at.index(min(free_at))
        free_at[worker] += spec.estimated_s(ticks_per_s)
    return max(free_at)


# ---- one run, in a worker process ------------------------------------------------------------

_report = executors.report  # a run's ticks, to the driver's progress bar


def execute(spec: RunSpec) -> dict[str, Any]:
    """Train `spec`, evaluate it if asked, and return its small summary (no (T, A) arrays)."""
    from qrts_swarm.engine.train import train  # here, not at the top: planning (--dry-run, --help) and the
    # report need not load the world behind train() (osqp, scipy, numba)

    cfg = spec.config()
    trained = train(cfg, on_progress=lambda tick, _: _report(spec.name, tick))
    window = rundir.smoothing_window(cfg.agents, trained.ticks)
    smoothed, figures = curve_figures(mcr(trained.rewards), window)
    converged = figures["convergence_iteration"]
    stride = max(1, trained.ticks // CURVE_POINTS)
    result: dict[str, Any] = {
        "spec": dataclasses.asdict(spec),
        "version": __version__,
        "ticks": trained.ticks,
        "train_wall_s": round(trained.wall_s, 3),
        "ticks_per_s": round(trained.ticks / trained.wall_s, 1),
        "mcr_window": window,
        "mcr_iteration": (np.arange(0, trained.ticks, stride) + 1).tolist(),  # 1-based, as on the paper's axes
        "mcr_smoothed": smoothed[::stride].round(5).tolist(),
        "mcr_final": round(figures["mcr_final"], 5),
        "convergence_iteration": converged,
        "convergence_reason": None if converged is not None else
        "the smoothed MCR does not rise from its first full window to its last 10 %",
        "convergence_iteration_settled": figures["convergence_iteration_settled"],
        "srp_train": round(srp(trained.inside), 3),
        "srp_per_episode": srp_per_episode(trained.inside, cfg.iterations).round(3).tolist(),
        "avoidance_share": round(float(trained.avoiding.mean()), 5),
        "violations": trained.violations,
        # the trained tables' fingerprints (as summary.json's): the same seed gives them on any executor
        "q_swarm_sha256": rundir.q_swarm_sha256(trained.q_swarm),
        "q_local_sha256": [rundir.q_swarm_sha256(q) for q in trained.q_local],
    }
    done = trained.ticks
    if spec.evaluation_episodes:
        result["evaluation"] = _evaluate(spec, cfg, trained.q_local, done)
        done += spec.evaluation_episodes * spec.iterations
        for start in spec.extra_evaluation_starts:
            result[f"evaluation_{start}"] = _evaluate(spec, cfg.replace(reset=start), trained.q_local, done)
            done += spec.evaluation_episodes * spec.iterations
    if spec.switch_to:
        result["dynamic"] = _dynamic(spec, cfg, trained.q_local, done)
    return result


def _evaluate(spec: RunSpec, cfg: Config, q_local: np.ndarray, done: int) -> dict[str, Any]:
    """Table 2: greedy episodes (epsilon 0) from the trained tables; SRP per episode, mean, std."""
    from qrts_swarm.engine.train import train  # (see execute)

    eval_cfg = cfg.replace(episodes=spec.evaluation_episodes, seed=cfg.seed + EVALUATION_SEED_OFFSET,
                           links=dataclasses.replace(cfg.links, churn_every=0))  # the trained learners, all of them
    evaluated = train(eval_cfg, training=False, q_init=q_local,
                      on_progress=lambda tick, _: _report(spec.name, done + tick))
    per_episode = srp_per_episode(evaluated.inside, eval_cfg.iterations)
    by_site = {}
    if cfg.sites > 1:  # each site's robots alone
        by_site["srp_mean_by_site"] = [
            round(float(srp_per_episode(evaluated.inside[:, evaluated.site == site], eval_cfg.iterations).mean()), 3)
            for site in range(cfg.sites)]
    return {
        "episodes": int(per_episode.size),
        "srp_per_episode": per_episode.round(3).tolist(),
        "srp_mean": round(float(per_episode.mean()), 3),
        "srp_std": round(float(per_episode.std(ddof=1)) if per_episode.size > 1 else 0.0, 3),
        **by_site,
        "wall_s": round(evaluated.wall_s, 3),
    }


def _dynamic(spec: RunSpec, cfg: Config, q_local: np.ndarray, done: int) -> dict[str, Any]:
    """Fig. 10: repeats of 2 x iterations ticks, greedy, the track switched in the middle of each."""
    half = spec.iterations
    length = 2 * half
    first, second = create_track(spec.track), create_track(str(spec.switch_to))
    schedule = {}
    for r in range(spec.dynamic_repeats):
        schedule[r * length] = first
        schedule[r * length + half] = second
    from qrts_swarm.engine.train import train  # (see execute)

    eval_cfg = cfg.replace(episodes=spec.dynamic_repeats, iterations=length, seed=cfg.seed + EVALUATION_SEED_OFFSET)
    evaluated = train(eval_cfg, training=False, q_init=q_local, track_schedule=schedule, record_poses=True,
                      on_progress=lambda tick, _: _report(spec.name, done + tick))
    # (R * L, A) -> (L, R * A): each iteration's row holds every agent of every repeat
    by_iteration = lambda x: np.moveaxis(x.reshape(spec.dynamic_repeats, length, -1), 0, 1).reshape(length, -1)
    inside = by_iteration(evaluated.inside)
    settled = half // 4  # the last quarter of each track's half: the behaviour it settled into
    stride = max(1, length // CURVE_POINTS)
    pose_stride = max(1, length // TRAJECTORY_POINTS)
    return {
        "switch_iteration": half,
        "iteration": (np.arange(0, length, stride) + 1).tolist(),
        "mcr": mcr(by_iteration(evaluated.rewards))[::stride].round(4).tolist(),
        "srp": srp_per_episode(inside, 1)[::stride].round(3).tolist(),  # eq. 5 over each single iteration
        "srp_first_track_settled": round(srp(inside[half - settled:half]), 3),
        "srp_second_track_settled": round(srp(inside[length - settled:]), 3),
        "trajectory_xy": evaluated.poses[:length:pose_stride, :2, :].round(3).tolist(),  # repeat 0, (P, 2, A)
        "trajectory_switch_index": half // pose_stride,
        "wall_s": round(evaluated.wall_s, 3),
    }


# ---- the runner ------------------------------------------------------------------------------

def run_experiments(names: list[str], out: Path, *, quick: bool = False, seed: int = 0, jobs: int = JOBS,
                    progress: bool = True, command: str = "", executor: executors.Executor | None = None
                    ) -> dict[str, Any]:
    """Run the experiments `names` (or "paper" = all), write their PNGs and results.json into `out`."""
    from qrts_swarm.ops.analysis import figures

    unknown = [n for n in names if n not in EXPERIMENTS and n != ALL]
    if unknown:
        raise ValueError(f"unknown experiment {unknown[0]!r}; use one of {', '.join([*EXPERIMENTS, ALL])}")
    protocol = QUICK if quick else FULL
    runs = plan(names, protocol, seed)
    start = time.perf_counter()
    executor = executor or executors.LocalExecutor(jobs)
    run_results, reused = run_resumable(runs, out / "runs", jobs, progress, executor=executor)
    wall_s = time.perf_counter() - start

    experiments = list(EXPERIMENTS) if ALL in names else names
    results = assemble(run_results, experiments, protocol, quick=quick, seed=seed, jobs=jobs, wall_s=wall_s,
                       command=command)
    results["reused_runs"] = reused  # finished by an earlier, interrupted invocation: not in wall_s
    results["executor"] = executor.describe()
    out.mkdir(parents=True, exist_ok=True)
    figures.write_figures(results, out)
    rundir.write_json(out / "results.json", results)
    return results


def finished_run(run_dir: Path, spec: RunSpec) -> dict[str, Any] | None:
    """The result an earlier invocation wrote to <run_dir>/<name>.json for this exact spec and package
    version, or None (absent, another spec or version, or unreadable: the run is done again)."""
    path = run_dir / f"{spec.name}.json"
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    as_saved = json.loads(json.dumps(dataclasses.asdict(spec)))  # tuples read back as lists
    if not isinstance(saved, dict) or saved.get("version") != __version__ or saved.get("spec") != as_saved:
        return None
    return saved


def run_resumable(runs: list[RunSpec], run_dir: Path, jobs: int, progress: bool, *,
                  executor: executors.Executor | None = None) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """Every run's result, in `runs` order: those an earlier invocation finished (<run_dir>/<name>.json) read
    back, the others run by `executor` (default: `jobs` local workers). Returns (results by name, the names
    read back)."""
    reused = {spec.name: done for spec in runs if (done := finished_run(run_dir, spec)) is not None}
    fresh = run_jobs([run_job(spec) for spec in runs if spec.name not in reused],
                     executor or executors.LocalExecutor(jobs), progress, run_dir)
    return {spec.name: reused.get(spec.name) or fresh[spec.name] for spec in runs}, sorted(reused)


def run_job(spec: RunSpec) -> Job:
    """`spec` as an executor's job: execute(spec) in one process, on one CPU."""
    return Job(spec.name, execute, (spec,), spec.ticks())


def run_jobs(jobs: list[Job], executor: executors.Executor, progress: bool, run_dir: Path | None = None,
             note: Callable[[dict[str, Any]], str] = lambda r: f"{r['ticks_per_s']:,.0f} ticks/s"
             ) -> dict[str, dict[str, Any]]:
    """Every job through `executor`, with one progress bar per run and a total. Each finished run is written
    to <run_dir>/<name>.json at once (atomically), here on the driver: an interrupted invocation, run again
    with the same --out, does only the runs that had not finished. `note`: the log line's end (--quiet)."""
    results: dict[str, dict[str, Any]] = {}
    with _Bar(progress, jobs) as bar, contextlib.closing(executor.completed(jobs, bar.update)) as finished:
        for job, result in finished:  # closing(): an exception here cancels the executor's remaining runs
            results[job.name] = result
            if run_dir is not None:
                rundir.write_json(run_dir / f"{job.name}.json", result)
            bar.update(job.name, job.ticks)
            if not progress:  # a log line per finished run, for runs in the background
                print(f"{time.strftime('%H:%M:%S')} done {job.name} ({len(results)}/{len(jobs)}, {note(result)})",
                      flush=True)
    return results


class _Bar:
    """A rich progress bar: the total over all runs (with its ETA), and one line per run (or nothing)."""

    def __init__(self, enabled: bool, jobs: list[Job]):
        self.enabled, self.jobs = enabled, jobs
        self.done: dict[str, int] = {}

    def __enter__(self) -> "_Bar":
        if self.enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, \
                TimeRemainingColumn

            self.progress = Progress(TextColumn("{task.description:<16}"), BarColumn(), MofNCompleteColumn(),
                                     TimeElapsedColumn(), TimeRemainingColumn())
            self.progress.__enter__()
            self.total = self.progress.add_task("all runs", total=sum(j.ticks for j in self.jobs))
            self.tasks = {j.name: self.progress.add_task(j.name, total=j.ticks, start=False) for j in self.jobs}
        return self

    def update(self, name: str, tick: int) -> None:
        self.done[name] = max(self.done.get(name, 0), tick)  # a retried run starts again from 0: keep its best
        if self.enabled:
            self.progress.start_task(self.tasks[name])  # a run's clock starts when its worker first reports
            self.progress.update(self.tasks[name], completed=self.done[name])
            self.progress.update(self.total, completed=sum(self.done.values()))

    def __exit__(self, *exc: Any) -> None:
        if self.enabled:
            self.progress.__exit__(*exc)


# ---- results.json ----------------------------------------------------------------------------

def assemble(run_results: dict[str, dict[str, Any]], experiments: list[str], protocol: Protocol, *, quick: bool,
             seed: int, jobs: int, wall_s: float, command: str) -> dict[str, Any]:
    """results.json: the headline figures (Fig. 8, Table 2), each experiment's runs and every run's summary."""
    results: dict[str, Any] = {
        "schema": RESULTS_SCHEMA,
        "command": command,
        "quick": quick,
        "protocol": dataclasses.asdict(protocol),
        "seed": seed,
        "jobs": jobs,
        "wall_s": round(wall_s, 1),
        "cpu_s": round(sum(r["train_wall_s"] + r.get("evaluation", {}).get("wall_s", 0.0)
                           + r.get("dynamic", {}).get("wall_s", 0.0) for r in run_results.values()), 1),
        "host": socket.gethostname(),
        "paper": PAPER,
        "experiments": {name: {"paper": EXPERIMENTS[name].paper, "figure": EXPERIMENTS[name].figure,
                               "runs": [s.name for s in EXPERIMENTS[name].runs(protocol, seed)]}
                        for name in experiments},
        "runs": run_results,
    }
    by_agents = {str(n): run_results.get(f"agents{n}_d1") for n in (1, 4, 8)}
    if any(by_agents.values()):
        results["convergence_iteration"] = {n: r and r["convergence_iteration"] for n, r in by_agents.items()}
        results["convergence_reason"] = {n: r and r["convergence_reason"] for n, r in by_agents.items()}
    evaluated = {n: r["evaluation"] for n, r in by_agents.items() if r and "evaluation" in r}
    if evaluated:
        results["srp_final"] = {n: {"mean": e["srp_mean"], "std": e["srp_std"], "episodes": e["episodes"]}
                                for n, e in evaluated.items()}
    if quick:  # project the full protocol from the rates measured here, under the same 2-worker load
        rates: dict[int, list[float]] = {}
        for r in run_results.values():
            rates.setdefault(r["spec"]["agents"], []).append(r["ticks_per_s"])
        measured = {agents: float(np.mean(v)) for agents, v in rates.items()}
        full_runs = plan([ALL], FULL, seed)
        results["full_run_estimate"] = {
            "wall_s": round(estimate_wall_s(full_runs, jobs, measured), 0),
            "ticks": sum(s.ticks() for s in full_runs),
            "ticks_per_s_measured": {str(k): round(v, 1) for k, v in sorted(measured.items())},
        }
    return results


def srp_landmarks(per_episode: list[float]) -> dict[str, Any]:
    """Fig. 9 landmarks of one SRP curve: first episode at >= 90 %, the peak and its episode (1-based)."""
    curve = np.asarray(per_episode, dtype=float)
    above = np.flatnonzero(curve >= 90.0)
    return {"first_episode_90": int(above[0]) + 1 if above.size else None,
            "peak": round(float(curve.max()), 2), "peak_episode": int(curve.argmax()) + 1,
            "last": round(float(curve[-1]), 2)}
