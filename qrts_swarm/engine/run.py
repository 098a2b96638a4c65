"""`qrts-swarm run --engine inprocess`: train the whole swarm in this process and write the run
directory. The bus launcher writes the same files through the same functions."""

from __future__ import annotations

import signal
import socket
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from qrts_swarm.core.config import Config
from qrts_swarm.core.metrics import curve_figures, mcr, srp
from qrts_swarm.engine import rundir
from qrts_swarm.engine.train import TrainResult, train


POSE_EVERY = 10  # ticks between recorded poses: a 1M-tick run keeps 100k samples, 1.2 MB per robot


def new_run_id() -> str:
    return time.strftime("r%Y%m%d-%H%M%S-") + uuid.uuid4().hex[:6]


def run_status(completed: bool, interrupted: bool) -> str:
    """summary.json "status": "interrupted" (Ctrl-C, whatever was run), "completed" (every planned tick),
    else "failed" (it ended short by itself)."""
    return "interrupted" if interrupted else "completed" if completed else "failed"


def summarize(result: TrainResult, *, run_id: str, engine: str, members: list[dict[str, Any]],
              faults: list[dict[str, Any]] | None = None, bus: dict[str, Any] | None = None,
              interrupted: bool = False) -> dict[str, Any]:
    """summary.json (docs/design.md, "The run directory") of a finished or interrupted run."""
    cfg = result.config
    completed = result.ticks == cfg.episodes * cfg.iterations
    curve = mcr(result.rewards) if result.ticks else np.zeros(0)
    window = rundir.smoothing_window(cfg.agents, result.ticks)
    _, figures = curve_figures(curve, window)
    return {
        "schema": rundir.SUMMARY_SCHEMA,
        "run_id": run_id,
        "engine": engine,
        "aggregation": cfg.aggregation,
        "clock": cfg.clock,
        "seed": cfg.seed,
        "agents": cfg.agents,
        "iterations": result.ticks,
        "episodes_planned": cfg.episodes,
        "episodes_completed": result.ticks // cfg.iterations,
        "iterations_per_episode": cfg.iterations,
        "completed": completed,
        "interrupted": interrupted,
        "status": run_status(completed, interrupted),
        "wall_s": round(result.wall_s, 3),
        "ticks_per_s": round(result.ticks / result.wall_s, 1) if result.wall_s > 0 else None,
        "mcr_final": figures["mcr_final"],
        "mcr_window": window,
        "convergence_iteration": figures["convergence_iteration"],
        "convergence_iteration_settled": figures["convergence_iteration_settled"],
        "success_rate": srp(result.inside) if result.ticks else None,
        "srp_last_episode": _srp_last_episode(result),
        "sites": _per_site(result),
        "q_swarm_sha256": rundir.q_swarm_sha256(result.q_swarm),
        "q_local_sha256": [rundir.q_swarm_sha256(q) for q in result.q_local],
        "members": members,
        "violations": result.violations,
        "certificate": result.certificate,
        "avoidance_share": float(result.avoiding.mean()) if result.ticks else None,
        "faults": faults or [],
        "bus": bus or {},
        "host": socket.gethostname(),
    }


def _srp_last_episode(result: TrainResult, agents: np.ndarray | slice = slice(None)) -> float | None:
    """Eq. 5 over the last episode run (whole or, for an interrupted run, the part of it that ran), of `agents`."""
    if not result.ticks:
        return None
    iterations = result.config.iterations
    return srp(result.inside[(result.ticks - 1) // iterations * iterations:result.ticks, agents])


def _per_site(result: TrainResult) -> list[dict[str, Any]]:
    """Each site's robots and SRP (whole run, last episode): the pooled figures above, one arena at a time."""
    site = result.site if result.site is not None else np.zeros(result.inside.shape[1], dtype=np.int64)
    return [{"site": s, "agents": int(mask.sum()),
             "success_rate": srp(result.inside[:, mask]) if result.ticks else None,
             "srp_last_episode": _srp_last_episode(result, mask)}
            for s, mask in ((s, site == s) for s in range(result.config.sites))]


def verdict(summary: dict[str, Any]) -> str:
    """The end of a run in words: converged or not, by the declared rule (metrics.convergence_iteration), and
    the last episode's SRP."""
    if not summary.get("iterations"):
        return "no tick ran"
    it = summary.get("convergence_iteration")
    learned = (f"converged at iteration {it:,} (the smoothed MCR made 90 % of its rise)" if it is not None else
               "did not converge (the smoothed MCR did not rise)")
    sites = summary.get("sites") or []
    per_site = (" (by site: " + " / ".join(f"{s['srp_last_episode']:.1f}" for s in sites) + " %)"
                if len(sites) > 1 else "")
    return (f"{learned}; the last episode's SRP: {summary['srp_last_episode']:.1f} % of robot-iterations on the "
            f"track{per_site}")


def write_results(out: Path, result: TrainResult, summary: dict[str, Any]) -> None:
    """Everything but run.json: summary, rewards, tables and poses (if recorded): data only; the
    `run` command draws the pictures from them (ops.analysis.figures.run_directory_pictures)."""
    meta = {"run_id": summary["run_id"], "ticks": result.ticks, "config": result.config.to_dict()}
    rundir.save_tables(out / "tables.npz", result.q_swarm, meta, q_local=result.q_local)
    rundir.write_rewards(out / "rewards.npz", result.rewards, result.inside)
    if result.pose_samples is not None:
        rundir.write_poses(out / "poses.npz", result.pose_samples, result.pose_every, result.avoiding)
    rundir.write_json(out / "summary.json", summary)


def run_inprocess(cfg: Config, out: Path, *, run_id: str | None = None, progress: bool = True) -> dict[str, Any]:
    """Train in this process, writing run.json first and the rest at the end (also on Ctrl-C)."""
    cfg.validate()
    run_id = run_id or new_run_id()
    out.mkdir(parents=True, exist_ok=True)
    rundir.write_json(out / "run.json", {"schema": "qrts-swarm/run/1", "run_id": run_id, "engine": "inprocess",
                                         "endpoint": None, "config": cfg.to_dict()})
    interrupted = {"flag": False}

    def on_sigint(signum, frame):  # finish the tick, then stop and write what was learned
        interrupted["flag"] = True

    previous = signal.signal(signal.SIGINT, on_sigint)
    try:
        with ProgressBar(progress, cfg.episodes * cfg.iterations) as report:
            result = train(cfg, pose_every=POSE_EVERY, on_progress=report, stop=lambda: interrupted["flag"])
    finally:
        signal.signal(signal.SIGINT, previous)
    members = [{"id": f"a{i}", "joined_tick": 0, "left_tick": result.ticks} for i in range(cfg.agents)]
    summary = summarize(result, run_id=run_id, engine="inprocess", members=members, interrupted=interrupted["flag"])
    write_results(out, result, summary)
    return summary


class ProgressBar:
    """A rich progress bar with tick rate and MCR, or nothing."""

    def __init__(self, enabled: bool, total: int):
        self.enabled, self.total = enabled, total

    def __enter__(self):
        if not self.enabled:
            return None
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self.bar = Progress(TextColumn("[bold]training"), BarColumn(), MofNCompleteColumn(),
                            TextColumn("{task.fields[rate]:>7} ticks/s  MCR {task.fields[mcr]}"),
                            TimeRemainingColumn(), transient=False)
        self.bar.__enter__()
        self.task = self.bar.add_task("train", total=self.total, rate="-", mcr="-")
        self.t0, self.last = time.perf_counter(), 0

        def report(tick: int, recent_mcr: float) -> None:
            rate = tick / max(time.perf_counter() - self.t0, 1e-9)
            self.bar.update(self.task, completed=tick, rate=f"{rate:,.0f}", mcr=f"{recent_mcr:+.3f}")

        return report

    def __exit__(self, *exc):
        if self.enabled:
            self.bar.__exit__(*exc)
        return False
