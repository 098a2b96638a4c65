"""`qrts-swarm`: thin click commands over the engine, nodes and ops layers, one module per family.

    cli/run.py       run, world, agent, coordinator, router   (the main job and its process roles)
    cli/live.py      ctl, monitor, fault, view, dashboard     (a live run's bus: ops/live/)
    cli/analysis.py  experiment, render                       (ops/analysis/)
    cli/bench.py     bench                                    (ops/bench/)
    cli/export.py    export-robotarium                        (ops/export/)
    cli/rps.py       rps                                      (qrts_swarm.robotarium: rps scripts unchanged)

A family's module is imported only when one of its commands runs (or --help lists them all), so a
node process, which starts as `qrts-swarm world|agent|coordinator ...`, never imports the
experiments, the figures or the benchmarks. Bad input (a wrong flag, a malformed config, an
unreadable file) prints one line naming the problem and the fix, and exits with code 2; never a
traceback.
"""

from __future__ import annotations

import importlib

import click

from qrts_swarm import __version__
from qrts_swarm.cli.common import fail
from qrts_swarm.core.config import ConfigError

USER_ERRORS: tuple[type[BaseException], ...] = (ConfigError,)

# command -> "module:attribute" of its click command
COMMANDS = {
    "run": "qrts_swarm.cli.run:run",
    "world": "qrts_swarm.cli.run:world",
    "agent": "qrts_swarm.cli.run:agent",
    "coordinator": "qrts_swarm.cli.run:coordinator",
    "router": "qrts_swarm.cli.run:router",
    "ctl": "qrts_swarm.cli.live:ctl",
    "monitor": "qrts_swarm.cli.live:monitor",
    "fault": "qrts_swarm.cli.live:fault",
    "view": "qrts_swarm.cli.live:view",
    "dashboard": "qrts_swarm.cli.live:dashboard",
    "experiment": "qrts_swarm.cli.analysis:experiment",
    "render": "qrts_swarm.cli.analysis:render",
    "bench": "qrts_swarm.cli.bench:bench",
    "export-robotarium": "qrts_swarm.cli.export:export_robotarium_command",
    "rps": "qrts_swarm.cli.rps:rps",
}


class LazyGroup(click.Group):
    """The top-level group: each command is imported from COMMANDS when it is first looked up."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in COMMANDS:
            return None
        module, _, attribute = COMMANDS[name].partition(":")
        return getattr(importlib.import_module(module), attribute)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="qrts-swarm")
def cli() -> None:
    """Train a swarm of Robotarium unicycle robots to follow a track with Q-learning and Q-RTS."""


def _show_usage_error_in_one_line(error: click.UsageError, file=None) -> None:
    """Click's own form is three lines (usage, hint, error); ours is one, naming the command and the option."""
    where = error.ctx.command_path if error.ctx is not None else "qrts-swarm"
    click.echo(f"{where}: error: {error.format_message()} (see {where} --help)", err=True)


def main() -> None:
    click.UsageError.show = _show_usage_error_in_one_line  # only in the CLI process, not for importers
    try:
        cli.main(prog_name="qrts-swarm", standalone_mode=True)
    except USER_ERRORS as exc:
        fail(str(exc))


if __name__ == "__main__":
    main()
