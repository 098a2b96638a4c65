"""`qrts-swarm run --engine bus`: a router, the world (one per site), the coordinator and N agent processes on loopback.

    summary = run_bus(cfg, Path("runs/latest"))

Order: free port -> router -> run.json -> coordinator, agents, world (each `python -m qrts_swarm ...`,
all in one process group, nodes/children.py, started before this process opens its own session) ->
progress from the world's metrics, while nodes/supervisor.py restarts what crashes and nodes/ctl_server.py
answers `ctl` directives -> when the world ends (or Ctrl-C, or the supervisor gives up): query every table,
SIGTERM the rest (they checkpoint), SIGKILL what is left after a grace period -> summary.json and the run
directory (nodes/run_summary.py), with every crash and restart. A crashed world resumes from its snapshot.
"""

from __future__ import annotations

import os
import shutil
import signal
import time
from pathlib import Path
from typing import Any, Callable

from qrts_swarm.bus import Bus, Inbox, SessionOptions, free_port, keys, loopback_endpoint
from qrts_swarm.bus.session import DEFAULT_LEASE_MS, MESH_UP_TO, TOPOLOGIES
from qrts_swarm.core.config import Config
from qrts_swarm.engine import rundir
from qrts_swarm.engine.run import ProgressBar, new_run_id
from qrts_swarm.nodes.children import Children, wait_for_port
from qrts_swarm.nodes.ctl_server import ControlServer
from qrts_swarm.nodes.lockstep import DEFAULT_DEADLINE_S
from qrts_swarm.nodes.run_config import bus_refusal, run_q_bound
from qrts_swarm.nodes.run_summary import collect_tables, write_run
from qrts_swarm.nodes.runtime import CHECKPOINT_EVERY
from qrts_swarm.nodes.supervisor import Supervisor, role_of

LEASE_MS_PER_PROCESS = 60  # a 74-process run (64 agents on 8 sites, a coordinator, the router): 4.4 s
LEASE_DEFAULT_UP_TO = 40  # processes: up to here the default lease (what the fault tests of 16 agents measure)
# a previous run's folders and files in --out: its checkpoints must not be resumed
STALE_FOLDERS = ("agents", "nodes", "logs", "world")
STALE_FILES = ("world.json", "world.npz", "coordinator.npz", "coordinator.prev.npz", "summary.json")


def run_bus(cfg: Config, out: Path, *, run_id: str | None = None, progress: bool = True,
            deadline_s: float = DEFAULT_DEADLINE_S, checkpoint_every: int = CHECKPOINT_EVERY,
            topology: str = "auto") -> dict[str, Any]:
    """Run the swarm as processes on a Zenoh bus on loopback; write the run directory; return the summary.
    `topology` (TOPOLOGIES): how the nodes reach each other, see `node_topology`."""
    cfg.validate()
    if refusal := bus_refusal(cfg):
        raise RuntimeError(refusal)
    run_id = run_id or new_run_id()
    out.mkdir(parents=True, exist_ok=True)
    for folder in (*STALE_FOLDERS, *(p.name for p in out.glob("site-*"))):  # site-<s>: a site's world's record
        shutil.rmtree(out / folder, ignore_errors=True)
    for name in STALE_FILES:
        (out / name).unlink(missing_ok=True)
    port = free_port()
    endpoint = loopback_endpoint(port)
    rundir.write_json(out / "run.json", {"schema": "qrts-swarm/run/1", "run_id": run_id, "engine": "bus",
                                         "endpoint": endpoint, "config": cfg.to_dict(), "launcher_pid": os.getpid()})
    interrupted = {"flag": False}
    previous = signal.signal(signal.SIGINT, lambda *_: interrupted.update(flag=True))
    children, control, bus = Children(out), None, None
    lease = ["--lease-ms", str(lease_ms(cfg))]
    common = ["--run", run_id, *node_topology(cfg, topology), "--connect", endpoint, "--out", str(out), "--config", str(out / "run.json"),
              "--deadline", str(deadline_s), *lease]
    commands: dict[str, Callable[[str], list[str]]] = {
        "agent": lambda agent: ["agent", *common, "--id", agent, "--checkpoint-every", str(checkpoint_every)],
        "coordinator": lambda _: ["coordinator", *common, "--checkpoint-every", str(checkpoint_every)],
        "world": lambda name: ["world", *common, *(["--site", name.rpartition("-")[2]] if cfg.sites > 1 else [])],
        "router": lambda _: ["router", "--listen", endpoint, *lease]}
    supervisor = Supervisor(children, commands)
    start = time.perf_counter()
    try:
        supervisor.start("router")
        wait_for_port(port, children)
        if cfg.aggregation == "coordinator":
            supervisor.start("coordinator")
        for agent in (f"a{i}" for i in range(cfg.agents)):
            supervisor.start(agent)
        worlds = [keys.world_id(site, cfg.sites) for site in range(cfg.sites)]  # one world server per site
        for world in worlds:
            supervisor.start(world)
        bus = Bus.open(SessionOptions(mode="client", connect=[endpoint], lease_ms=lease_ms(cfg)), run_id, "launcher", keys.LAUNCHER_ID,
                       q_bound=run_q_bound(cfg), token=False)
        world_metrics = Inbox()
        for world in worlds:
            bus.subscribe(keys.metrics(run_id, "world", world), "metrics", world_metrics)
        control = ControlServer(bus, supervisor, cfg.sites)
        bus.declare_token()
        _follow(cfg, children, control, world_metrics, progress, interrupted)
        if interrupted["flag"] or supervisor.failure is not None:
            children.stop(worlds)  # a world writes its record on SIGTERM
        tables = collect_tables(bus, cfg)
        # The launcher's own rejections (on the world's metrics key) belong in summary.json's "bus" too.
        rundir.write_json(out / "nodes" / "launcher-launcher.json", {"stats": bus.stats(), "pid": os.getpid()})
        children.stop([n for n in children.procs if n != "router" and n not in worlds])
        bus.close()
        bus = None
        children.stop(["router"])
    finally:
        if bus is not None:
            bus.close()
        children.kill_all()
        signal.signal(signal.SIGINT, previous)
    return write_run(cfg, out, run_id, endpoint, tables, time.perf_counter() - start, interrupted["flag"],
                     control.faults if control is not None else [], supervision=supervisor.report())


def node_topology(cfg: Config, topology: str = "auto") -> list[str]:
    """Every node's session options: a full peer mesh (each message one hop; the nodes listen too), or a star whose
    every node is a client of the router. auto: the mesh up to MESH_UP_TO processes. At 64 agents on 8 sites the mesh
    (75 processes, 2775 links) ran 2.7 ticks/s (coordinator) and 1.8 (p2p), and worlds missed agents' tokens at the
    start; the star ran 9.6 and 3.8 on half the CPU; at 32 agents on 4 sites, 19.1 and 8.9 against 26.7 and 12.1
    (docs/bus.md)."""
    if topology not in TOPOLOGIES:
        raise ValueError(f"topology {topology!r}: one of {', '.join(TOPOLOGIES)}")
    mesh = topology == "mesh" or (topology == "auto" and run_processes(cfg) <= MESH_UP_TO)
    return ["--mode", "peer", "--listen", "tcp/127.0.0.1:0"] if mesh else ["--mode", "client"]


def run_processes(cfg: Config) -> int:
    """The run's processes: agents, worlds, the coordinator and the router."""
    return cfg.agents + cfg.sites + (cfg.aggregation == "coordinator") + 1


def lease_ms(cfg: Config) -> int:
    """The Zenoh lease of every node of a run on this machine: the default, or longer for a large swarm, whose
    processes all share the cores (64 agents starting on 2 cores leave a process unscheduled for over a second)."""
    processes = run_processes(cfg)
    return DEFAULT_LEASE_MS if processes <= LEASE_DEFAULT_UP_TO else max(DEFAULT_LEASE_MS, LEASE_MS_PER_PROCESS * processes)


def _follow(cfg: Config, children: Children, control: ControlServer, world_metrics: Inbox, progress: bool,
            interrupted: dict[str, bool]) -> None:
    """Until the world is done (or Ctrl-C, or a failure): answer ctl directives, restart what crashed, show the
    world's progress and MCR. Before the first tick a child that exits is a start-up error (one line, its log)."""
    started, last_mcr, supervisor = False, None, control.supervisor
    with ProgressBar(progress, cfg.episodes * cfg.iterations) as report:
        while not supervisor.done() and supervisor.failure is None and not interrupted["flag"]:
            item = world_metrics.get(0.05)
            control.serve_requests()
            started = started or item is not None
            if not started:
                supervisor.check_started()
            else:
                supervisor.watch(control.tick)
            if item is not None:
                control.tick = item[1]["tick"]
            if item is not None and report is not None and item[1].get("mcr") is not None:
                last_mcr = item[1]["mcr"]
                report(item[1]["tick"], last_mcr)
        worlds = [proc for name, proc in children.procs.items() if role_of(name) == "world"]
        if report is not None and last_mcr is not None and worlds and all(proc.poll() == 0 for proc in worlds):
            report(cfg.episodes * cfg.iterations, last_mcr)  # metrics come once a second: show the end
