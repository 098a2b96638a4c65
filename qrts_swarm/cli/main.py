"""`qrts-swarm`: thin click commands over the engine, nodes and ops layers.

Bad input (a wrong flag, a malformed config, an unreadable file) prints one line naming the
problem and the fix, and exits with code 2; never a traceback.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

import click

from qrts_swarm import __version__
from qrts_swarm.core.config import Config, ConfigError
from qrts_swarm.core.tracks import TrackError, get_track

USER_ERRORS: tuple[type[BaseException], ...] = (ConfigError,)


def fail(message: str) -> None:
    """One line on stderr, exit code 2 (the click convention for usage errors)."""
    click.echo(f"qrts-swarm: error: {message}", err=True)
    sys.exit(2)


def load_config(config_file: str | None, overrides: dict[str, Any]) -> Config:
    """Config from an optional JSON file, then the command-line flags that were given."""
    data: dict[str, Any] = {}
    if config_file:
        try:
            data = json.loads(Path(config_file).read_text())
        except FileNotFoundError:
            fail(f"--config {config_file}: no such file")
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            fail(f"--config {config_file}: not valid JSON ({exc}); see docs for the format")
        if isinstance(data, dict) and "config" in data and "schema" in data:
            data = data["config"]  # a run.json is a valid config file too
    try:
        cfg = Config.from_dict(data)
        learning = {k: overrides.pop(k) for k in ("step_delay", "epsilon", "beta") if overrides.get(k) is not None}
        if learning:
            cfg = cfg.replace(learning=dataclasses.replace(cfg.learning, **learning))
        cfg = cfg.replace(**{k: v for k, v in overrides.items() if v is not None})
        get_track(cfg.track)  # an unknown preset or a bad track file fails here, before anything starts
        return cfg.validate()
    except (ConfigError, TrackError) as exc:
        fail(str(exc))
    raise AssertionError("unreachable")


def config_options(f):
    """The options that shape a run, shared by `run` and `world`/`agent`."""
    options = [
        click.option("--config", "config_file", type=click.Path(dir_okay=False), help="JSON config file (keys of Config)."),
        click.option("--agents", type=int, help="Number of agents (default 4)."),
        click.option("--iterations", type=int, help="Iterations per episode (default 5000)."),
        click.option("--episodes", type=int, help="Episodes, each from random poses (default 200)."),
        click.option("--aggregation", type=click.Choice(Config.AGGREGATIONS), help="How the swarm table is built."),
        click.option("--clock", type=click.Choice(Config.CLOCKS), help="lockstep (deterministic) or realtime (30 Hz)."),
        click.option("--step-delay", type=int, help="D: hold each action D iterations after a Q-learning step (default 1)."),
        click.option("--epsilon", type=float, help="Exploration while training (default 0.8)."),
        click.option("--beta", type=float, help="Q-RTS independence factor (default 0.1)."),
        click.option("--comm-range", type=float, help="p2p: take rows only from peers this close, metres (0 = any)."),
        click.option("--track", type=str, help="Track preset or a JSON track file (default ellipse)."),
        click.option("--seed", type=int, help="Seed of every random stream (default 0)."),
    ]
    for option in reversed(options):
        f = option(f)
    return f


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="qrts-swarm")
def cli() -> None:
    """Train a swarm of Robotarium unicycle robots to follow a track with Q-learning and Q-RTS."""


@cli.command()
@config_options
@click.option("--engine", type=click.Choice(["bus", "inprocess"]), default="inprocess", show_default=True,
              help="bus: every agent its own process on a Zenoh bus; inprocess: all in this process.")
@click.option("--out", type=click.Path(file_okay=False), default="runs/latest", show_default=True,
              help="Run directory (run.json, summary.json, rewards, tables, plot).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def run(config_file, engine, out, quiet, **overrides) -> None:
    """Train the swarm (the main job) and write the run directory."""
    cfg = load_config(config_file, overrides)
    if engine == "inprocess":
        from qrts_swarm.engine.run import run_inprocess

        summary = run_inprocess(cfg, Path(out), progress=not quiet)
    else:
        fail("--engine bus is not built yet in this version; use --engine inprocess")
    _print_summary(summary, out)


def _print_summary(summary: dict[str, Any], out: str) -> None:
    keys = ("run_id", "engine", "agents", "iterations", "wall_s", "ticks_per_s", "mcr_final", "success_rate",
            "q_swarm_sha256")
    for key in keys:
        click.echo(f"{key:>16}: {summary.get(key)}")
    click.echo(f"{'run directory':>16}: {out}")


def main() -> None:
    try:
        cli.main(prog_name="qrts-swarm", standalone_mode=True)
    except USER_ERRORS as exc:
        fail(str(exc))


if __name__ == "__main__":
    main()
