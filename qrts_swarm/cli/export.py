"""`qrts-swarm export-robotarium`: one script the Robotarium accepts, carrying a trained table (ops/export/)."""

from __future__ import annotations

from pathlib import Path

import click

from qrts_swarm.cli.common import fail
from qrts_swarm.core.config import ConfigError, RobotConfig
from qrts_swarm.core.tracks import TrackError
from qrts_swarm.engine.rundir import CheckpointError
from qrts_swarm.ops.export.robotarium import API, DEFAULT_API, DEFAULT_ITERATIONS, export_robotarium

ROBOT = RobotConfig()


@click.command("export-robotarium")
@click.option("--q", "q_file", type=click.Path(dir_okay=False), required=True,
              help="Table file: the tables.npz of a run (its swarm table, array q).")
@click.option("--agents", type=click.IntRange(1, ROBOT.max_robots), required=True,
              help=f"Robots on the Robotarium (1-{ROBOT.max_robots}).")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="The Python script to write.")
@click.option("--iterations", type=click.IntRange(1), default=DEFAULT_ITERATIONS, show_default=True,
              help=f"Iterations the script runs ({ROBOT.time_step} s each on the testbed).")
@click.option("--track", type=str, default=None,
              help="Track preset or JSON track file [default: the one the table was trained on].")
@click.option("--seed", type=int, default=0, show_default=True, help="Initial poses and tie breaks.")
@click.option("--api", type=click.Choice([str(a) for a in sorted(API, reverse=True)]), default=str(DEFAULT_API),
              show_default=True,
              help="rps API: 2, the Robotarium's simulator today (2.1.0); 0, the PyPI robotarium-python-simulator 0.0.0.")
def export_robotarium_command(q_file, agents, out, iterations, track, seed, api) -> None:
    """Write ONE self-contained script the Robotarium accepts (rps + numpy), carrying the table."""
    try:
        path = export_robotarium(Path(q_file), agents=agents, out=Path(out), iterations=iterations, track=track,
                                 seed=seed, api=int(api))
    except (CheckpointError, TrackError, ConfigError) as exc:
        fail(str(exc))
    click.echo(f"wrote {path} for rps API {api}: {agents} robot(s), {iterations} iterations; run it with "
               f"`python {path}` (rps) or submit it to the Robotarium")
