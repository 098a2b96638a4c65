"""`qrts-swarm`: thin click commands over the engine, nodes and ops layers.

Bad input (a wrong flag, a malformed config, an unreadable file) prints one line naming the
problem and the fix, and exits with code 2; never a traceback.
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import sys
from pathlib import Path
from typing import Any

import click

from qrts_swarm import __version__
from qrts_swarm.bus.session import add_click_options
from qrts_swarm.core.config import Config, ConfigError
from qrts_swarm.core.tracks import TrackError, get_track

USER_ERRORS: tuple[type[BaseException], ...] = (ConfigError,)


def fail(message: str) -> None:
    """One line on stderr, exit code 2 (the click convention for usage errors)."""
    click.echo(f"qrts-swarm: error: {message}", err=True)
    sys.exit(2)


def read_json(path: str, flag: str, hint: str = "") -> Any:
    """The JSON file given to `flag`, or one line naming what is wrong with it."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        fail(f"{flag} {path}: no such file")
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        fail(f"{flag} {path}: not valid JSON ({exc}){hint}")
    except OSError as exc:  # a directory, no permission, ...
        fail(f"{flag} {path}: cannot be read ({exc.strerror or exc})")


def load_config(config_file: str | None, overrides: dict[str, Any]) -> Config:
    """Config from an optional JSON file, then the command-line flags that were given."""
    data: dict[str, Any] = {}
    if config_file:
        data = read_json(config_file, "--config", "; see docs for the format")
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
@click.option("--engine", type=click.Choice(["bus", "inprocess"]), default="bus", show_default=True,
              help="bus: every agent its own process on a Zenoh bus; inprocess: all in this process.")
@click.option("--out", type=click.Path(file_okay=False), default="runs/latest", show_default=True,
              help="Run directory (run.json, summary.json, rewards, tables, plot).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@click.option("--deadline", type=click.FloatRange(0.05, 600), default=2.0, show_default=True,
              help="bus, lockstep: seconds a silent live member is waited for.")
def run(config_file, engine, out, quiet, deadline, **overrides) -> None:
    """Train the swarm (the main job) and write the run directory."""
    cfg = load_config(config_file, overrides)
    if engine == "inprocess":
        from qrts_swarm.engine.run import run_inprocess

        summary = run_inprocess(cfg, Path(out), progress=not quiet)
    else:
        from qrts_swarm.nodes.launcher import run_bus

        try:
            summary = run_bus(cfg, Path(out), progress=not quiet, deadline_s=deadline)
        except RuntimeError as exc:  # a node could not start (the message names the log file)
            fail(str(exc))
    _render_run_pictures(Path(out))
    _print_summary(summary, out)


def _render_run_pictures(out: Path) -> None:
    """Every run directory gets its pictures (mcr.png, trajectories.png, srp.png); a failure loses no results."""
    from qrts_swarm.ops.analysis.figures import RenderError, run_directory_pictures

    try:
        run_directory_pictures(out)
    except RenderError as exc:
        click.echo(f"qrts-swarm: note: no pictures drawn: {exc}", err=True)


def _node_options(f):
    """--run and --deadline, shared by world/agent/coordinator."""
    f = click.option("--deadline", type=click.FloatRange(0.05, 600), default=2.0, show_default=True,
                     help="Lockstep: seconds a silent live member is waited for before the tick goes on.")(f)
    return click.option("--run", "run_id", required=True, help="Run id (from run.json).")(f)


def _checked_id(value: str, what: str) -> str:
    from qrts_swarm.bus import keys

    try:
        return keys.check_id(value, what)
    except keys.BadKey as exc:
        fail(str(exc))
    raise AssertionError("unreachable")


def _serve(serve, *args, **kwargs) -> None:
    """Run a node's loop; bus setup problems are one line, exit 2."""
    from qrts_swarm.bus import BusError
    from qrts_swarm.nodes.runtime import setup_logging

    setup_logging()
    try:
        serve(*args, **kwargs)
    except BusError as exc:
        fail(str(exc))


@cli.command()
@config_options
@_node_options
@click.option("--out", type=click.Path(file_okay=False), default=None, help="Run directory (world.json/npz, stats).")
@click.option("--snapshot-every", type=click.IntRange(0), default=500, show_default=True,
              help="Ticks between world snapshots in <out>/world/ (0: none); a restarted world resumes from one.")
@add_click_options
def world(config_file, run_id, deadline, out, snapshot_every, session_options, **overrides) -> None:
    """The world server: robots, observations, actions, rewards (one process)."""
    from qrts_swarm.nodes import world as node

    cfg = load_config(config_file, overrides)
    _serve(node.serve, cfg, _checked_id(run_id, "run id"), session_options, Path(out) if out else None,
           deadline_s=deadline, snapshot_every=snapshot_every)


@cli.command()
@_node_options
@click.option("--id", "agent_id", required=True, help="Agent id, e.g. a5 (a<k> uses random stream k).")
@click.option("--out", type=click.Path(file_okay=False), default=None,
              help="Run directory: checkpoints <out>/agents/<id>.npz (resumed on restart), stats.")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
              help="Config (or run.json); default: asked from the world on the bus.")
@click.option("--checkpoint-every", type=click.IntRange(0), default=1000, show_default=True,
              help="Ticks between checkpoints (0: only at start and exit).")
@add_click_options
def agent(run_id, deadline, agent_id, out, config_file, checkpoint_every, session_options) -> None:
    """One learning agent (Q_i), joining a live run."""
    from qrts_swarm.nodes import agent as node

    cfg = load_config(config_file, {}) if config_file else None
    _serve(node.serve, cfg, _checked_id(run_id, "run id"), _checked_id(agent_id, "agent id"), session_options,
           Path(out) if out else None, deadline_s=deadline, checkpoint_every=checkpoint_every)


@cli.command()
@_node_options
@click.option("--out", type=click.Path(file_okay=False), default=None, help="Run directory (coordinator.npz, stats).")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), required=True, help="Config (or run.json).")
@click.option("--checkpoint-every", type=click.IntRange(0), default=1000, show_default=True,
              help="Ticks between Q_sw checkpoints (0: only at exit).")
@add_click_options
def coordinator(run_id, deadline, out, config_file, checkpoint_every, session_options) -> None:
    """The Q-RTS coordinator: keeps Q_sw (eq. 3) over every member's rows."""
    from qrts_swarm.nodes import coordinator as node

    cfg = load_config(config_file, {})
    _serve(node.serve, cfg, _checked_id(run_id, "run id"), session_options, Path(out) if out else None,
           deadline_s=deadline, checkpoint_every=checkpoint_every)


@cli.command()
@add_click_options
def router(session_options) -> None:
    """A Zenoh router (listens on --listen, default tcp/127.0.0.1:7447) until SIGINT/SIGTERM."""
    import threading

    from qrts_swarm.bus import BusError, run_router
    from qrts_swarm.nodes.runtime import watch_parent

    stop = threading.Event()
    watch_parent(stop)
    try:
        run_router(session_options, stop=stop, on_ready=lambda _s: click.echo(
            f"router listening on {', '.join(session_options.listen) or 'tcp/127.0.0.1:7447'}", err=True))
    except BusError as exc:
        fail(str(exc))


def _run_option(f):
    return click.option("--run", "run", required=True,
                        help="Run directory of `qrts-swarm run` (reads run.json), or a run id with --connect.")(f)


def _sub_run_option(f):
    """--run on a subcommand too (`ctl list --run R` as well as `ctl --run R list`); session options from the group."""
    import functools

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


@cli.group()
@click.option("--run", "run", default=None,
              help="Run directory of `qrts-swarm run` (reads run.json), or a run id with --connect.")
@add_click_options
@click.pass_context
def ctl(ctx, run, session_options) -> None:
    """Control a live run through its launcher: list, spawn, kill, stop, cont nodes.

    Example: qrts-swarm ctl --run runs/first list
    """
    ctx.obj = {"run": run, "session_options": session_options}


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
def ctl_spawn(run, node_id, role, session_options) -> None:
    """Start a new node process (launched and supervised by the run's launcher)."""
    if node_id is not None:
        _checked_id(node_id, "agent id")
    with _control(run, session_options) as control:
        result = _ops_call(lambda: control.spawn(node_id, role))
    click.echo(f"spawned {result['role']} {result['id']} (pid {result['pid']})")


def _signal_command(group: click.Group, open_ops, op: str, what: str) -> None:
    """`<group> kill|stop|cont NODE_ID`: a real signal, sent by the run's launcher."""
    @group.command(op, help=f"{what} one node by id (through the launcher).", short_help=what)
    @click.argument("node_id")
    @_sub_run_option
    def command(node_id, run, session_options) -> None:
        _checked_id(node_id, "node id")
        with open_ops(run, session_options) as ops:
            result = _ops_call(lambda: getattr(ops, op)(node_id))
        click.echo(f"{result['signal']} sent to {result['id']} (pid {result['pid']})")


SIGNALS = (("kill", "SIGKILL (kill -9)"), ("stop", "SIGSTOP (hang)"), ("cont", "SIGCONT (resume)"))
for _op, _what in SIGNALS:
    _signal_command(ctl, _control, _op, _what)


@cli.command()
@_run_option
@click.option("--json", "as_json", is_flag=True, help="One JSON object per line (time, run_id, tick, members, swarm).")
@click.option("--once", is_flag=True, help="Print one view (after ~1 s of listening) and exit.")
@click.option("--interval", type=click.FloatRange(0.1, 60), default=1.0, show_default=True, help="Seconds between views.")
@add_click_options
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


@cli.group()
@click.option("--run", "run", default=None,
              help="Run directory of `qrts-swarm run` (reads run.json), or a run id with --connect.")
@add_click_options
@click.pass_context
def fault(ctx, run, session_options) -> None:
    """Inject and heal faults in a live run: drop, delay, partition, heal, kill, stop, cont, chaos.

    Example: qrts-swarm fault --run runs/first partition a0,a1 a2,a3
    """
    ctx.obj = {"run": run, "session_options": session_options}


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
                _checked_id(value, f"{what} node id")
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
@click.argument("groups", nargs=-1, required=True)
def partition(run, groups, session_options) -> None:
    """Split the members into groups (e.g. `a0,a1 a2,a3`); nodes in no group stay linked to all."""
    parsed = [[member for member in group.split(",") if member] for group in groups]
    with _faults(run, session_options) as faults:
        replies = _ops_call(lambda: faults.partition(parsed))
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
@click.option("--kinds", default="drop,delay,partition,stop,kill", show_default=True,
              help="Comma-separated fault kinds to draw from.")
@click.option("--json", "as_json", is_flag=True, help="Print the report as one JSON object.")
def chaos(run, duration, seed, kinds, as_json, session_options) -> None:
    """A random (seeded) schedule of faults, each held and healed; a report of what it cost."""
    from qrts_swarm.ops.live.faults import CHAOS_KINDS, report_json

    chosen = tuple(k for k in kinds.split(",") if k)
    unknown = [k for k in chosen if k not in CHAOS_KINDS]
    if unknown or not chosen:
        fail(f"--kinds {kinds}: use some of {', '.join(CHAOS_KINDS)}")
    with _faults(run, session_options) as faults:
        report = _ops_call(lambda: faults.chaos(duration, seed, kinds=chosen))
    if as_json:
        click.echo(report_json(report))
        return
    for event in report["faults"]:
        click.echo(f"{event['at_s']:>7.2f}s {event['kind']:<9} {json.dumps({k: v for k, v in event.items() if k not in ('kind', 'at_s')})}")
    for key in ("faults_applied", "longest_stall_s", "recovery_s_median", "recovery_s_max", "published_rows",
                "qsw_rows_filled", "knowledge_lost_rows", "agreement"):
        click.echo(f"{key:>20}: {report[key]}")


def _print_summary(summary: dict[str, Any], out: str) -> None:
    keys = ("run_id", "engine", "agents", "iterations", "wall_s", "ticks_per_s", "mcr_final", "success_rate",
            "q_swarm_sha256")
    for key in keys:
        click.echo(f"{key:>16}: {summary.get(key)}")
    click.echo(f"{'run directory':>16}: {out}")


@cli.group()
def experiment() -> None:
    """The paper's experiments (Figs. 6-10, Table 2): figures and results.json."""


def _experiment_command(name: str, summary: str) -> None:
    @experiment.command(name, help=f"{summary}.", short_help=summary)
    @click.option("--quick", is_flag=True, help="Smoke-test sizes (under 2 minutes on 2 cores), same pipeline.")
    @click.option("--out", type=click.Path(file_okay=False), default=None,
                  help="Output folder for the PNGs, results.json and runs/ (one file per finished run: the same "
                       "command again resumes) [default: runs/experiments/NAME].")
    @click.option("--seed", type=int, default=0, show_default=True, help="Seed of every run.")
    @click.option("--jobs", type=int, default=2, show_default=True, help="Worker processes (one core each).")
    @click.option("--dry-run", is_flag=True, help="Print the runs and the estimated wall time; run nothing.")
    @click.option("--quiet", is_flag=True, help="No progress bar.")
    def command(quick, out, seed, jobs, dry_run, quiet) -> None:
        from qrts_swarm.ops.analysis import experiments as ops

        if jobs < 1:
            fail(f"--jobs {jobs}: use at least 1 worker")
        if seed < 0:
            fail(f"--seed {seed}: use a non-negative integer")
        out_dir = Path(out or f"runs/experiments/{name}")
        if out_dir.exists() and not out_dir.is_dir():
            fail(f"--out {out_dir}: is a file; pass a folder")
        runs = ops.plan([name], ops.QUICK if quick else ops.FULL, seed)
        if dry_run:
            for spec in runs:
                click.echo(f"{spec.name:>14}: {spec.agents} agent(s), D = {spec.step_delay}, {spec.track}, "
                           f"{spec.ticks():,} ticks, ~{spec.estimated_s():,.0f} s")
            click.echo(f"{'total':>14}: {sum(s.ticks() for s in runs):,} ticks, "
                       f"~{ops.estimate_wall_s(runs, jobs) / 60:,.1f} min with {jobs} worker(s)")
            return
        command = " ".join(["qrts-swarm experiment", name, *(["--quick"] if quick else []), "--out",
                            shlex.quote(str(out_dir)), "--seed", str(seed), "--jobs", str(jobs)])
        results = ops.run_experiments([name], out_dir, quick=quick, seed=seed, jobs=jobs, progress=not quiet,
                                      command=command)
        for key in ("srp_final", "convergence_iteration", "full_run_estimate"):
            if key in results:
                click.echo(f"{key:>22}: {json.dumps(results[key])}")
        click.echo(f"{'wall_s':>22}: {results['wall_s']}")
        click.echo(f"{'results':>22}: {out_dir / 'results.json'}")


def _register_experiments() -> None:
    from qrts_swarm.ops.analysis.experiments import ALL, EXPERIMENTS

    for name, exp in EXPERIMENTS.items():
        _experiment_command(name, f"{exp.paper}: {exp.summary}")
    _experiment_command(ALL, "Every experiment above, in parallel workers, largest run first")


_register_experiments()


@experiment.command("study", short_help="The reproduction study: both readings, sharing, certificates, over seeds")
@click.option("--quick", is_flag=True, help="CI sizes (under 3 minutes on 2 cores), same pipeline.")
@click.option("--out", type=click.Path(file_okay=False), default="runs/study", show_default=True,
              help="Output folder: results.json, the PNGs and runs/ (the same command again resumes).")
@click.option("--jobs", type=int, default=2, show_default=True, help="Worker processes (one core each).")
@click.option("--dry-run", is_flag=True, help="Print the grid and the estimated wall time; run nothing.")
@click.option("--quiet", is_flag=True, help="No progress bars: one line per finished run.")
def experiment_study(quick, out, jobs, dry_run, quiet) -> None:
    """The reproduction study (docs/results.md): the arms of ops/analysis/study.py at 1, 4 and 8 agents over seeds."""
    from qrts_swarm.ops.analysis import study

    if jobs < 1:
        fail(f"--jobs {jobs}: use at least 1 worker")
    out_dir = Path(out)
    if out_dir.exists() and not out_dir.is_dir():
        fail(f"--out {out_dir}: is a file; pass a folder")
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
                        shlex.quote(str(out_dir)), "--jobs", str(jobs)])
    results = study.run_study(out_dir, quick=quick, jobs=jobs, progress=not quiet, command=command)
    for key in ("reproduction_arm", "srp_final", "convergence_iteration", "sharing_speedup"):
        click.echo(f"{key:>22}: {json.dumps(results[key])}")
    click.echo(f"{'wall_s':>22}: {results['wall_s']}")
    click.echo(f"{'results':>22}: {out_dir / 'results.json'}")


@experiment.command("report")
@click.option("--results", "results_file", type=click.Path(dir_okay=False), required=True,
              help="results.json of an `experiment` run.")
@click.option("--out", type=click.Path(dir_okay=False), default="docs/results.md", show_default=True,
              help="Markdown page to write; its figures go to figures/ beside it.")
def experiment_report(results_file, out) -> None:
    """Write the results page (and redraw its figures) from a results.json."""
    from qrts_swarm.ops.analysis.report import write_report

    click.echo(f"wrote {write_report(_load_results(results_file), Path(out))}")


def _load_results(results_file: str) -> dict[str, Any]:
    """A results.json of `qrts-swarm experiment`, or one line naming what is wrong with the file."""
    from qrts_swarm.ops.analysis.experiments import RESULTS_SCHEMA

    results = read_json(results_file, "--results")
    if not isinstance(results, dict) or results.get("schema") != RESULTS_SCHEMA:
        fail(f"--results {results_file}: not a results.json of `qrts-swarm experiment` (schema {RESULTS_SCHEMA})")
    return results


@cli.command()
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


@cli.command("export-robotarium")
@click.option("--q", "q_file", type=click.Path(dir_okay=False), required=True,
              help="Table file: the tables.npz of a run (its swarm table, array q).")
@click.option("--agents", type=click.IntRange(1, 50), required=True, help="Robots on the Robotarium (1-50).")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="The Python script to write.")
@click.option("--iterations", type=click.IntRange(1), default=5000, show_default=True,
              help="Iterations the script runs (0.033 s each on the testbed).")
@click.option("--track", type=str, default=None,
              help="Track preset or JSON track file [default: the one the table was trained on].")
@click.option("--seed", type=int, default=0, show_default=True, help="Initial poses and tie breaks.")
def export_robotarium_command(q_file, agents, out, iterations, track, seed) -> None:
    """Write ONE self-contained script the Robotarium accepts (rps + numpy), carrying the table."""
    from qrts_swarm.engine.rundir import CheckpointError
    from qrts_swarm.ops.export.robotarium import export_robotarium

    try:
        path = export_robotarium(Path(q_file), agents=agents, out=Path(out), iterations=iterations, track=track,
                                 seed=seed)
    except (CheckpointError, TrackError, ConfigError) as exc:
        fail(str(exc))
    click.echo(f"wrote {path}: {agents} robot(s), {iterations} iterations; run it with "
               f"`python {path}` (rps) or submit it to the Robotarium")


@cli.command()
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
