"""The offline analysis (ops/analysis/): `experiment` (the paper's experiments, the study, the results
page) and `render` (pictures of a run)."""

from __future__ import annotations

import contextlib
import json
import shlex
from pathlib import Path
from typing import Any

import click

from qrts_swarm.cli.common import fail, read_json
from qrts_swarm.core.tracks import TrackError
from qrts_swarm.ops.analysis import executors
from qrts_swarm.ops.analysis import experiments as ops
from qrts_swarm.ops.analysis import resilience, scale, study


@click.group()
def experiment() -> None:
    """The paper's experiments (Figs. 6-10, Table 2): figures and results.json."""


def _jobs_option(f):
    return click.option("--jobs", type=int, default=ops.JOBS, show_default=True,
                        help="Worker processes (one core each); with --executor ray, the CPUs of a Ray started for "
                             "this command (a cluster's own CPUs decide).")(f)


def _executor_options(f):
    f = click.option("--address", default=None, metavar="HOST:PORT",
                     help="With --executor ray: the Ray head's address (`ray start --head --port PORT`); unset: "
                          "RAY_ADDRESS, else a Ray of its own with --jobs CPUs.")(f)
    return click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True,
                        help="Where the runs execute: this machine's worker processes, or a Ray cluster "
                             "(pip install 'qrts-swarm[cluster]'; docs/cluster.md).")(f)


@contextlib.contextmanager
def _started(kind: str, jobs: int, address: str | None):
    """The executor the flags name, released on the way out; a missing Ray, a bad --address or a node running
    another qrts-swarm is one line, exit 2."""
    try:
        with executors.create(kind, jobs, address) as executor:
            yield executor
    except executors.ExecutorError as exc:
        fail(str(exc))


def _executor_flags(kind: str, address: str | None) -> list[str]:
    """The executor's flags in an invocation's logged command."""
    return [] if kind == "local" else ["--executor", kind, *(["--address", shlex.quote(address)] if address else [])]


def _checked_out(out: str, jobs: int, seed: int = 0) -> Path:
    """The output folder, once --jobs, --seed and --out are known to be usable (else one line, exit 2)."""
    if jobs < 1:
        fail(f"--jobs {jobs}: use at least 1 worker")
    if seed < 0:
        fail(f"--seed {seed}: use a non-negative integer")
    out_dir = Path(out)
    if out_dir.exists() and not out_dir.is_dir():
        fail(f"--out {out_dir}: is a file; pass a folder")
    return out_dir


def _print_results(results: dict[str, Any], keys: tuple[str, ...], out_dir: Path) -> None:
    for key in keys:
        if key in results:
            click.echo(f"{key:>22}: {json.dumps(results[key])}")
    click.echo(f"{'wall_s':>22}: {results['wall_s']}")
    click.echo(f"{'results':>22}: {out_dir / 'results.json'}")


def _experiment_command(name: str, summary: str) -> None:
    @experiment.command(name, help=f"{summary}.", short_help=summary)
    @click.option("--quick", is_flag=True, help="Smoke-test sizes (under 2 minutes on 2 cores), same pipeline.")
    @click.option("--out", type=click.Path(file_okay=False), default=None,
                  help="Output folder for the PNGs, results.json and runs/ (one file per finished run: the same "
                       "command again resumes) [default: runs/experiments/NAME].")
    @click.option("--seed", type=int, default=0, show_default=True, help="Seed of every run.")
    @_jobs_option
    @_executor_options
    @click.option("--dry-run", is_flag=True, help="Print the runs and the estimated wall time; run nothing.")
    @click.option("--quiet", is_flag=True, help="No progress bar.")
    def command(quick, out, seed, jobs, executor, address, dry_run, quiet) -> None:
        out_dir = _checked_out(out or f"runs/experiments/{name}", jobs, seed)
        runs = ops.plan([name], ops.QUICK if quick else ops.FULL, seed)
        if dry_run:
            for spec in runs:
                click.echo(f"{spec.name:>14}: {spec.agents} agent(s), D = {spec.step_delay}, {spec.track}, "
                           f"{spec.ticks():,} ticks, ~{spec.estimated_s():,.0f} s")
            click.echo(f"{'total':>14}: {sum(s.ticks() for s in runs):,} ticks, "
                       f"~{ops.estimate_wall_s(runs, jobs) / 60:,.1f} min with {jobs} worker(s)")
            return
        command = " ".join(["qrts-swarm experiment", name, *(["--quick"] if quick else []), "--out",
                            shlex.quote(str(out_dir)), "--seed", str(seed), "--jobs", str(jobs),
                            *_executor_flags(executor, address)])
        with _started(executor, jobs, address) as started:
            results = ops.run_experiments([name], out_dir, quick=quick, seed=seed, jobs=jobs, progress=not quiet,
                                          command=command, executor=started)
        _print_results(results, ("srp_final", "convergence_iteration", "full_run_estimate"), out_dir)


for _name, _exp in ops.EXPERIMENTS.items():
    _experiment_command(_name, f"{_exp.paper}: {_exp.summary}")
_experiment_command(ops.ALL, "Every experiment above, in parallel workers, largest run first")


def _grid_options(out: str, quick_help: str):
    """The options of a resumable grid command: --quick, --out, --jobs, --executor, --address, --dry-run, --quiet."""
    def decorate(f):
        for option in reversed([
                click.option("--quick", is_flag=True, help=quick_help),
                click.option("--out", type=click.Path(file_okay=False), default=out, show_default=True,
                             help="Output folder: results.json, the PNGs and runs/ (the same command again resumes)."),
                _jobs_option,
                _executor_options,
                click.option("--dry-run", is_flag=True, help="Print the grid and the estimated wall time; run nothing."),
                click.option("--quiet", is_flag=True, help="No progress bars: one line per finished run.")]):
            f = option(f)
        return f
    return decorate


@experiment.command("study", short_help="The reproduction study: both readings, sharing, certificates, over seeds")
@_grid_options("runs/study", "CI sizes (under 3 minutes on 2 cores), same pipeline.")
def experiment_study(quick, out, jobs, executor, address, dry_run, quiet) -> None:
    """The reproduction study (docs/results.md): the arms of ops/analysis/study.py at 1, 4 and 8 agents over seeds."""
    out_dir = _checked_out(out, jobs)
    protocol = study.QUICK if quick else study.FULL
    if dry_run:
        runs = study.plan(protocol)
        for name, arm in study.ARMS.items():
            click.echo(f"{name:>20}: agents {', '.join(map(str, arm.agents))}; {arm.summary}")
        click.echo(f"{'grid':>20}: {len(runs)} runs ({len(protocol.seeds)} seeds), "
                   f"{sum(s.ticks() for s in runs):,} ticks, ~{study.estimate_study_wall_s(protocol, jobs) / 60:,.1f} "
                   f"min with {jobs} worker(s)")
        return
    command = " ".join(["qrts-swarm experiment study", *(["--quick"] if quick else []), "--out",
                        shlex.quote(str(out_dir)), "--jobs", str(jobs), *_executor_flags(executor, address)])
    with _started(executor, jobs, address) as started:
        results = study.run_study(out_dir, quick=quick, jobs=jobs, progress=not quiet, command=command,
                                  executor=started)
    _print_results(results, ("reproduction_arm", "srp_final", "convergence_iteration", "sharing_speedup"), out_dir)


@experiment.command("scale", short_help="Does sharing keep paying as the swarm grows? 1 to 64 robots, over seeds")
@_grid_options("runs/scale", "CI sizes (under a minute on 2 cores), same pipeline.")
@click.option("--finished-only", is_flag=True,
              help="Train nothing: scale.json and the figures from the runs already finished (a grid running or cut short).")
def experiment_scale(quick, out, jobs, executor, address, dry_run, quiet, finished_only) -> None:
    """The scale study (docs/scale.md): Q-RTS against independent learners at 1 to 64 robots (sites of 8 from 16
    on), a crowded arena and a lossy fleet, over seeds (ops/analysis/scale.py)."""
    out_dir = _checked_out(out, jobs)
    protocol = scale.QUICK if quick else scale.FULL
    if dry_run:
        runs = scale.plan(protocol)
        for arm, (sizes, seeds) in scale.arms(protocol).items():
            changes = scale.arm_changes(arm, sizes[-1], protocol)
            if changes.get("links", {}).get("site_loss"):  # 28 pairs at 64: say how many, not each
                pairs = changes["links"]["site_loss"]
                changes["links"] = {**changes["links"], "site_loss": f"{pairs[0]['loss']} on each of {len(pairs)} pairs"}
            click.echo(f"{arm:>12}: N = {', '.join(map(str, sizes))} ({len(seeds)} seeds); {changes} at N = {sizes[-1]}")
        click.echo(f"{'grid':>12}: {len(runs)} runs, {sum(s.ticks() for s in runs):,} ticks, "
                   f"~{scale.estimate_scale_wall_s(protocol, jobs) / 60:,.1f} min with {jobs} worker(s)")
        return
    command = " ".join(["qrts-swarm experiment scale", *(["--quick"] if quick else []), "--out",
                        shlex.quote(str(out_dir)), "--jobs", str(jobs), *_executor_flags(executor, address)])
    with _started(executor, jobs, address) as started:
        results = scale.run_scale(out_dir, quick=quick, jobs=jobs, progress=not quiet, command=command,
                                  executor=started, finished_only=finished_only)
    for key in ("sharing_speedup", "alpha", "knee", "goals"):
        click.echo(f"{key:>16}: {json.dumps(results[key])}")
    click.echo(f"{'results':>16}: {out_dir / 'scale.json'}")


@experiment.command("resilience", short_help="Learning through bad links: loss, range, churn, the relay, over seeds")
@_grid_options("runs/resilience", "CI sizes (about two minutes on 2 cores), same pipeline.")
def experiment_resilience(quick, out, jobs, executor, address, dry_run, quiet) -> None:
    """The resilience grid (docs/resilience.md): ops/analysis/resilience.py's conditions over seeds, in process,
    then one bus run per mode under 30 % loss beside its in-process twin."""
    out_dir = _checked_out(out, jobs)
    protocol = resilience.QUICK if quick else resilience.FULL
    if dry_run:
        runs = resilience.plan(protocol)
        for condition in resilience.conditions(protocol):
            click.echo(f"{condition.name:>24}: {condition.changes(protocol)}")
        click.echo(f"{'grid':>24}: {len(runs)} runs ({len(protocol.seeds)} seeds), {sum(s.ticks() for s in runs):,} "
                   f"ticks, ~{resilience.estimate_resilience_wall_s(protocol, jobs) / 60:,.1f} min with {jobs} "
                   f"worker(s), then {len(resilience.bus_runs(protocol))} bus runs of {protocol.bus_iterations} ticks")
        return
    command = " ".join(["qrts-swarm experiment resilience", *(["--quick"] if quick else []), "--out",
                        shlex.quote(str(out_dir)), "--jobs", str(jobs), *_executor_flags(executor, address)])
    with _started(executor, jobs, address) as started:
        results = resilience.run_resilience(out_dir, quick=quick, jobs=jobs, progress=not quiet, command=command,
                                            executor=started)
    _print_results(results, resilience.HEADLINE, out_dir)


def _load_results(results_file: str, flag: str = "--results") -> dict[str, Any]:
    """A results.json of `qrts-swarm experiment`, or one line naming what is wrong with the file."""
    results = read_json(results_file, flag)
    if not isinstance(results, dict) or results.get("schema") != ops.RESULTS_SCHEMA:
        fail(f"{flag} {results_file}: not a results.json of `qrts-swarm experiment` (schema {ops.RESULTS_SCHEMA}) "
             f"nor of `experiment study`, `scale` or `resilience` ({study.STUDY_SCHEMA}, {scale.SCALE_SCHEMA}, "
             f"{resilience.RESILIENCE_SCHEMA})")
    return results


@experiment.command("report")
@click.option("--results", "results_file", type=click.Path(dir_okay=False), required=True,
              help="results.json of `experiment study` or `resilience`, scale.json of `experiment scale`, or "
                   "results.json of an `experiment` of the paper.")
@click.option("--paper-run", "paper_run_file", type=click.Path(dir_okay=False), default=None,
              help="With a study's results: an `experiment paper` results.json whose Figs. 6, 7 and 10 join the page.")
@click.option("--out", type=click.Path(dir_okay=False), default="docs/results.md", show_default=True,
              help="Markdown page to write; its figures go to figures/ beside it.")
def experiment_report(results_file, paper_run_file, out) -> None:
    """Write the results page (and redraw its figures) from a results.json."""
    results = read_json(results_file, "--results")
    if isinstance(results, dict) and results.get("schema") == resilience.RESILIENCE_SCHEMA:
        from qrts_swarm.ops.analysis.resilience_report import write_resilience_report

        missing = sorted(set(resilience.RESULTS_FIELDS) - set(results))
        if missing:
            fail(f"--results {results_file}: a resilience results.json without {', '.join(missing)}; "
                 "write it again with `qrts-swarm experiment resilience`")

        click.echo(f"wrote {write_resilience_report(results, Path(out))}")
        return
    if isinstance(results, dict) and results.get("schema") == scale.SCALE_SCHEMA:
        from qrts_swarm.ops.analysis.scale_report import write_scale_report

        click.echo(f"wrote {write_scale_report(results, Path(out))}")
        return
    if isinstance(results, dict) and results.get("schema") == study.STUDY_SCHEMA:
        from qrts_swarm.ops.analysis.study_report import write_study_report

        paper_run = _load_results(paper_run_file, "--paper-run") if paper_run_file else None
        click.echo(f"wrote {write_study_report(results, Path(out), paper_run=paper_run)}")
        return
    from qrts_swarm.ops.analysis.report import write_report

    click.echo(f"wrote {write_report(_load_results(results_file), Path(out))}")


@click.command()
@click.option("--run", "run_dir", type=click.Path(file_okay=False), required=True, help="Run directory.")
@click.option("--out", type=click.Path(dir_okay=False), required=True,
              help="PNG of the arena, track and every robot's trajectory; the MCR and SRP plots go beside "
                   "it as NAME_mcr.png and NAME_srp.png.")
@click.option("--gif", type=click.Path(dir_okay=False), default=None, help="Also an animated GIF of the last episode.")
@click.option("--results", "results_file", type=click.Path(dir_okay=False), default=None,
              help="results.json of an `experiment`: also draw its figures beside --out.")
def render(run_dir, out, gif, results_file) -> None:
    """Pictures of a run: trajectories (PNG, GIF), MCR and SRP."""
    from qrts_swarm.ops.analysis.figures import RenderError, render_run

    results = _load_results(results_file) if results_file else None
    out_path = Path(out)
    if out_path.suffix.lower() != ".png":
        fail(f"--out {out}: name a .png file")
    if gif and Path(gif).suffix.lower() != ".gif":
        fail(f"--gif {gif}: name a .gif file")
    try:
        written = render_run(Path(run_dir), out_path, gif=Path(gif) if gif else None,
                             mcr_out=out_path.with_name(f"{out_path.stem}_mcr.png"),
                             srp_out=out_path.with_name(f"{out_path.stem}_srp.png"), results=results)
    except (RenderError, TrackError) as exc:
        fail(str(exc))
    for path in written:
        click.echo(f"wrote {path}")
