"""The live tools over a run's bus: `ctl` (list, spawn, kill, stop, cont), `monitor`, `fault`, `view`, `dashboard`
(ops/live/)."""

from __future__ import annotations

import functools
import json
import sys
from pathlib import Path
from typing import Any

import click

from qrts_swarm.cli.common import checked_id, fail
from qrts_swarm.cli.options import bus_options
from qrts_swarm.ops.live.faults import CHAOS_KINDS, CHAOS_ROLES

RUN_HELP = "Run directory of `qrts-swarm run` (reads run.json), or a run id with --connect."
SIGNALS = (("kill", "SIGKILL (kill -9)"), ("stop", "SIGSTOP (hang)"), ("cont", "SIGCONT (resume)"))


def _sub_run_option(f):
    """--run on a subcommand too (`ctl list --run R` as well as `ctl --run R list`); session options from the group."""
    @functools.wraps(f)
    @click.pass_context
    def wrapper(ctx, *args, run, **kwargs):
        parent = ctx.obj or {}
        run = run or parent.get("run")
        if not run:
            fail("--run: give the run directory (or a run id with --connect), e.g. --run runs/latest")
        return f(*args, run=run, session_options=parent.get("session_options"), **kwargs)

    return click.option("--run", "run", default=None, help="Run directory or run id (or give it to the group).")(wrapper)


def _ops_call(action):
    """Run one ops action; an OpsError (no launcher, refused directive, bad --run) is one line, exit 2."""
    from qrts_swarm.ops.live.control import OpsError

    try:
        return action()
    except OpsError as exc:
        fail(str(exc))


def _live_group(name: str, help_text: str) -> click.Group:
    """A group (ctl, fault) whose subcommands share its --run and bus options."""
    @click.group(name, help=help_text)
    @click.option("--run", "run", default=None, help=RUN_HELP)
    @bus_options
    @click.pass_context
    def group(ctx, run, session_options) -> None:
        ctx.obj = {"run": run, "session_options": session_options}

    return group


ctl = _live_group("ctl", """Control a live run through its launcher: list, spawn, kill, stop, cont nodes.

    Example: qrts-swarm ctl --run runs/first list
    """)


def _control(run, session_options):
    from qrts_swarm.ops.live.control import Control

    return _ops_call(lambda: Control(run, session_options))


def _member_line(m: dict[str, Any]) -> str:
    return (f"{m['id']:<12} {m['role']:<12} {str(m.get('pid') or '-'):>8} {str(m.get('host') or '-'):<16} "
            f"{'alive' if m.get('alive') else 'gone':<6} {m.get('started_by', '-')}")


@ctl.command("list")
@_sub_run_option
@click.option("--json", "as_json", is_flag=True, help="Print the list as one JSON array.")
def ctl_list(run, as_json, session_options) -> None:
    """Every node of the run: id, role, pid, host, alive, started-by (launcher | external)."""
    with _control(run, session_options) as control:
        members = _ops_call(control.list)
    if as_json:
        click.echo(json.dumps(members))
        return
    click.echo(f"{'id':<12} {'role':<12} {'pid':>8} {'host':<16} {'alive':<6} started-by")
    for member in members:
        click.echo(_member_line(member))


@ctl.command("spawn")
@_sub_run_option
@click.option("--id", "node_id", default=None, help="Agent id (default: the first free a<k>); a known id resumes its checkpoint.")
@click.option("--role", type=click.Choice(["agent", "world", "coordinator"]), default="agent", show_default=True,
              help="world / coordinator: start it again after a kill (it resumes).")
@click.option("--site", type=click.IntRange(0), default=None,
              help="A run with sites: the agent's site (a fresh id of it), or which site's world to start.")
def ctl_spawn(run, node_id, role, site, session_options) -> None:
    """Start a new node process (launched and supervised by the run's launcher)."""
    if node_id is not None:
        checked_id(node_id, "agent id")
    with _control(run, session_options) as control:
        result = _ops_call(lambda: control.spawn(node_id, role, site))
    click.echo(f"spawned {result['role']} {result['id']} (pid {result['pid']})")


def _signal_command(group: click.Group, open_ops, op: str, what: str) -> None:
    """`<group> kill|stop|cont NODE_ID`: a real signal, sent by the run's launcher (`stop --for S`: and SIGCONT
    S seconds later, also by the launcher: the only way to stop the router, which carries the `cont`)."""
    @group.command(op, help=f"{what} one node by id (through the launcher).", short_help=what)
    @click.argument("node_id")
    @_sub_run_option
    def command(node_id, run, session_options, **timed) -> None:
        checked_id(node_id, "node id")
        with open_ops(run, session_options) as ops:
            result = _ops_call(lambda: getattr(ops, op)(node_id, **{k: v for k, v in timed.items() if v is not None}))
        click.echo(f"{result['signal']} sent to {result['id']} (pid {result['pid']})")

    if op == "stop":
        click.option("--for", "for_s", type=click.FloatRange(0.1, 3600), default=None,
                     help="Seconds after which the launcher sends SIGCONT itself.")(command)


for _op, _what in SIGNALS:
    _signal_command(ctl, _control, _op, _what)


@click.command()
@click.option("--run", "run", required=True, help=RUN_HELP)
@click.option("--json", "as_json", is_flag=True, help="One JSON object per line (time, run_id, tick, members, swarm).")
@click.option("--once", is_flag=True, help="Print one view (after ~1 s of listening) and exit.")
@click.option("--interval", type=click.FloatRange(0.1, 60), default=1.0, show_default=True, help="Seconds between views.")
@bus_options
def monitor(run, as_json, once, interval, session_options) -> None:
    """Live view of every node of a run (rich table; --json for scripts)."""
    from qrts_swarm.ops.live import monitor as ops

    if once:
        view = _ops_call(lambda: ops.snapshot(run, session_options, listen_s=max(1.2, interval)))
        click.echo(json.dumps(view) if as_json else ops.render_text(view))
        return
    views = _ops_call(lambda: ops.watch(run, interval, session_options))
    try:
        if as_json:
            for view in views:
                click.echo(json.dumps(view), nl=True)
                sys.stdout.flush()
        else:
            ops.live(views)
    except KeyboardInterrupt:
        pass
    finally:
        views.close()


@click.command()
@click.option("--run", "run", required=True, help="Run directory of a live run (its run.json names the endpoint and track).")
@click.option("--frames", "frames_dir", type=click.Path(file_okay=False), default=None,
              help="Headless: write frame-NNNN.png and frames.json (what each frame shows) into this folder.")
@click.option("--gif", type=click.Path(dir_okay=False), default=None, help="Headless: write the frames as one GIF.")
@click.option("--seconds", type=click.FloatRange(0.5, 86400), default=10.0, show_default=True,
              help="Headless: how long to record (Ctrl-C ends it sooner and keeps the frames).")
@click.option("--interval", type=click.FloatRange(0.05, 10), default=0.25, show_default=True,
              help="Seconds between frames.")
@bus_options
def view(run, frames_dir, gif, seconds, interval, session_options) -> None:
    """The live arena of a run: every robot, its id, heading and state (learning, avoiding, holding, gone)."""
    from qrts_swarm.ops.live import view as ops

    if gif and Path(gif).suffix.lower() != ".gif":
        fail(f"--gif {gif}: name a .gif file")
    try:
        if frames_dir or gif:
            states = _ops_call(lambda: ops.record(run, seconds, frames_dir=Path(frames_dir) if frames_dir else None,
                                                  gif=Path(gif) if gif else None, interval=interval,
                                                  options=session_options))
            ticks = [s["tick"] for s in states if s["tick"] is not None]
            click.echo(f"{len(states)} frames, ticks {ticks[0] if ticks else '-'} to {ticks[-1] if ticks else '-'}"
                       + (f", {frames_dir}" if frames_dir else "") + (f", {gif}" if gif else ""))
        else:
            _ops_call(lambda: ops.show(run, interval, session_options))
    except ops.ViewError as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        pass


def _listen_address(value: str, flag: str = "--listen") -> tuple[str, int]:
    host, _, port = value.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        fail(f"{flag} {value}: give HOST:PORT, e.g. 127.0.0.1:8765")
    return host.strip("[]"), int(port)


@click.command()
@click.option("--run", "run", required=True, help="Run directory of a live run (its run.json names the endpoint and track).")
@click.option("--listen", "http_listen", default="127.0.0.1:8765", show_default=True,
              help="HOST:PORT the page is served on; loopback unless told (0.0.0.0: every interface, see docs/security.md).")
@click.option("--allow-control", is_flag=True,
              help="Buttons for kill, spawn, stop, cont and heal, each request checked against a random token printed here.")
@bus_options(listen_flag="--zenoh-listen")
def dashboard(run, http_listen, allow_control, session_options) -> None:
    """The live run in a browser: every robot, the members, MCR and SRP, the faults, the config (and its stream)."""
    from qrts_swarm.ops.live.dashboard import Dashboard
    from qrts_swarm.ops.live.view import ViewError

    host, port = _listen_address(http_listen)
    try:
        board = _ops_call(lambda: Dashboard(run, session_options, allow_control=allow_control))
    except ViewError as exc:
        fail(str(exc))
    try:
        board.serve(host, port, on_ready=lambda url: click.echo(f"dashboard of run {board.ref.run_id}: {url}", err=True))
    except KeyboardInterrupt:
        pass


fault = _live_group("fault", """Inject and heal faults in a live run: drop, delay, partition, heal, kill, stop, cont, chaos.

    Example: qrts-swarm fault --run runs/first partition a0,a1 a2,a3
    """)


def _faults(run, session_options):
    from qrts_swarm.ops.live.faults import Faults

    return _ops_call(lambda: Faults(run, session_options))


def _print_fault_replies(op: str, replies: list[dict]) -> None:
    applied = [r["node"] for r in replies if r.get("applied")]
    click.echo(f"{op}: applied by {', '.join(applied) or 'no node'} ({len(replies)} node(s) answered)")


def _link_command(op: str, help_text: str) -> None:
    @fault.command(op, help=help_text)
    @_sub_run_option
    @click.option("--from", "src", default="*", show_default=True, help="Sending node id, or * (any).")
    @click.option("--to", "dst", default="*", show_default=True, help="Receiving node id, or * (any).")
    @click.option("--node", default=None, help="Every link of this node (in and out); instead of --from/--to.")
    @click.option("--channel", default=None, help="With --from *: only this traffic (q, tick, act, qsw).")
    @click.option("--rate", type=click.FloatRange(0, 1), default=1.0 if op == "drop" else 0.0, show_default=True,
                  help="Fraction of messages dropped.")
    @click.option("--delay", "delay_s", type=click.FloatRange(0, 60), default=0.0, show_default=True,
                  help="Seconds each message is delayed.")
    def command(run, src, dst, node, channel, rate, delay_s, session_options) -> None:
        for value, what in ((src, "--from"), (dst, "--to"), (node, "--node")):
            if value not in (None, "*"):
                checked_id(value, f"{what} node id")
        with _faults(run, session_options) as faults:
            if node:
                replies = _ops_call(lambda: faults.node(node, rate=rate, delay_s=delay_s))
            else:
                replies = _ops_call(lambda: faults.link(src, dst, rate=rate, delay_s=delay_s, channel=channel))
        _print_fault_replies(op, replies)


_link_command("drop", "Drop a fraction of the messages on a link (--from A --to B), of a node (--node A) or everywhere.")
_link_command("delay", "Delay the messages on a link, of a node or everywhere (--delay S; --rate adds drops).")


@fault.command()
@_sub_run_option
@click.option("--sites", "by_site", is_flag=True,
              help="The groups name sites (e.g. `--sites 0 1,2`): each site's world and agents.")
@click.argument("groups", nargs=-1, required=True)
def partition(run, by_site, groups, session_options) -> None:
    """Split the members into groups (e.g. `a0,a1 a2,a3`); nodes in no group stay linked to all."""
    parsed = [[member for member in group.split(",") if member] for group in groups]
    if by_site and not all(member.isdigit() for group in parsed for member in group):
        fail(f"partition --sites {' '.join(groups)}: give site numbers, e.g. --sites 0 1,2")
    with _faults(run, session_options) as faults:
        replies = _ops_call(lambda: faults.partition_sites([[int(m) for m in g] for g in parsed]) if by_site
                            else faults.partition(parsed))
    _print_fault_replies("partition", replies)


@fault.command()
@_sub_run_option
def heal(run, session_options) -> None:
    """Clear every link fault and partition on every node."""
    with _faults(run, session_options) as faults:
        replies = _ops_call(faults.heal)
    _print_fault_replies("heal", replies)


for _op, _what in SIGNALS:
    _signal_command(fault, _faults, _op, _what)


@fault.command()
@_sub_run_option
@click.option("--duration", type=click.FloatRange(1, 3600), default=20.0, show_default=True, help="Seconds of chaos.")
@click.option("--seed", type=click.IntRange(0), default=0, show_default=True, help="Seed of the schedule.")
@click.option("--kinds", default=",".join(CHAOS_KINDS), show_default=True,
              help="Comma-separated fault kinds to draw from.")
@click.option("--roles", default=",".join(CHAOS_ROLES), show_default=True,
              help="Comma-separated roles whose nodes the faults hit.")
@click.option("--json", "as_json", is_flag=True, help="Print the report as one JSON object.")
def chaos(run, duration, seed, kinds, roles, as_json, session_options) -> None:
    """A random (seeded) schedule of faults, each held and healed; a report of what it cost.

    Exit 1 (after the report, with one line on stderr) when knowledge was lost, the swarm stopped ticking,
    a node or the router did not come back, or a fault could not be applied or healed: see the report's
    `verdict`.
    """
    from qrts_swarm.ops.live.faults import report_json

    chosen = tuple(k for k in kinds.split(",") if k)
    unknown = [k for k in chosen if k not in CHAOS_KINDS]
    if unknown or not chosen:
        fail(f"--kinds {kinds}: use some of {', '.join(CHAOS_KINDS)}")
    hit = tuple(r for r in roles.split(",") if r)
    if not hit or any(r not in CHAOS_ROLES for r in hit):
        fail(f"--roles {roles}: use some of {', '.join(CHAOS_ROLES)}")
    with _faults(run, session_options) as faults:
        report = _ops_call(lambda: faults.chaos(duration, seed, kinds=chosen, roles=hit))
    if as_json:
        click.echo(report_json(report))
    else:
        for event in report["faults"]:
            click.echo(f"{event['at_s']:>7.2f}s {event['kind']:<9} {json.dumps({k: v for k, v in event.items() if k not in ('kind', 'at_s')})}")
        for key in ("faults_applied", "roles_hit", "longest_stall_s", "stopped", "stopped_at_tick", "recovery_s_median",
                    "recovery_s_max", "unrecovered_faults", "late_heals", "published_updates", "knowledge_lost_rows",
                    "agreement"):
            click.echo(f"{key:>20}: {report[key]}")
    if not report["verdict"]["ok"]:
        fail("chaos: " + "; ".join(" ".join(p["detail"].split()) for p in report["verdict"]["problems"]), 1)  # one line
