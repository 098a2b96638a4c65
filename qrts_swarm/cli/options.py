"""The options several commands share, each defined once: a run's Config flags (made from Config's
fields), the bus session options, and options whose default is a constant of the node that uses it.

    @config_flags     --config FILE and a flag for every Config field declared with core.config.flag
    @bus_options      --mode --connect --listen --zenoh-config --lease-ms -> one `session_options` argument

A Config flag has no click default: a flag that is not given leaves the --config file's value (or
Config's default, shown in the help) in place; load_config applies the given ones.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
from typing import Any, Callable

import click

from qrts_swarm.bus.session import DEFAULT_LEASE_MS, MODES, BusError, SessionOptions
from qrts_swarm.cli.common import fail, read_json
from qrts_swarm.core.config import Config, ConfigError

# The Config fields that are flags: parameter name -> the section holding it (None: Config itself).
FLAG_SECTIONS: dict[str, str | None] = {}


def _flag_fields() -> list[tuple[str | None, dataclasses.Field, Any]]:
    """(section, field, default) of every flagged field: Config's own, then its sections' (learning.beta, ...)."""
    defaults = Config()
    found = []
    for top in dataclasses.fields(Config):
        value = getattr(defaults, top.name)
        owner, section = (value, top.name) if dataclasses.is_dataclass(value) else (defaults, None)
        for f in dataclasses.fields(owner) if section else [top]:
            if "flag" in f.metadata:
                found.append((section, f, getattr(owner, f.name)))
    return found


def _flag_option(section: str | None, f: dataclasses.Field, default: Any) -> Callable:
    FLAG_SECTIONS[f.name] = section
    kind = click.Choice(f.metadata["choices"]) if f.metadata["choices"] else type(default)
    return click.option(f"--{f.name.replace('_', '-')}", f.name, type=kind, default=None,
                        help=f"{f.metadata['flag']}  [default: {default}]")


CONFIG_FLAGS = [click.option("--config", "config_file", type=click.Path(dir_okay=False),
                             help="JSON config file (keys of Config, or a run.json).")]
CONFIG_FLAGS += [_flag_option(*flagged) for flagged in _flag_fields()]


def config_flags(command: Callable) -> Callable:
    """--config and every Config flag; the command gets `config_file` and one keyword per flag (None: not given)."""
    for option in reversed(CONFIG_FLAGS):
        command = option(command)
    return command


def load_config(config_file: str | None, flags: dict[str, Any]) -> Config:
    """Config from an optional JSON file, then the flags that were given; a bad value is one line, exit 2."""
    data: dict[str, Any] = {}
    if config_file:
        data = read_json(config_file, "--config", "; see docs for the format")
        if isinstance(data, dict) and "config" in data and "schema" in data:
            data = data["config"]  # a run.json is a valid config file too
    given: dict[str | None, dict[str, Any]] = {}
    for name, value in flags.items():
        if value is not None:
            given.setdefault(FLAG_SECTIONS[name], {})[name] = value
    from qrts_swarm.core.tracks import TrackError, get_track  # here: numba's import is too slow for the router's start

    try:
        cfg = Config.from_dict(data)
        sections = {section: dataclasses.replace(getattr(cfg, section), **values)
                    for section, values in given.items() if section is not None}
        cfg = cfg.replace(**sections, **given.get(None, {}))
        for track in (cfg.track, *cfg.site_tracks):  # an unknown preset or a bad file fails here, before anything starts
            get_track(track)
        return cfg.validate()
    except (ConfigError, TrackError) as exc:
        fail(str(exc))
    raise AssertionError("unreachable")


def bus_options(command: Callable | None = None, *, listen_flag: str = "--listen") -> Callable:
    """--mode/--connect/--listen/--zenoh-config/--lease-ms: the command receives one `session_options`
    (SessionOptions.from_flags builds and checks it); a bad value is click's usage error, exit code 2.
    `listen_flag`: the Zenoh listen flag's name where the command's own --listen means something else
    (`dashboard --listen` is its HTTP address): `@bus_options(listen_flag="--zenoh-listen")`."""
    if command is None:
        return functools.partial(bus_options, listen_flag=listen_flag)

    @functools.wraps(command)
    def wrapper(*args, mode, connect, listen, zenoh_config, lease_ms, **kwargs):
        try:
            opts = SessionOptions.from_flags(mode, connect, listen, zenoh_config, lease_ms)
        except BusError as exc:
            raise click.UsageError(str(exc)) from None
        return command(*args, session_options=opts, **kwargs)

    decorators = [
        click.option("--mode", type=click.Choice(MODES), default="peer", show_default=True,
                     help="Zenoh mode of this process."),
        click.option("--connect", "-e", multiple=True, metavar="ENDPOINT",
                     help="Endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)."),
        click.option(listen_flag, *(("-l",) if listen_flag == "--listen" else ()), "listen", multiple=True, metavar="ENDPOINT",
                     help="Endpoint to listen on, e.g. tcp/127.0.0.1:0 (repeatable; default none, router: tcp/127.0.0.1:7447)."),
        click.option("--zenoh-config", type=click.Path(exists=True, dir_okay=False), default=None,
                     help="Zenoh JSON5 config file used as the base; the options above override it."),
        click.option("--lease-ms", type=click.IntRange(100, 600_000), default=DEFAULT_LEASE_MS, show_default=True,
                     help="Zenoh link lease: a hung peer is dropped after this long."),
    ]
    for decorator in reversed(decorators):
        wrapper = decorator(wrapper)
    return wrapper


class DefaultFrom(click.Option):
    """An option whose default is a constant of the module that owns it ("package.module:NAME"),
    imported only when the default is needed (the flag not given, or --help): a process does not
    load a node's module for a flag it does not run."""

    def __init__(self, *args: Any, default_from: str, **kwargs: Any):
        self.default_from = default_from
        super().__init__(*args, show_default=True, **kwargs)

    def get_default(self, ctx: click.Context, call: bool = True) -> Any:
        module, _, name = self.default_from.partition(":")
        return getattr(importlib.import_module(module), name)


DEADLINE = "qrts_swarm.nodes.lockstep:DEFAULT_DEADLINE_S"
CHECKPOINT_EVERY = "qrts_swarm.nodes.runtime:CHECKPOINT_EVERY"
SNAPSHOT_EVERY = "qrts_swarm.nodes.world:SNAPSHOT_EVERY"


def deadline_option(help: str) -> Callable:
    return click.option("--deadline", cls=DefaultFrom, default_from=DEADLINE, type=click.FloatRange(0.05, 600),
                        help=help)
