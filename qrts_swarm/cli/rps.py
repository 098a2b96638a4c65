"""`qrts-swarm rps SCRIPT.py`: an unmodified rps 2.1 script on the drop-in (qrts_swarm.robotarium)."""

from __future__ import annotations

import json
import sys
import traceback
from pathlib import Path

import click

from qrts_swarm.cli.common import fail


@click.command("rps", context_settings={"ignore_unknown_options": True})
@click.argument("script", type=click.Path(exists=True, dir_okay=False))
@click.argument("script_args", nargs=-1, type=click.UNPROCESSED)
@click.option("--no-figure", is_flag=True, help="Headless: matplotlib Agg; figures are built (scripts may draw "
              "on them; savefig renders) but never redrawn or shown.")
@click.option("--fast", is_flag=True, help="No real-time throttle (rps's sim_in_real_time is ignored).")
@click.option("--seed", type=int, default=None, help="Seed Python's random and numpy's global generator first "
              "(rps draws the chargers' poses, random poses and sensor noise from them).")
@click.option("--record", type=click.Path(dir_okay=False), default=None,
              help="Write the last Robotarium's end state here (JSON: poses, iterations, errors), even if it raised.")
@click.option("--certificates", type=click.Choice(["osqp", "rps"]), default="osqp", show_default=True,
              help="osqp: the drop-in's certificates (exact optima, warm-started) and vectorised code; rps: rps 2.1's "
              "own cvxopt certificates, transformations, controllers, sensors and step, for the Robotarium's exact "
              "numbers (needs cvxopt).")
def rps(script, script_args, no_figure, fast, seed, record, certificates) -> None:
    """Run SCRIPT (an rps 2.1 script: `import rps.robotarium as robotarium`, ...) unchanged on qrts-swarm's world;
    every module of rps 2.1 is offered; arguments after SCRIPT are the script's."""
    from qrts_swarm.robotarium.runner import NotOffered, end_state, run_script

    path = Path(script)
    try:
        run_script(path, list(script_args), seed=seed, figure=not no_figure, real_time=not fast,
                   certificates=certificates)
    except NotOffered as exc:
        fail(str(exc))
    except SystemExit as exc:  # the script's own exit
        if exc.code not in (None, 0):
            raise
    except Exception as exc:  # noqa: BLE001 - the script's failure: its traceback, then our one line
        traceback.print_exc()
        click.echo(f"qrts-swarm rps: error: {path} raised {type(exc).__name__}: {exc} (the traceback above is "
                   f"the script's; fix the script, or run it under rps 2.1 to compare)", err=True)
        sys.exit(1)
    finally:
        if record is not None:
            from qrts_swarm.engine.rundir import atomic_write_bytes

            atomic_write_bytes(record, json.dumps(end_state()).encode())
