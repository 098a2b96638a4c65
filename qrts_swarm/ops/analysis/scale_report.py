"""docs/scale.md and its figures from the scale study's scale.json (ops/analysis/scale.py).

    write_scale_figures(results, Path("docs/figures"))
    write_scale_report(results, Path("docs/scale.md"))

Every verdict is a rule of scale.py's docstring, written before the data; the page quotes those rules from it,
so they exist once.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from qrts_swarm.engine.rundir import atomic_write_bytes
from qrts_swarm.ops.analysis import scale
from qrts_swarm.ops.analysis.figures import _band, _subplots, save_png

SCALE_FIGURES = {"convergence": "scale_convergence.png", "speedup": "scale_speedup.png",
                 "curves": "scale_curves.png", "table2": "scale_table2.png"}
SCALE_COMMAND = "qrts-swarm experiment scale --out runs/scale --jobs 2"
REPORT_COMMAND = "qrts-swarm experiment report --results docs/scale.json --out docs/scale.md"
ARM_STYLE = {"qrts": ("tab:blue", "o", "Q-RTS (coordinator)"), "independent": ("tab:orange", "s", "independent"),
             "crowd": ("tab:red", "^", "crowd: one arena"), "fleet": ("tab:green", "D", "fleet: relay, lossy sites")}


def _sizes(results: dict[str, Any]) -> list[int]:
    return list(results["protocol"]["agents"])


def _entry(results: dict[str, Any], arm: str, n: int) -> dict[str, Any] | None:
    return results["n"].get(str(n), {}).get(arm)


def _fit_line(results: dict[str, Any]) -> tuple[list[int], list[float]] | None:
    """The least-squares line of log(median convergence) on log(N) over the fitted N, to draw."""
    fitted = results["alpha"]["fitted_n"]
    if len(fitted) < 2:
        return None
    medians = [_entry(results, "qrts", n)["convergence_iteration"]["median"] for n in fitted]
    slope, intercept = np.polyfit(np.log(fitted), np.log(medians), 1)
    return fitted, list(np.exp(intercept) * np.asarray(fitted, dtype=float) ** slope)


# ---- figures -----------------------------------------------------------------------------------

def write_scale_figures(results: dict[str, Any], out: Path) -> list[Path]:
    draw = {"convergence": _convergence, "speedup": _speedup, "curves": _curves, "table2": _table2}
    return [save_png(draw[key](results), out / name) for key, name in SCALE_FIGURES.items()]


OFFSET = {"qrts": 1.0, "independent": 1.0, "crowd": 0.93, "fleet": 1.07}  # x nudges: arms at the same N side by side


def _n_axis(ax, results: dict[str, Any]) -> None:
    """A log-2 axis of robot counts, labelled with the counts themselves."""
    ax.set_xscale("log", base=2)
    ax.set_xticks(_sizes(results), [str(n) for n in _sizes(results)])
    ax.set_xlabel(f"robots N (one arena up to {results['protocol']['site_size']}, then sites of "
                  f"{results['protocol']['site_size']})")


def _points(ax, results, arm: str, key: str, scale_by_n: bool = False) -> None:
    colour, marker, label = ARM_STYLE[arm]
    sizes = [n for n in (_sizes(results) if arm in ("qrts", "independent") else
                         [results["protocol"]["crowd" if arm == "crowd" else "fleet"]])]
    xs, medians = [], []
    for n in sizes:
        entry = _entry(results, arm, n)
        if entry is None:  # not run yet
            continue
        factor = n if scale_by_n else 1
        seeds = [v * factor for v in entry[key]["by_seed"] if v is not None]
        ax.plot(np.full(len(seeds), n * OFFSET[arm]), seeds, marker, color=colour, alpha=0.3, ms=4)
        if entry[key]["median"] is not None:
            xs.append(n * OFFSET[arm])
            medians.append(entry[key]["median"] * factor)
    if xs:
        ax.plot(xs, medians, marker + ("-" if len(xs) > 1 else ""), color=colour, label=f"{label} (median)", ms=7)


def _convergence(results) -> Any:
    fig, axes = _subplots((11, 4.2), 1, 2)
    for ax, by_n, title in ((axes[0], False, "iterations to converge"), (axes[1], True, "agent experience (iterations x N)")):
        for arm in ARM_STYLE:
            _points(ax, results, arm, "convergence_iteration", scale_by_n=by_n)
        if not by_n and (line := _fit_line(results)) is not None:
            a = results["alpha"]
            ci = "" if a["ci95"] is None else f", 95 % [{a['ci95'][0]:.2f}, {a['ci95'][1]:.2f}]"
            ax.plot(line[0], line[1], "k--", lw=0.9, label=f"fit N^-alpha, alpha = {a['estimate']:.2f}{ci}")
        _n_axis(ax, results)
        ax.set_yscale("log")
        ax.set(ylabel=title, title=title)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.suptitle("Convergence (90 % of the MCR's rise) against the swarm's size: each seed (faint), the median", fontsize=10)
    return fig


def _speedup(results) -> Any:
    fig, ax = _subplots((6.4, 4.2))
    sizes = [int(n) for n in results["sharing_speedup"]]
    for n in sizes:
        seeds = [v for v in results["sharing_speedup"][str(n)]["by_seed"] if v is not None]
        ax.plot(np.full(len(seeds), n), seeds, "o", color="tab:blue", alpha=0.3, ms=4)
    known = [(n, results["sharing_speedup"][str(n)]["median"]) for n in sizes
             if results["sharing_speedup"][str(n)]["median"] is not None]
    ax.plot([n for n, _ in known], [v for _, v in known], "o-", color="tab:blue", label="independent / Q-RTS, median")
    ax.axhline(scale.SHARING_ANCHOR, color="k", ls=":", lw=0.9, label=f"Matta et al. 2019: {scale.SHARING_ANCHOR}x")
    ax.axhline(1.0, color="0.5", lw=0.6)
    _n_axis(ax, results)
    ax.set_yscale("log")
    ax.set(ylabel="sharing speed-up (convergence ratio)",
           title="How much faster Q-RTS converges than independent learners")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    return fig


def _curves(results) -> Any:
    sizes = _sizes(results)
    columns = min(4, len(sizes))
    rows = -(-len(sizes) // columns)
    fig, axes = _subplots((4.0 * columns, 3.2 * rows), rows, columns, squeeze=False)
    for ax, n in zip(axes.flat, sizes):
        arms = ["qrts", "independent", *(arm for arm in ("crowd", "fleet") if results["protocol"][arm] == n)]
        for arm in (a for a in arms if _entry(results, a, n) is not None):
            runs = [results["runs"][name] for name in sorted(results["runs"]) if name.startswith(f"{arm}_n{n}_s")]
            _band(ax, runs[0]["mcr_iteration"], [r["mcr_smoothed"] for r in runs], ARM_STYLE[arm][2], ARM_STYLE[arm][0])
        sites = 1 if n <= results["protocol"]["site_size"] else -(-n // results["protocol"]["site_size"])
        ax.set_title(f"N = {n}" + (f" on {sites} sites" if sites > 1 else ""), fontsize=9)
        ax.set_xscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    for ax in list(axes.flat)[len(sizes):]:
        ax.set_visible(False)
    fig.suptitle("MCR (movmean) against iteration, log axis: median over seeds, min-max band", fontsize=10)
    return fig


def _table2(results) -> Any:
    fig, axes = _subplots((11, 4.2), 1, 2, sharey=True)
    for ax, key, start in ((axes[0], "srp_final", "from random poses in the arena"),
                           (axes[1], "srp_final_track", "from poses inside the track")):
        for arm, (colour, marker, label) in ARM_STYLE.items():
            sizes = _sizes(results) if arm in ("qrts", "independent") else \
                [results["protocol"]["crowd" if arm == "crowd" else "fleet"]]
            sizes = [n for n in sizes if _entry(results, arm, n) is not None]
            if not sizes:
                continue
            entries = [_entry(results, arm, n) for n in sizes]
            ax.errorbar([n * OFFSET[arm] for n in sizes], [e[key]["mean"] for e in entries], yerr=[e[key]["std"] for e in entries],
                        fmt=marker + ("-" if len(sizes) > 1 else ""), color=colour, capsize=3, label=label)
            if arm == "qrts":
                for n, e in zip(sizes, entries):
                    sites = e.get(f"{key}_by_site", [])
                    ax.plot(np.full(len(sites), n * 1.06), sites, "_", color=colour, alpha=0.6, ms=6)
        _n_axis(ax, results)
        ax.set(ylabel="final greedy SRP (%)", title=start)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("Table 2 against N: mean ± std across seeds; dashes = each site of Q-RTS alone", fontsize=10)
    return fig


# ---- the page ----------------------------------------------------------------------------------

def write_scale_report(results: dict[str, Any], out: Path, figures: Path | None = None) -> Path:
    figures = figures or out.parent / "figures"
    write_scale_figures(results, figures)
    text = render_scale(results, Path(os.path.relpath(figures, out.parent)).as_posix())
    atomic_write_bytes(out, text.encode())
    return out


def _it(value: float | None) -> str:
    return "never" if value is None else f"{value:,.0f}"


def _x(value: float | None) -> str:
    return "—" if value is None else f"{value:.2f}x"


def _seeds(values: list, fmt: str = "{:,.0f}", none: str = "never") -> str:
    return ", ".join(none if v is None else fmt.format(v) for v in values)


def _srp(entry: dict[str, Any], key: str = "srp_final") -> str:
    return f"{entry[key]['mean']:.1f} ± {entry[key]['std']:.1f} %"


def declared_rules() -> list[str]:
    """The protocol's bullets, as scale.py's docstring states them (one source for the code and the page)."""
    doc = scale.__doc__.split("Declared before the data, not tuned after:\n", 1)[1]
    bullets: list[str] = []
    for line in doc.splitlines():
        if line.startswith("- "):
            bullets.append(line)
        elif line.startswith("  ") and bullets:
            bullets[-1] += " " + line.strip()
    return bullets


def headline(results: dict[str, Any]) -> str:
    """The result in two sentences (README quotes it)."""
    sizes = [int(n) for n in results["sharing_speedup"]]  # both arms run
    if not sizes:
        return "No swarm size has both arms finished yet"
    a, goals, knee = results["alpha"], results["goals"], results["knee"]
    conv = {n: _entry(results, "qrts", n)["convergence_iteration"]["median"] for n in sizes}
    ci = "" if a["ci95"] is None else f" (95 % interval {a['ci95'][0]:.2f} to {a['ci95'][1]:.2f})"
    site_size, big = results["protocol"]["site_size"], sizes[-1]
    largest = max(results["protocol"]["agents"])  # the sites goal's swarm, whatever has run
    first = (f"Q-RTS's convergence goes as N^-alpha with alpha = {a['estimate']:.2f}{ci} over {a['fitted_n'][0]} to "
             f"{a['fitted_n'][-1]} robots, {_it(conv[sizes[0]])} iterations at {sizes[0]} and {_it(conv[big])} at {big}"
             + (f", the knee at {knee} robots" if knee is not None else ", with no knee")
             ) if a["estimate"] is not None else "Q-RTS's convergence could not be fitted against N"
    speedups = [results["sharing_speedup"][str(n)]["median"] for n in sizes if n >= 4]
    known = [s for s in speedups if s is not None]
    gap = goals["sites_srp"]["gap_points"]
    sites = "" if gap is None else (f", and {largest} robots on {_entry(results, 'qrts', largest)['sites']} sites end "
                                     f"{abs(gap):.1f} points of greedy SRP {'below' if gap >= 0 else 'above'} "
                                     f"{site_size} in one arena")
    second = (f"sharing beats independent learners by {min(known):.2f}x to {max(known):.2f}x at N >= 4 "
              f"({'at least' if all(k >= scale.SHARING_ANCHOR for k in known) else 'not always'} the "
              f"{scale.SHARING_ANCHOR}x of Matta et al. 2019){sites}") if known else "no speed-up could be computed"
    return f"{first}; {second}."


def render_scale(results: dict[str, Any], figures: str) -> str:
    protocol, goals, a = results["protocol"], results["goals"], results["alpha"]
    lines = ["# Does sharing keep paying as the swarm grows?", ""]
    if results["quick"]:
        lines += ["> **QUICK RUN (CI sizes).** These numbers only show the pipeline works. The study's numbers come "
                  f"from `{SCALE_COMMAND}`.", ""]
    if not results.get("complete", True):
        missing = results["missing_runs"]
        lines += [f"> **INCOMPLETE GRID: {len(missing)} of {len(results['runs']) + len(missing)} runs have not run yet** "
                  f"({', '.join(sorted({m.rsplit('_s', 1)[0] for m in missing}))}). What is below is every (arm, N) whose "
                  "seeds have all finished; the goals that need the whole grid are not judged yet. The same command "
                  "resumes the grid.", ""]
    lines += [
        "Generated by `qrts-swarm experiment report` from `docs/scale.json`; do not edit by hand.", "",
        f"**{headline(results)}**", "",
        f"- command: `{results['command']}`",
        "- wall time: " + ("; ".join(f"{i['wall_s'] / 60:,.1f} min for {i['runs']} runs (`{i['command']}`)"
                                     for i in results.get("invocations", [])) or "not logged yet (the grid still runs)")
        + f"; every run together: {results['cpu_s'] / 60:,.0f} min of simulation; executor "
          f"{results.get('executor') or 'none (assembled with --finished-only)'}; host `{results['host']}`",
        f"- every run trains {protocol['episodes']} episodes x {protocol['iterations']} iterations "
        f"({protocol['episodes'] * protocol['iterations']:,}); Table 2 is {protocol['evaluation_episodes']} greedy "
        "episode(s) per seed and start, of every robot of every site", ""]
    lines += ["## Goals", "", "| goal (declared before the data) | result | verdict |", "|---|---|---|"]
    short = goals["sharing"]["short"]
    pending = "**not judged yet**: the grid is incomplete"
    lines.append(f"| {goals['sharing']['rule']} | " + ", ".join(
        f"{n}: {_x(s['median'])}" for n, s in results["sharing_speedup"].items() if int(n) >= 4) + " | "
        + (pending if goals["sharing"]["met"] is None else "**met**" if goals["sharing"]["met"] else "**not met** at N = "
           + ", ".join(f"{n} (short by {scale.SHARING_ANCHOR - v:.2f}x)" if v is not None else
                       f"{n} (a median never converged)" for n, v in short.items())) + " |")
    ci = "—" if a["ci95"] is None else f"[{a['ci95'][0]:.3f}, {a['ci95'][1]:.3f}]"
    lines.append(f"| {goals['alpha']['rule']} | alpha = {a['estimate']} (95 % {ci}; fitted at N = "
                 f"{', '.join(map(str, a['fitted_n']))}; {a['resamples_undefined']} of {a['resamples']} resamples "
                 f"undefined) | {pending if goals['alpha']['met'] is None else '**met**' if goals['alpha']['met'] else '**not met**'} |")
    gap = goals["sites_srp"]["gap_points"]
    lines.append(f"| {goals['sites_srp']['rule']} | " + ("—" if gap is None else f"{abs(gap):.2f} points "
                                                             f"{'below' if gap >= 0 else 'above'}") + " | "
                 + (pending if gap is None else "**met**" if goals["sites_srp"]["met"] else
                    f"**not met**, short by {gap - scale.SRP_GAP_POINTS:.2f} points") + " |")
    run_sizes = [int(n) for n in results["sharing_speedup"]]
    lines += ["", "The knee (first N whose doubling gains less than half of the doubling before): "
              + ("**not judged yet**" if goals["alpha"]["met"] is None else  # (both need every size of both arms)
                 f"**{results['knee'] if results['knee'] is not None else f'none up to {max(run_sizes, default=0)}'}**")
              + ".", ""]
    lines += _by_n(results) + _sites(results) + _plateau(results)
    lines += ["## The protocol (declared before the data)", "", *declared_rules(), ""]
    lines += ["## Figures", ""] + [f"![{name}]({figures}/{name})\n" for name in SCALE_FIGURES.values()]
    lines += ["## Reproduce", "", "```bash", SCALE_COMMAND, "cp runs/scale/scale.json docs/scale.json", REPORT_COMMAND,
              "```", "", "`--dry-run` prints the grid and its estimated wall time; `--quick` runs the same pipeline at CI "
              "sizes; the same command again resumes from the runs already finished (`runs/scale/runs/*.json`); "
              "`--executor ray` runs the grid on a Ray cluster (docs/cluster.md).", ""]
    return "\n".join(lines)


def _by_n(results) -> list[str]:
    rows = ["## By swarm size", "",
            "Convergence: median over seeds (each seed in brackets) of the iteration at which the smoothed MCR makes 90 % "
            "of its rise; agent experience = iterations x N. Speed-up: independent over Q-RTS, median (seed by seed). "
            "SRP: Table 2, greedy, mean ± std across seeds.", "",
            "| N | sites | Q-RTS convergence | independent | speed-up (by seed) | Q-RTS agent experience | "
            "Q-RTS SRP, arena / track | independent SRP, arena / track |", "|---|---|---|---|---|---|---|---|"]
    for n in map(int, results["sharing_speedup"]):  # the sizes with both arms run
        q, i = _entry(results, "qrts", n), _entry(results, "independent", n)
        s = results["sharing_speedup"][str(n)]
        rows.append(f"| {n} | {q['sites']} | {_it(q['convergence_iteration']['median'])} "
                    f"({_seeds(q['convergence_iteration']['by_seed'])}) | {_it(i['convergence_iteration']['median'])} "
                    f"({_seeds(i['convergence_iteration']['by_seed'])}) | {_x(s['median'])} "
                    f"({_seeds(s['by_seed'], '{:.2f}')}) | {_it(q['convergence_agent_experience']['median'])} | "
                    f"{_srp(q)} / {_srp(q, 'srp_final_track')} | {_srp(i)} / {_srp(i, 'srp_final_track')} |")
    return rows + [""]


def _sites(results) -> list[str]:
    p = results["protocol"]
    crowd, spread = _entry(results, "crowd", p["crowd"]), _entry(results, "qrts", p["crowd"])
    fleet, coordinated = _entry(results, "fleet", p["fleet"]), _entry(results, "qrts", p["fleet"])
    rows = ["## One arena or many; a coordinator or a lossy relay", "",
            "| arm | robots | sites | seeds | convergence (by seed) | SRP, arena / track | SRP by site (arena) |",
            "|---|---|---|---|---|---|---|"]
    links = results["rules"]["fleet_links"]
    for name, entry, n in ((f"Q-RTS, sites of {p['site_size']}", spread, p["crowd"]),
                           ("crowd: Q-RTS, one arena", crowd, p["crowd"]),
                           (f"Q-RTS, sites of {p['site_size']}", coordinated, p["fleet"]),
                           (f"fleet: relay, {links['comm_range']:g} m, {links['inter_site_loss']:.0%} between sites", fleet,
                            p["fleet"])):
        if entry is None:
            rows.append(f"| {name} | {n} | | | not run yet | | |")
            continue
        by_site = ", ".join(f"{v:.1f}" for v in entry.get("srp_final_by_site", [])) or "—"
        rows.append(f"| {name} | {n} | {entry['sites']} | {len(entry['convergence_iteration']['by_seed'])} | "
                    f"{_it(entry['convergence_iteration']['median'])} ({_seeds(entry['convergence_iteration']['by_seed'])}) | "
                    f"{_srp(entry)} / {_srp(entry, 'srp_final_track')} | {by_site} |")
    losses = []
    if crowd is not None and spread is not None:
        losses.append(f"the crowd's loss: {spread['srp_final']['mean'] - crowd['srp_final']['mean']:+.1f} points of "
                      f"greedy SRP (arena start) against the same {p['crowd']} robots on sites of {p['site_size']}")
    if fleet is not None and coordinated is not None:
        losses.append(f"the fleet's: {coordinated['srp_final']['mean'] - fleet['srp_final']['mean']:+.1f} points against "
                      f"the coordinator's {p['fleet']}")
    text = "; ".join(losses) + "."
    rows += ["", text[0].upper() + text[1:] if losses else "", ""]
    return rows


def _plateau(results) -> list[str]:
    rows = ["## Did the curves plateau?", "",
            f"Late rise = the smoothed MCR's rise over the last 30-40 % of the run as a share of its whole rise; the rule "
            f"asks a median over seeds of at most {scale.PLATEAU_LATE_RISE:g}.", "",
            "| arm | N | late rise, median (by seed) | plateau |", "|---|---|---|---|"]
    for n, arms in results["n"].items():
        for arm, entry in arms.items():
            rise = entry["late_rise"]
            rows.append(f"| {arm} | {n} | {rise['median']} ({_seeds(rise['by_seed'], '{:.2f}', 'no rise')}) | "
                        f"{'yes' if entry['plateau'] else '**no**'} |")
    return rows + [""]
