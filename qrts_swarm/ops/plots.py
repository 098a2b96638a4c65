"""The paper's figures drawn from results.json alone (ops/analysis/experiments.py writes it), matplotlib Agg.

    write_figures(results, Path("docs/figures"))   # every figure the results hold data for

Fig. 6/7 (MCR over step delays), Fig. 8 (MCR over 1/4/8 agents, with convergence), Fig. 9 (SRP
per episode), Table 2 (as a PNG table, ours beside the paper's), Fig. 10 (dynamic track).
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from qrts_swarm.core.tracks import create_track  # noqa: E402
from qrts_swarm.engine.rundir import atomic_write_bytes  # noqa: E402


def write_figures(results: dict[str, Any], out: Path) -> list[Path]:
    """Write the PNG of every experiment in `results` into `out`; returns the paths written."""
    draw = {"step-delay-1": _step_delays, "step-delay-4": _step_delays, "agents": _agents, "srp": _srp,
            "table2": _table2, "dynamic": _dynamic}
    written = []
    for name, experiment in results["experiments"].items():
        fig = draw[name](results, [results["runs"][r] for r in experiment["runs"]], experiment)
        path = out / experiment["figure"]
        _save(fig, path)
        written.append(path)
    return written


def _save(fig: plt.Figure, path: Path) -> None:
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _mcr_axes(ax: plt.Axes, runs: list[dict[str, Any]], label) -> None:
    for run in runs:
        ax.plot(run["mcr_iteration"], run["mcr_smoothed"], lw=1.3, label=label(run))
    windows = sorted({run["mcr_window"] for run in runs})
    ax.set_xlabel("iteration")
    ax.set_ylabel("MCR (movmean, k = " + " / ".join(f"{k:,}" for k in windows) + ")")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def _step_delays(results, runs, experiment) -> plt.Figure:
    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=110)
    _mcr_axes(ax, runs, lambda r: f"D = {r['spec']['step_delay']}")
    agents = runs[0]["spec"]["agents"]
    ax.set_title(f"{experiment['paper']}: MCR, {agents} agent{'s' * (agents > 1)}, step delay D")
    return fig


def _agents(results, runs, experiment) -> plt.Figure:
    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=110)

    def label(run):
        c = run["convergence_iteration"]
        return f"{run['spec']['agents']} agent(s), converged at {c:,}" if c is not None else \
            f"{run['spec']['agents']} agent(s), not converged"

    _mcr_axes(ax, runs, label)
    for line, run in zip(ax.get_lines(), runs):
        if run["convergence_iteration"] is not None:
            ax.axvline(run["convergence_iteration"], color=line.get_color(), ls="--", lw=0.8)
    ax.set_title(f"{experiment['paper']}: MCR over agents, D = 1 (dashed: convergence iteration)")
    return fig


def _srp(results, runs, experiment) -> plt.Figure:
    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=110)
    episodes = results["protocol"]["srp_episodes"]
    for run in runs:
        curve = run["srp_per_episode"][:episodes]
        ax.plot(np.arange(1, len(curve) + 1), curve, lw=1.3, marker=".", ms=3, label=f"{run['spec']['agents']} agent(s)")
    ax.set_xlabel("training episode (5000 iterations in the paper)")
    ax.set_ylabel("SRP per episode (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{experiment['paper']}: SRP over the first {episodes} training episodes, D = 1")
    return fig


def _table2(results, runs, experiment) -> plt.Figure:
    rows = []
    for run in runs:
        n = str(run["spec"]["agents"])
        ours, paper = run.get("evaluation"), results["paper"]["srp_final"][n]
        rows.append([n, f"{ours['srp_mean']:.2f} ± {ours['srp_std']:.2f} %" if ours else "not evaluated",
                     f"{paper['mean']:.2f} ± {paper['std']:.2f} %"])
    episodes = runs[0].get("evaluation", {}).get("episodes", 0)
    fig, ax = plt.subplots(figsize=(6, 1.2 + 0.35 * len(rows)), dpi=110)
    ax.axis("off")
    table = ax.table(cellText=rows, colLabels=["agents", f"ours ({episodes} greedy episodes)", "paper (Table 2)"],
                     loc="center", cellLoc="center")
    table.scale(1, 1.5)
    ax.set_title(f"{experiment['paper']}: final SRP after training, D = 1")
    return fig


def _dynamic(results, runs, experiment) -> plt.Figure:
    fig, axes = plt.subplots(len(runs), 2, figsize=(11, 3.8 * len(runs)), dpi=100, squeeze=False)
    for (arena_ax, curve_ax), run, panel in zip(axes, runs, "ab"):
        spec, dyn = run["spec"], run["dynamic"]
        for name, style in ((spec["track"], "-"), (spec["switch_to"], "--")):
            track = create_track(name)
            for border in (track.inner, track.outer):
                closed = np.vstack([border, border[:1]])
                arena_ax.plot(closed[:, 0], closed[:, 1], "k" + style, lw=1)
        xy = np.asarray(dyn["trajectory_xy"])  # (P, 2, A)
        cut = dyn["trajectory_switch_index"]
        for a in range(xy.shape[2]):
            arena_ax.plot(xy[:cut, 0, a], xy[:cut, 1, a], color="tab:blue", lw=0.6, alpha=0.7)
            arena_ax.plot(xy[cut:, 0, a], xy[cut:, 1, a], color="tab:red", lw=0.6, alpha=0.7)
        arena_ax.set(xlim=(-1.6, 1.6), ylim=(-1, 1), aspect="equal")
        arena_ax.set_title(f"({panel}) {spec['track']} (solid) -> {spec['switch_to']} (dashed)\n"
                           "one run's robots: blue before, red after the switch", fontsize=9)
        curve_ax.plot(dyn["iteration"], dyn["srp"], color="tab:green", lw=0.8, label="SRP (% of agents inside)")
        curve_ax.set_ylim(-2, 102)
        curve_ax.set_xlabel("iteration of the evaluation run")
        curve_ax.set_ylabel("SRP (%)")
        curve_ax.axvline(dyn["switch_iteration"], color="k", ls=":", lw=1)
        mcr_ax = curve_ax.twinx()
        mcr_ax.plot(dyn["iteration"], dyn["mcr"], color="tab:purple", lw=0.8, label="MCR")
        mcr_ax.set_ylabel("MCR")
        curve_ax.set_title(f"({panel}) SRP, last quarter of each half: {dyn['srp_first_track_settled']:.1f} % "
                           f"before, {dyn['srp_second_track_settled']:.1f} % after the switch", fontsize=9)
        lines = curve_ax.get_lines()[:1] + mcr_ax.get_lines()
        curve_ax.legend(lines, [ln.get_label() for ln in lines], fontsize=8, loc="lower left")
    fig.suptitle(f"{experiment['paper']}: dynamic track, 4 agents, D = 1, greedy from the trained tables")
    return fig


# ---- the reproduction study (ops/analysis/study.py) ---------------------------------------------------

STUDY_FIGURES = {"readings": "study_readings.png", "sharing": "study_sharing.png",
                 "certificates": "study_certificates.png", "srp": "study_srp.png", "table2": "study_table2.png"}


def write_study_figures(results: dict[str, Any], out: Path) -> list[Path]:
    """The study's PNGs (STUDY_FIGURES) into `out`: curves as the median over seeds, the min-max band shaded."""
    draw = {"readings": lambda: _study_mcr(results, ["text", "figures"], (1, 4, 8), "the two readings of epsilon"),
            "sharing": lambda: _study_mcr(results, ["figures", "figures_independent"], (4, 8),
                                          "Q-RTS against independent learners (figures' reading)", single="figures"),
            "certificates": lambda: _study_mcr(results, ["figures", "figures_cert2", "figures_local"], (4, 8),
                                               "the certificate arms (figures' reading)"),
            "srp": lambda: _study_srp(results), "table2": lambda: _study_table2(results)}
    written = []
    for key, name in STUDY_FIGURES.items():
        _save(draw[key](), out / name)
        written.append(out / name)
    return written


def _seed_runs(results: dict[str, Any], arm: str, agents: int) -> list[dict[str, Any]]:
    return [results["runs"][f"{arm}_a{agents}_s{seed}"] for seed in results["arms"][arm]["seeds"]]


def _band(ax: plt.Axes, x: Any, curves: list[list[float]], label: str, color: str | None = None) -> str:
    stacked = np.asarray(curves, dtype=float)
    (line,) = ax.plot(x, np.median(stacked, axis=0), lw=1.3, label=label, color=color)
    ax.fill_between(x, stacked.min(axis=0), stacked.max(axis=0), color=line.get_color(), alpha=0.18, lw=0)
    return line.get_color()


def _study_mcr(results, arms: list[str], agents: tuple[int, ...], title: str, single: str | None = None) -> plt.Figure:
    fig, axes = plt.subplots(1, len(agents), figsize=(5.2 * len(agents), 4.0), dpi=110, squeeze=False)
    for ax, n in zip(axes[0], agents):
        if single is not None:
            runs = _seed_runs(results, single, 1)
            _band(ax, runs[0]["mcr_iteration"], [r["mcr_smoothed"] for r in runs], "1 agent", color="0.55")
        for arm in arms:
            runs = _seed_runs(results, arm, n)
            median = results["arms"][arm]["convergence_iteration"][str(n)]["median"]
            color = _band(ax, runs[0]["mcr_iteration"], [r["mcr_smoothed"] for r in runs],
                          f"{arm} (convergence {f'{median:,.0f}' if median is not None else 'none'})")
            if median is not None:
                ax.axvline(median, color=color, ls="--", lw=0.8)
        ax.set_title(f"{n} agent{'s' * (n > 1)}", fontsize=10)
        ax.set_xlabel("iteration")
        ax.set_ylabel(f"MCR (movmean, k = {runs[0]['mcr_window']:,})")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    seeds = len(results["arms"][arms[0]]["seeds"])
    fig.suptitle(f"MCR, {title}: median over {seeds} seeds, min-max band; dashed = median convergence (90 % of the rise)",
                 fontsize=10)
    return fig


def _study_srp(results) -> plt.Figure:
    episodes = results["protocol"]["srp_episodes"]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.0), dpi=110)
    for ax, n in zip(axes, (1, 4, 8)):
        for arm in ("text", "figures"):
            runs = _seed_runs(results, arm, n)
            _band(ax, np.arange(1, episodes + 1), [r["srp_per_episode"][:episodes] for r in runs], arm)
        target = {"1": 90, "4": 93, "8": 98}[str(n)]
        ax.axhline(target, color="k", ls=":", lw=0.8, label=f"paper's Fig. 9 ({target} %)")
        ax.set(title=f"{n} agent{'s' * (n > 1)}", xlabel="training episode", ylabel="SRP (%)", ylim=(0, 102))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("Fig. 9 over seeds: training SRP per episode, median and min-max band", fontsize=10)
    return fig


def _study_table2(results) -> plt.Figure:
    rows = []
    for arm, summary in results["arms"].items():
        for key, start in (("srp_final", "arena"), ("srp_final_track", "track")):
            for n, entry in summary.get(key, {}).items():
                rows.append((f"{arm}\n{n} ag., {start}", entry, results["paper"]["srp_final"][n]["mean"]))
    fig, ax = plt.subplots(figsize=(max(8.0, 0.55 * len(rows)), 4.6), dpi=110)
    for i, (_, entry, paper) in enumerate(rows):
        ax.errorbar(i, entry["mean"], yerr=entry["std"], fmt="o", color="tab:blue", capsize=3)
        ax.plot(np.full(len(entry["by_seed"]), i + 0.18), entry["by_seed"], ".", color="tab:gray", ms=4)
        ax.plot(i, paper, "*", color="tab:red", ms=8)
    ax.set_xticks(range(len(rows)), [r[0] for r in rows], fontsize=6, rotation=90)
    ax.set_ylabel("final SRP, greedy (%)")
    ax.set_title("Table 2 over seeds: mean ± std across seeds (blue), each seed (grey), the paper (red star)", fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    return fig
