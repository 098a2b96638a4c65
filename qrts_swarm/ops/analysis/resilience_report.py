"""docs/resilience.md, its figures and docs/resilience.json from `experiment resilience`'s results.json.

    write_resilience_report(results, Path("docs/resilience.md"))

Each goal's verdict is a rule of issue 14, written before the data: p2p under 30 % loss ends within
2 points of the loss-free coordinator's greedy SRP and converges within 1.25x of its iterations; the
relay converges at least 1.6x faster than p2p at the shortest range where both converge; churn keeps
the final greedy SRP within 2 points of the churn-free run; a bus run under 30 % loss keeps at least
0.8 of the loss-free lockstep ticks/s. "What breaks first" is the first condition, in the order of the
tables, whose SRP falls more than 2 points below its loss-free reference.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from qrts_swarm.engine import rundir
from qrts_swarm.ops.analysis.resilience import LOSSES, MODES, RANGES, contract

RUN_COMMAND = "qrts-swarm experiment resilience --out runs/resilience"
REPORT_COMMAND = ("qrts-swarm experiment report --results docs/resilience_results.json --out docs/resilience.md")
GOALS = {"srp_gap_points": 2.0, "convergence_ratio": 1.25, "relay_speedup": 1.6, "churn_srp_gap_points": 2.0,
         "bus_loss30_tick_ratio": 0.8}


LINK_MODEL = """## The link model

A run's config section `links` (`qrts-swarm run --config FILE`, both engines; `--loss`, `--comm-range`
and `--staleness` are flags too), for example `{"aggregation": "p2p", "links": {"loss": 0.3}}`:

| key | default | meaning |
|---|---|---|
| `loss` | 0 | probability that one knowledge message (`q_rows`, `qsw_rows`) is lost on one link (sender, receiver) |
| `delay` | 0 | ticks a knowledge message takes: a row of tick u is used at tick u + delay |
| `comm_range` | 0 | p2p and relay: a row reaches only agents within this many metres of its sender at its tick (0 = any); robots of two sites (`--sites`) always reach each other, over the network joining the sites |
| `staleness` | 0 | K: agents decide at tick t on the rows of tick t - K; on the bus a row still missing then is skipped after 0.1 s (or at once when a later message of its sender is in), applied when it comes, and its sender's table re-fetched K ticks later |
| `partitions` | [] | `{"from": tick, "until": tick, "groups": [[-1, 0, 1], [2, 3]]}`: links between groups are cut in [from, until); nodes are agent indices, -1 the coordinator, a node in no group is alone |
| `site_loss` | [] | `{"sites": [a, b], "loss": p}`: messages between a robot of site a and one of site b (either way; a = b: inside site a) are lost with p instead of `loss`; robot i is in site i mod `sites`, the coordinator in none (two labs over a lossy internet link: `[{"sites": [0, 1], "loss": 0.3}]`) |
| `site_partitions` | [] | as `partitions`, with groups of sites: `{"from": 0, "until": 5000, "groups": [[0], [1]]}` cuts every link between the robots of sites 0 and 1 |
| `churn_every` | 0 | every this many ticks, `churn_fraction` (0.25) of the learners, the next ones in turn, are replaced by new learners with empty tables (the robot stays; the swarm keeps the old learner's rows until the new one overwrites them) |

Every drop is a hash of (seed, sender, receiver, message kind, tick) (`core/links.py`), so the in-process
engine and every bus process take the same decisions: a bus run under a fault schedule ends with its
in-process twin's tables (tests/test_links_bus.py), and no node waits for a row the model dropped.
`tick` and `act` (the robot's link to its body) are not subject to the model. The aggregations:
`coordinator` (the coordinator's Q_sw, eq. 3 over the rows it heard), `p2p` (each agent: eq. 3 over the
rows it heard of every peer), `relay` (DQ-RTS: p2p whose messages also forward, tagged with their origin
agent and origin tick, the rows the sender accepted at its previous tick and, in turn, the rows of one
state of every origin it holds; the newest row per origin and state wins, so an old row never overwrites
a newer one and a forged relayed row is bounded like a peer's own: |Q| <= the codec's bound, an origin
tick no later than the message's, a known member as origin, and it lasts only until the origin's next
row of that state). Forwarding the sender's eq. 3 view instead (the literal reading) would echo: eq. 3
keeps the largest magnitude, so a value two agents relay to each other could never fall again.
"""


def write_resilience_report(results: dict[str, Any], out: Path, figures: Path | None = None) -> Path:
    figures = figures or out.parent / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    drawn = draw_figures(results, figures)
    rel = Path(os.path.relpath(figures, out.parent)).as_posix()
    rundir.atomic_write_bytes(out, render(results, {k: f"{rel}/{v.name}" for k, v in drawn.items()}).encode())
    rundir.write_json(out.with_suffix(".json"), contract(results))
    return out


# ---- figures ---------------------------------------------------------------------------------------

def _curves(results: dict[str, Any], condition: str) -> tuple[np.ndarray, np.ndarray]:
    """(iterations, (seeds, points) smoothed MCR) of a condition's runs."""
    runs = [results["runs"][f"{condition}_s{s}"] for s in results["seeds"]]
    n = min(len(r["mcr_smoothed"]) for r in runs)
    return np.asarray(runs[0]["mcr_iteration"][:n]), np.array([r["mcr_smoothed"][:n] for r in runs])


def _panel(ax, results: dict[str, Any], lines: list[tuple[str, str]], title: str) -> None:
    for condition, label in lines:
        if f"{condition}_s{results['seeds'][0]}" not in results["runs"]:
            continue
        x, curves = _curves(results, condition)
        line, = ax.plot(x, np.median(curves, axis=0), label=label, lw=1.4)
        ax.fill_between(x, curves.min(axis=0), curves.max(axis=0), color=line.get_color(), alpha=0.15, lw=0)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("iteration")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def draw_figures(results: dict[str, Any], folder: Path) -> dict[str, Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = max(results["protocol"]["agents"])
    drawn = {}
    fig, axes = plt.subplots(1, 3, figsize=(14, 4), sharey=True)
    for ax, mode in zip(axes, MODES):
        _panel(ax, results, [(f"{mode}_a{n}_loss{loss:g}", f"loss {loss:.0%}") for loss in LOSSES], f"{mode}, {n} agents")
    axes[0].set_ylabel("MCR (movmean), median and min-max over seeds")
    drawn["loss"] = _save(fig, folder / "resilience_loss.png")
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, mode in zip(axes, ("p2p", "relay")):
        _panel(ax, results, [(f"{mode}_a{n}_loss0" if r == 0 else f"{mode}_a{n}_range{r:g}",
                              "unlimited" if r == 0 else f"{r:g} m") for r in RANGES], f"{mode}, {n} agents, range")
    axes[0].set_ylabel("MCR (movmean), median and min-max over seeds")
    drawn["range"] = _save(fig, folder / "resilience_range.png")
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, mode in zip(axes, ("p2p", "coordinator")):
        _panel(ax, results, [(f"{mode}_a{n}_steady", "no churn"), (f"{mode}_a{n}_churn", "churn")],
               f"{mode}, {n} agents, a quarter replaced every {results['protocol']['churn_every']:,}")
    axes[0].set_ylabel("MCR (movmean), median and min-max over seeds")
    drawn["churn"] = _save(fig, folder / "resilience_churn.png")
    return drawn


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---- the page --------------------------------------------------------------------------------------

def _it(value: float | None) -> str:
    return "never" if value is None else f"{value:,.0f}"


def _srp(c: dict[str, Any]) -> str:
    return f"{c['srp_final']['mean']:.2f} ± {c['srp_final']['std']:.2f}"


def _verdict(value: float | None, goal: float, higher_is_better: bool) -> str:
    if value is None:
        return "**not met**: a median convergence iteration is missing (that condition never converged)"
    met = value >= goal if higher_is_better else value <= goal
    return "**met**" if met else f"**not met**, by {abs(value - goal):.2f}"


def render(results: dict[str, Any], figures: dict[str, str]) -> str:
    c = results["conditions"]
    n = max(results["protocol"]["agents"])
    p = results["protocol"]
    lines = [
        "# Learning through bad links",
        "",
        "Does the swarm still learn when knowledge messages are lost, when robots hear only their neighbours, "
        "and when learners are replaced mid-run? Every figure on this page comes from",
        "",
        f"    {results['command'] or RUN_COMMAND}",
        f"    {REPORT_COMMAND}",
        "",
        f"({'quick sizes' if results['quick'] else 'the full grid'}: {len(results['runs'])} in-process runs, seeds "
        f"{', '.join(map(str, results['seeds']))}, {p['episodes'] * p['iterations']:,} iterations each "
        f"({p['churn_episodes'] * p['iterations']:,} for churn), {p['evaluation_episodes']} greedy episodes per seed; "
        f"{sum(i['wall_s'] for i in results.get('invocations', [])) / 60 or results['wall_s'] / 60:.1f} min on "
        f"{results['jobs']} workers over {len(results.get('invocations', [])) or 1} invocation(s), host {results['host']}: "
        "`invocations` in the results). The protocol was declared "
        "before the data in `qrts_swarm/ops/analysis/resilience.py`; the link model is described in the section "
        "\"The link model\" below.",
        "",
        "## Goals",
        "",
        "| goal | measured | verdict |",
        "|---|---|---|",
        f"| p2p at 30 % loss ends within 2 points of the loss-free coordinator's greedy SRP ({n} agents) | "
        f"{results['loss30']['srp_gap_points']:+.2f} points | {_verdict(results['loss30']['srp_gap_points'], 2.0, False)} |",
        f"| ... and converges within 1.25x of its iterations | {results['loss30']['convergence_ratio']}x | "
        f"{_verdict(results['loss30']['convergence_ratio'], 1.25, False)} |",
        "| the relay converges at least 1.6x faster than p2p at the shortest range where both converge | "
        + ("neither converges at any range" if results['relay_range_m'] is None else
           f"{results['relay_speedup']}x at {results['relay_range_m']} m (0 = unlimited)") + " | "
        f"{_verdict(results['relay_speedup'], 1.6, True)} |",
        f"| churn keeps the final greedy SRP within 2 points of the churn-free run (p2p) | "
        f"{results['churn_srp_gap_points']:+.2f} points | {_verdict(results['churn_srp_gap_points'], 2.0, False)} |",
        f"| a bus run at 30 % loss keeps at least 0.8 of the loss-free lockstep ticks/s (p2p) | "
        f"{results['bus_loss30_tick_ratio']} | {_verdict(results['bus_loss30_tick_ratio'], 0.8, True)} |",
        "",
        "Gaps are the reference minus the condition, in SRP points (positive: the condition is worse): the "
        "loss-free coordinator minus p2p at 30 % loss; p2p without churn minus p2p with it. Ratios: p2p's median "
        "convergence iteration at 30 % loss over the loss-free coordinator's (above 1: slower); the relay speed-up "
        "is p2p's median over the relay's (above 1: the relay is faster); the bus ratio is ticks/s at 30 % loss over "
        "ticks/s without loss, losses the link model knows (for losses it cannot know, see \"The bus under loss\"). "
        "The 2-point verdicts compare means over seeds; the std over seeds is in the tables. Greedy SRP: the share of robot-iterations inside the track in greedy episodes from "
        "the final tables (eq. 5); no rows travel while evaluating, so every mode is evaluated on eq. 3 over those "
        "tables and a condition shows only through what its learners learned. Convergence: the first iteration at which the smoothed MCR has made 90 % of its "
        "rise (`metrics.convergence_iteration`), median over seeds.",
        "",
        "## Loss",
        "",
        f"![MCR under loss]({figures['loss']})",
        "",
        "| mode | agents | " + " | ".join(f"loss {loss:.0%}" for loss in LOSSES) + " |",
        "|---|---|" + "---|" * len(LOSSES),
    ]
    for mode in MODES:
        for agents in p["agents"]:
            cells = [c[f"{mode}_a{agents}_loss{loss:g}"] for loss in LOSSES]
            lines.append(f"| {mode} | {agents} | " + " | ".join(
                f"{_srp(x)} %, conv. {_it(x['convergence_iteration']['median'])}" for x in cells) + " |")
    lines += ["", "Each cell: final greedy SRP (mean ± std over seeds) and the median convergence iteration.", "",
              "## Range: p2p against the relay", "", f"![MCR by range]({figures['range']})", "",
              "| range | p2p SRP | p2p conv. | relay SRP | relay conv. | p2p conv. / relay conv. |", "|---|---|---|---|---|---|"]
    for r in RANGES:
        suffix = "loss0" if r == 0 else f"range{r:g}"
        a, b = c[f"p2p_a{n}_{suffix}"], c[f"relay_a{n}_{suffix}"]
        ca, cb = a["convergence_iteration"]["median"], b["convergence_iteration"]["median"]
        ratio = "" if ca is None or cb is None or cb == 0 else f"{ca / cb:.2f}"
        lines.append(f"| {'unlimited' if r == 0 else f'{r:g} m'} | {_srp(a)} | {_it(ca)} | {_srp(b)} | {_it(cb)} | {ratio} |")
    lines += ["", "## Churn", "", f"![MCR with churn]({figures['churn']})", "",
              "| mode | no churn SRP | churn SRP | gap | no churn conv. | churn conv. |", "|---|---|---|---|---|---|"]
    for mode in ("p2p", "coordinator"):
        a, b = c[f"{mode}_a{n}_steady"], c[f"{mode}_a{n}_churn"]
        lines.append(f"| {mode} | {_srp(a)} | {_srp(b)} | {a['srp_final']['mean'] - b['srp_final']['mean']:+.2f} | "
                     f"{_it(a['convergence_iteration']['median'])} | {_it(b['convergence_iteration']['median'])} |")
    lines += ["", "## The bus under loss", "",
              f"One run per mode, {p['bus_agents']} agent processes, {p['bus_iterations']:,} ticks, against its "
              "in-process twin (same config, same seed):", "",
              "| mode | loss | bus ticks/s | in-process ticks/s | tables equal | deadline misses (world, agents) |",
              "|---|---|---|---|---|---|"]
    for name, run in sorted(results["bus"].items()):
        lines.append(f"| {run['aggregation']} | {run['loss']:.0%} | {run['bus_ticks_per_s']} | "
                     f"{run['inprocess_ticks_per_s']} | {'yes' if run['tables_equal'] else '**no**'} | "
                     f"{run['deadline_misses']}, {run['agents_missed']} |")
    lines += ["", "These are losses the link model knows, which no node waits for. Losses it cannot know (a real "
              "network: `qrts-swarm fault drop --rate 0.3 --channel q`) make exact lockstep wait out the barrier "
              "deadline for each; with `--staleness 1` the agents decide without the missing rows after a 0.1 s grace "
              "and re-fetch them (docs/operations.md has the measured ticks/s of both).", ""]
    lines += ["", "## What breaks first", ""] + _breaks_first(results) + ["", "## Reading these numbers", ""]
    lines += _reading(results) + ["", LINK_MODEL]
    return "\n".join(lines) + "\n"


def _reading(results: dict[str, Any]) -> list[str]:
    """What the tables cannot show by themselves: the seed spread against the goals, and identities by design."""
    c = results["conditions"]
    stds = [x["srp_final"]["std"] for x in c.values()]
    n = max(results["protocol"]["agents"])
    never = sorted(name for name, x in c.items() if None in x["convergence_iteration"]["by_seed"])
    return [
        f"- The std over seeds of the final greedy SRP is {min(stds):.2f} to {max(stds):.2f} points across the "
        "conditions, against goals of 2 points: a gap smaller than the spread is not a difference these seeds can "
        "show, in either direction.",
        "- With a perfect network, coordinator, p2p and relay are the same algorithm bit for bit (tests/test_links.py), "
        "so the loss 0 cells agree across modes; with churn, too, p2p and the coordinator keep the replaced "
        f"learner's rows the same way, so their churn rows agree: the {n}-agent churn table measures what is lost with "
        "a learner's own table (its view of the swarm stays), not the loss of the swarm's knowledge.",
        f"- Convergence iterations move a lot with the seed (each cell's five values are in the results' `by_seed`); "
        f"conditions with a seed that never converged: {', '.join(never) if never else 'none'}.",
    ]


def _breaks_first(results: dict[str, Any]) -> list[str]:
    c = results["conditions"]
    found = []
    for mode in MODES:
        for agents in results["protocol"]["agents"]:
            reference = c[f"{mode}_a{agents}_loss0"]["srp_final"]["mean"]
            for loss in LOSSES[1:]:
                gap = reference - c[f"{mode}_a{agents}_loss{loss:g}"]["srp_final"]["mean"]
                if gap > 2.0:
                    found.append(f"- {mode}, {agents} agents: first at {loss:.0%} loss ({gap:.2f} points below its "
                                 "loss-free SRP)")
                    break
            else:
                found.append(f"- {mode}, {agents} agents: nothing up to {LOSSES[-1]:.0%} loss (within 2 points)")
    n = max(results["protocol"]["agents"])
    for mode in ("p2p", "relay"):
        reference = c[f"{mode}_a{n}_loss0"]["srp_final"]["mean"]
        broken = [r for r in sorted(x for x in RANGES if x > 0)[::-1]
                  if reference - c[f"{mode}_a{n}_range{r:g}"]["srp_final"]["mean"] > 2.0]
        found.append(f"- {mode}, {n} agents, range: " + (f"breaks at {broken[0]:g} m (the longest range more than "
                                                         "2 points below unlimited)" if broken else
                                                         "within 2 points of unlimited at every range"))
    return found
