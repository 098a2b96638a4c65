"""`qrts-swarm run` (the main job) and the process roles it starts: world, agent, coordinator, router.

Node processes start through these commands (`python -m qrts_swarm world ...`), so this module
imports only what a node needs: the node's own module is imported inside its command.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any

import click

from qrts_swarm.bus.session import MESH_UP_TO, TOPOLOGIES
from qrts_swarm.cli.common import checked_id, fail
from qrts_swarm.cli.options import CHECKPOINT_EVERY, SNAPSHOT_EVERY, DefaultFrom, bus_options, config_flags, \
    deadline_option, load_config

SUMMARY_KEYS = ("run_id", "engine", "agents", "iterations", "wall_s", "ticks_per_s", "mcr_final", "success_rate",
                "q_swarm_sha256")


@click.command()
@config_flags
@click.option("--engine", type=click.Choice(["bus", "inprocess"]), default="bus", show_default=True,
              help="bus: every agent its own process on a Zenoh bus; inprocess: all in this process.")
@click.option("--out", type=click.Path(file_okay=False), default="runs/latest", show_default=True,
              help="Run directory (run.json, summary.json, rewards, tables, pictures).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@click.option("--dashboard", "dashboard_listen", is_flag=False, flag_value="127.0.0.1:8765", default=None,
              metavar="[HOST:PORT]", help="bus: serve the live dashboard beside the run (default 127.0.0.1:8765); "
                                          "its URL is printed.")
@deadline_option("bus, lockstep: seconds a silent live member is waited for.")
@click.option("--topology", type=click.Choice(TOPOLOGIES), default="auto", show_default=True,
              help=f"bus: mesh (peers, one hop), star (clients of the router) or auto (mesh up to {MESH_UP_TO} "
                   "processes: agents, worlds, coordinator, router).")
def run(config_file, engine, out, quiet, dashboard_listen, deadline, topology, **flags) -> None:
    """Train the swarm (the main job) and write the run directory."""
    from qrts_swarm.engine.run import verdict

    cfg = load_config(config_file, flags)
    if engine == "inprocess" and dashboard_listen is not None:
        fail("--dashboard: the dashboard follows a bus run's messages; drop it, or use --engine bus")
    if engine == "inprocess" and topology != "auto":
        fail(f"--topology {topology}: how a bus run's nodes reach each other; drop it, or use --engine bus")
    if engine == "inprocess":
        from qrts_swarm.engine.run import run_inprocess

        summary = run_inprocess(cfg, Path(out), progress=not quiet)
    else:
        from qrts_swarm.engine.run import new_run_id
        from qrts_swarm.nodes.launcher import run_bus

        run_id = new_run_id()
        try:
            with _dashboard(Path(out), run_id, dashboard_listen):
                summary = run_bus(cfg, Path(out), run_id=run_id, progress=not quiet, deadline_s=deadline,
                                  topology=topology)
        except RuntimeError as exc:  # a node could not start (the message names the log file)
            fail(str(exc))
    _draw_run_pictures(Path(out))
    for key in SUMMARY_KEYS:
        click.echo(f"{key:>16}: {summary.get(key)}")
    click.echo(f"{'run directory':>16}: {out}")
    click.echo(f"{'the run':>16}: {verdict(summary)}")
    if summary.get("failure"):  # the supervisor gave up: what was learned is written, the run did not finish
        fail(summary["failure"], code=1)


def _dashboard(out: Path, run_id: str, listen: str | None):
    """`--dashboard`: the page beside the bus run (ops/live/dashboard.py), its URL printed; else nothing."""
    if listen is None:
        return contextlib.nullcontext()
    from qrts_swarm.cli.live import _listen_address
    from qrts_swarm.ops.live.dashboard import beside

    _listen_address(listen, "--dashboard")  # a bad HOST:PORT is one line before the run starts
    click.echo(f"dashboard: http://{listen}/ (from the run's first tick; log {out / 'logs' / 'dashboard.log'})", err=True)
    return beside(out, run_id, listen)


def _draw_run_pictures(out: Path) -> None:
    """Every run directory gets its pictures (mcr.png, trajectories.png, srp.png); a failure loses no results."""
    from qrts_swarm.ops.analysis.figures import RenderError, run_directory_pictures

    try:
        run_directory_pictures(out)
    except RenderError as exc:
        click.echo(f"qrts-swarm: note: no pictures drawn: {exc}", err=True)


def _node_options(f):
    """--run and --deadline, shared by world/agent/coordinator."""
    f = deadline_option("Lockstep: seconds a silent live member is waited for before the tick goes on.")(f)
    return click.option("--run", "run_id", required=True, help="Run id (from run.json).")(f)


def _serve(serve, *args: Any, **kwargs: Any) -> None:
    """Run a node's loop; bus setup problems are one line, exit 2."""
    from qrts_swarm.bus import BusError
    from qrts_swarm.nodes.runtime import setup_logging

    setup_logging()
    try:
        serve(*args, **kwargs)
    except BusError as exc:
        fail(str(exc))


def _out(out: str | None) -> Path | None:
    return Path(out) if out else None


@click.command()
@config_flags
@_node_options
@click.option("--out", type=click.Path(file_okay=False), default=None, help="Run directory (world.json/npz, stats).")
@click.option("--snapshot-every", cls=DefaultFrom, default_from=SNAPSHOT_EVERY, type=click.IntRange(0),
              help="Ticks between world snapshots in <out>/world/ (0: none); a restarted world resumes from one.")
@click.option("--site", type=click.IntRange(0), default=0, show_default=True,
              help="With --sites K > 1: the site (0 to K-1) this world simulates; start one world per site.")
@bus_options
def world(config_file, run_id, deadline, out, snapshot_every, site, session_options, **flags) -> None:
    """The world server: robots, observations, actions, rewards (one process per site)."""
    from qrts_swarm.nodes import world as node
    from qrts_swarm.nodes.run_config import bus_refusal

    cfg = load_config(config_file, flags)
    if refusal := bus_refusal(cfg):
        fail(refusal)
    if site >= cfg.sites:
        fail(f"--site {site}: this run has {cfg.sites} site(s), numbered 0 to {cfg.sites - 1}")
    _serve(node.serve, cfg, checked_id(run_id, "run id"), session_options, _out(out),
           deadline_s=deadline, snapshot_every=snapshot_every, site=site)


@click.command()
@_node_options
@click.option("--id", "agent_id", required=True, help="Agent id, e.g. a5 (a<k> uses random stream k).")
@click.option("--out", type=click.Path(file_okay=False), default=None,
              help="Run directory: checkpoints <out>/agents/<id>.npz (resumed on restart), stats.")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
              help="Config (or run.json); default: asked from the world on the bus.")
@click.option("--checkpoint-every", cls=DefaultFrom, default_from=CHECKPOINT_EVERY, type=click.IntRange(0),
              help="Ticks between checkpoints (0: only at start and exit).")
@bus_options
def agent(run_id, deadline, agent_id, out, config_file, checkpoint_every, session_options) -> None:
    """One learning agent (Q_i), joining a live run."""
    from qrts_swarm.nodes import agent as node

    cfg = load_config(config_file, {}) if config_file else None
    _serve(node.serve, cfg, checked_id(run_id, "run id"), checked_id(agent_id, "agent id"), session_options,
           _out(out), deadline_s=deadline, checkpoint_every=checkpoint_every)


@click.command()
@_node_options
@click.option("--out", type=click.Path(file_okay=False), default=None, help="Run directory (coordinator.npz, stats).")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), required=True, help="Config (or run.json).")
@click.option("--checkpoint-every", cls=DefaultFrom, default_from=CHECKPOINT_EVERY, type=click.IntRange(0),
              help="Ticks between Q_sw checkpoints (0: only at exit).")
@bus_options
def coordinator(run_id, deadline, out, config_file, checkpoint_every, session_options) -> None:
    """The Q-RTS coordinator: keeps Q_sw (eq. 3) over every member's rows."""
    from qrts_swarm.nodes import coordinator as node

    cfg = load_config(config_file, {})
    _serve(node.serve, cfg, checked_id(run_id, "run id"), session_options, _out(out),
           deadline_s=deadline, checkpoint_every=checkpoint_every)


@click.command()
@bus_options
def router(session_options) -> None:
    """A Zenoh router (listens on --listen, default tcp/127.0.0.1:7447) until SIGINT/SIGTERM."""
    import threading

    from qrts_swarm.bus import BusError, loopback_endpoint, run_router
    from qrts_swarm.bus.session import DEFAULT_ROUTER_PORT
    from qrts_swarm.nodes.runtime import watch_parent

    stop = threading.Event()
    watch_parent(stop)
    listening = ", ".join(session_options.listen) or loopback_endpoint(DEFAULT_ROUTER_PORT)
    try:
        run_router(session_options, stop=stop, on_ready=lambda _s: click.echo(f"router listening on {listening}", err=True))
    except BusError as exc:
        fail(str(exc))
