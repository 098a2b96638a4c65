"""`qrts-swarm bench`: the benchmarks of ops/bench/benchmarks.py, as a table or as JSON."""

from __future__ import annotations

import json

import click

from qrts_swarm.cli.common import fail


@click.command()
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object (machine info, medians/min/max, ratios).")
@click.option("--quick", is_flag=True, help="Fewer repeats: about a minute for everything.")
@click.option("--only", multiple=True, help="Run only this benchmark (repeatable): world_step, certificate, train, ...")
def bench(as_json, quick, only) -> None:
    """Benchmarks beside rps (the Robotarium simulator): world step, certificate, training throughput."""
    from qrts_swarm.ops.bench.benchmarks import REGISTRY, format_report, run_benchmarks

    unknown = [name for name in only if name not in REGISTRY]
    if unknown:
        fail(f"--only {unknown[0]}: unknown benchmark; choose from {', '.join(REGISTRY)}")
    report = run_benchmarks(quick=quick, only=list(only),
                            progress=None if as_json else lambda name: click.echo(f"running {name} ...", err=True))
    click.echo(json.dumps(report) if as_json else format_report(report))
