"""`qrts-swarm run --engine bus`: a router, the world, the coordinator and N agent processes on loopback.

    summary = run_bus(cfg, Path("runs/latest"))

Order: free port -> router -> run.json -> coordinator, agents, world (each `python -m qrts_swarm ...`,
all in one process group, started before this process opens its own session) -> progress from the
world's metrics -> when the world ends (or Ctrl-C): query every table, SIGTERM the rest (they
checkpoint), SIGKILL what is left after a grace period -> summary.json and the run directory through
engine.run.summarize / write_results.

Supervisor: while the run lasts the launcher answers `ctl` directives sent to `ctl/req/launcher`
(list, spawn, kill, stop, cont; see docs/operations.md) on `ctl/reply/<request_id>`, and records
every fault directive and process signal in summary.json "faults". A world that dies by a signal
ends nothing: the run goes on when a world is spawned again (it resumes from its snapshot).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from qrts_swarm.bus import Bus, Inbox, Membership, SessionOptions, free_port, keys, loopback_endpoint
from qrts_swarm.core.config import Config
from qrts_swarm.core.qrts import swarm_aggregate
from qrts_swarm.core.state import N_ACTIONS, N_STATES
from qrts_swarm.engine import rundir
from qrts_swarm.engine.run import ProgressBar, new_run_id, summarize, write_results
from qrts_swarm.engine.train import TrainResult
from qrts_swarm.nodes.agent import checkpoint_path
from qrts_swarm.nodes.common import DEFAULT_DEADLINE_S, PARENT_ENV, agent_index, run_q_bound
from qrts_swarm.nodes.world import load_record

log = logging.getLogger("qrts_swarm.nodes.launcher")
GRACE_S = 2.0  # SIGTERM -> SIGKILL
ROUTER_READY_S = 30.0
WORLD_GONE_S = 120.0  # a world killed by a signal and not spawned again within this long ends the run
CTL_OPS = ("list", "spawn", "kill", "stop", "cont")
SIGNALS = {"kill": signal.SIGKILL, "stop": signal.SIGSTOP, "cont": signal.SIGCONT, "term": signal.SIGTERM}


class Children:
    """The launched processes, one process group, killed on every exit path."""

    def __init__(self, out: Path):
        self.procs: dict[str, subprocess.Popen] = {}
        self.pgid: int | None = None
        self.logs = out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)

    def start(self, name: str, args: list[str]) -> subprocess.Popen:
        log_file = open(self.logs / f"{name}.log", "wb")
        proc = subprocess.Popen([sys.executable, "-m", "qrts_swarm", *args], stdin=subprocess.DEVNULL,
                                stdout=log_file, stderr=subprocess.STDOUT, env={**os.environ, PARENT_ENV: str(os.getpid())},
                                process_group=0 if self.pgid is None else self.pgid)
        log_file.close()
        if self.pgid is None:
            self.pgid = proc.pid
        self.procs[name] = proc
        return proc

    def check_started(self) -> None:
        """Before the first tick every child must be alive; else one line naming its log."""
        for name, proc in self.procs.items():
            if proc.poll() is not None:
                raise RuntimeError(f"{name} exited with code {proc.returncode} before the run began; "
                                   f"see {self.logs / (name + '.log')}")

    def running(self, name: str) -> bool:
        return name in self.procs and self.procs[name].poll() is None

    def stop(self, names: list[str], grace: float = GRACE_S) -> None:
        """SIGTERM `names`, wait up to `grace`, then SIGKILL the ones left."""
        procs = [self.procs[n] for n in names if self.running(n)]
        for proc in procs:
            proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace
        for proc in procs:
            try:
                proc.wait(timeout=max(0.05, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                try:
                    proc.wait(timeout=2.0)
                except subprocess.TimeoutExpired:  # a loaded machine may reap it later: kill_all() waits again
                    log.warning("%s not reaped 2 s after SIGKILL", proc.args[3] if len(proc.args) > 3 else proc.pid)

    def kill_all(self) -> None:
        """Last resort on every exit path: the whole group, then reap."""
        if self.pgid is not None:
            try:
                os.killpg(self.pgid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        for proc in self.procs.values():
            try:
                proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                pass


def run_bus(cfg: Config, out: Path, *, run_id: str | None = None, progress: bool = True,
            deadline_s: float = DEFAULT_DEADLINE_S, checkpoint_every: int = 1000) -> dict[str, Any]:
    """Run the swarm as processes on a Zenoh bus on loopback; write the run directory; return the summary."""
    cfg.validate()
    run_id = run_id or new_run_id()
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("agents", "nodes", "logs", "world"):  # a previous run's checkpoints must not be resumed
        shutil.rmtree(out / stale, ignore_errors=True)
    for stale in ("world.json", "world.npz", "coordinator.npz", "coordinator.prev.npz", "summary.json"):
        (out / stale).unlink(missing_ok=True)
    port = free_port()
    endpoint = loopback_endpoint(port)
    rundir.write_json(out / "run.json", {"schema": "qrts-swarm/run/1", "run_id": run_id, "engine": "bus",
                                         "endpoint": endpoint, "config": cfg.to_dict(),
                                         "launcher_pid": os.getpid()})
    interrupted = {"flag": False}
    previous = signal.signal(signal.SIGINT, lambda *_: interrupted.update(flag=True))
    children = Children(out)
    supervisor = None
    agent_ids = [f"a{i}" for i in range(cfg.agents)]
    start = time.perf_counter()
    bus = None
    try:
        children.start("router", ["router", "--listen", endpoint])
        _wait_for_port(port, children)
        common = ["--run", run_id, "--mode", "peer", "--listen", "tcp/127.0.0.1:0", "--connect", endpoint, "--out", str(out), "--config", str(out / "run.json")]
        timing = ["--deadline", str(deadline_s)]
        if cfg.aggregation == "coordinator":
            children.start("coordinator", ["coordinator", *common, *timing, "--checkpoint-every", str(checkpoint_every)])
        for agent in agent_ids:
            children.start(agent, ["agent", *common, *timing, "--id", agent, "--checkpoint-every", str(checkpoint_every)])
        children.start("world", ["world", *common, *timing])
        bus = Bus.open(SessionOptions(mode="client", connect=[endpoint]), run_id, "launcher", keys.LAUNCHER_ID,
                       q_bound=run_q_bound(cfg), token=False)
        world_metrics = Inbox()
        bus.subscribe(keys.metrics(run_id, "world", "world"), "metrics", world_metrics)
        supervisor = Supervisor(bus, children, {
            "agent": lambda agent: ["agent", *common, *timing, "--id", agent, "--checkpoint-every", str(checkpoint_every)],
            "coordinator": lambda _: ["coordinator", *common, *timing, "--checkpoint-every", str(checkpoint_every)],
            "world": lambda _: ["world", *common, *timing]})
        bus.declare_token()
        started = False
        last_mcr = None
        with ProgressBar(progress, cfg.episodes * cfg.iterations) as report:
            while not supervisor.world_done() and not interrupted["flag"]:
                item = world_metrics.get(0.05)
                supervisor.serve_requests()
                started = started or item is not None
                if not started:
                    children.check_started()
                if item is not None:
                    supervisor.tick = item[1]["tick"]
                if item is not None and report is not None and item[1].get("mcr") is not None:
                    last_mcr = item[1]["mcr"]
                    report(item[1]["tick"], last_mcr)
            world = children.procs.get("world")
            if report is not None and last_mcr is not None and world is not None and world.poll() == 0:
                report(cfg.episodes * cfg.iterations, last_mcr)  # metrics come once a second: show the end
        if interrupted["flag"]:
            children.stop(["world"])  # the world writes its record on SIGTERM
        tables = _collect_tables(bus, cfg)
        # The launcher's own rejections (on the world's metrics key) belong in summary.json's "bus" too.
        rundir.write_json(out / "nodes" / "launcher-launcher.json", {"stats": bus.stats(), "pid": os.getpid()})
        children.stop([n for n in children.procs if n not in ("router", "world")])
        bus.close()
        bus = None
        children.stop(["router"])
    finally:
        if bus is not None:
            bus.close()
        children.kill_all()
        signal.signal(signal.SIGINT, previous)
    wall_s = time.perf_counter() - start
    return _write(cfg, out, run_id, endpoint, tables, wall_s, interrupted["flag"], supervisor.faults)


class Supervisor:
    """The launcher's answers to `ctl` directives: spawn, kill, stop, cont one node, list every node.

    list merges the bus's Membership with this process table and the nodes' metrics (pid, host), so an
    agent started by hand in another shell is listed too (started_by "external") and can be signalled
    when it runs on this host.
    """

    def __init__(self, bus: Bus, children: Children, commands: dict[str, Any]):
        self.bus, self.children, self.commands = bus, children, commands
        self.requests, self.fault_requests, self.metrics = Inbox(), Inbox(), Inbox()
        bus.subscribe(keys.ctl(bus.run_id, keys.LAUNCHER_ID), "ctl", self.requests)
        bus.subscribe(keys.ctl(bus.run_id, keys.ALL_TARGETS), "ctl", self.requests)
        bus.subscribe(keys.fault(bus.run_id), "fault", self.fault_requests)
        bus.subscribe(keys.metrics_all(bus.run_id), "metrics", self.metrics)
        self.membership = Membership(bus)
        self.seen: dict[tuple[str, str], dict[str, Any]] = {}  # latest metrics per (role, id)
        self.faults: list[dict[str, Any]] = []
        self.tick = 0
        self._world_gone_at: float | None = None
        self._host = socket.gethostname()
        self._answered: dict[str, dict[str, Any]] = {}  # request_id -> reply (bounded)

    def world_done(self) -> bool:
        """The world ended by itself (exit code 0, or never started), or died and was not spawned again in time."""
        proc = self.children.procs.get("world")
        if proc is None or proc.poll() is None:
            self._world_gone_at = None
            return proc is None
        if proc.returncode >= 0:
            return True
        self._world_gone_at = self._world_gone_at or time.monotonic()
        return time.monotonic() - self._world_gone_at > WORLD_GONE_S

    def serve_requests(self) -> None:
        for _, message in self.metrics.drain():
            self.seen[(message["role"], message["id"])] = message
        for _, message in self.fault_requests.drain():
            if all(f["request_id"] != message["request_id"] for f in self.faults[-50:]):  # a client re-sends
                self.faults.append({"time": round(time.time(), 3), "tick": self.tick, "op": message["op"],
                                    "args": message["args"], "request_id": message["request_id"], "via": "fault"})
        for _, message in self.requests.drain():
            cached = self._answered.get(message["request_id"])
            if cached is not None:  # a re-sent request: the same answer, not a second action
                self.bus.put(keys.ctl_reply(self.bus.run_id, message["request_id"]), "reply", **cached)
                continue
            try:
                result = self.handle(message["op"], message["args"])
                reply = {"ok": True, "result": result}
            except (KeyError, TypeError, ValueError, OSError) as exc:  # a bad directive is answered, never raised
                reply = {"ok": False, "error": str(exc)[:1000]}
            if message["op"] != "list":
                self.faults.append({"time": round(time.time(), 3), "tick": self.tick, "op": message["op"],
                                    "args": message["args"], "request_id": message["request_id"], "via": "ctl",
                                    "ok": reply["ok"]})
            reply["request_id"] = message["request_id"]
            self._answered[message["request_id"]] = reply
            while len(self._answered) > 256:
                self._answered.pop(next(iter(self._answered)))
            self.bus.put(keys.ctl_reply(self.bus.run_id, message["request_id"]), "reply", **reply)

    def handle(self, op: str, args: dict[str, Any]) -> dict[str, Any]:
        if op == "list":
            return {"members": self.members(), "tick": self.tick}
        if op == "spawn":
            role = str(args.get("role", "agent"))
            if role not in self.commands:
                raise ValueError(f"role {role!r}: spawn one of {', '.join(self.commands)}")
            node_id = keys.check_id(str(args.get("id") or self._fresh_id()), "agent id") if role == "agent" else role
            if self.children.running(node_id) or node_id in self.membership.ids(role):
                raise ValueError(f"{node_id} is already running; kill it first or pick another id")
            proc = self.children.start(node_id, self.commands[role](node_id))
            return {"id": node_id, "role": role, "pid": proc.pid}
        if op in SIGNALS:
            node_id = str(args["id"])
            pid = self._pid_of(node_id)
            os.kill(pid, SIGNALS[op])
            return {"id": node_id, "pid": pid, "signal": SIGNALS[op].name}
        raise ValueError(f"unknown ctl op {op!r}: use one of {', '.join(CTL_OPS)}")

    def members(self) -> list[dict[str, Any]]:
        """Every node known from tokens, this process table or metrics: id, role, pid, host, alive, started_by."""
        rows: dict[str, dict[str, Any]] = {}
        for member in self.membership.history():
            if member.role != "monitor":  # the ops tools themselves (monitor, ctl, fault sessions)
                rows[member.node_id] = {"id": member.node_id, "role": member.role, "alive": member.alive}
        rows[keys.LAUNCHER_ID] = {"id": keys.LAUNCHER_ID, "role": "launcher", "alive": True, "pid": os.getpid(),
                             "host": self._host, "running": True, "started_by": "self"}
        for (role, node_id), metrics in self.seen.items():
            rows.setdefault(node_id, {"id": node_id, "role": role, "alive": False}).update(
                pid=metrics["pid"], host=metrics["host"], last_metrics=metrics["time"])
        for name, proc in self.children.procs.items():
            row = rows.setdefault(name, {"id": name, "role": "router" if name == "router" else
                                         ("agent" if name not in ("world", "coordinator") else name), "alive": False})
            row.update(pid=proc.pid, host=self._host, running=proc.poll() is None, started_by="launcher")
            if name == "router":
                row["alive"] = proc.poll() is None
        for row in rows.values():
            row.setdefault("started_by", "external")
            row.setdefault("pid", None)
            row.setdefault("host", None)
        return sorted(rows.values(), key=lambda r: (r["role"], agent_index(r["id"]) if r["role"] == "agent" else 0, r["id"]))

    def _pid_of(self, node_id: str) -> int:
        proc = self.children.procs.get(node_id)
        if proc is not None and proc.poll() is None:
            return proc.pid
        for (_, seen_id), metrics in self.seen.items():
            if seen_id == node_id:
                if metrics["host"] != self._host:
                    raise ValueError(f"{node_id} runs on {metrics['host']}, not on this host; signal it there")
                return int(metrics["pid"])
        raise ValueError(f"no process {node_id!r} known to this launcher (see `qrts-swarm ctl list`)")

    def _fresh_id(self) -> str:
        known = set(self.children.procs) | {m.node_id for m in self.membership.history()}
        k = 0
        while f"a{k}" in known:
            k += 1
        return f"a{k}"


def _wait_for_port(port: int, children: Children) -> None:
    deadline = time.monotonic() + ROUTER_READY_S
    while time.monotonic() < deadline:
        if not children.running("router"):
            raise RuntimeError(f"the router exited; see {children.logs / 'router.log'}")
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.02)
    raise RuntimeError(f"the router did not listen on 127.0.0.1:{port} within {ROUTER_READY_S:.0f} s")


def _collect_tables(bus: Bus, cfg: Config) -> dict[str, Any]:
    """Every live agent's Q_i and the coordinator's Q_sw, by query."""
    agents = {m["owner"]: np.array(m["q"]) for _, m in bus.get(keys.q_table_all(bus.run_id), "table", timeout=3.0)}
    q_swarm = None
    if cfg.aggregation == "coordinator":
        replies = bus.get(keys.qsw_table(bus.run_id), "table", timeout=3.0)
        q_swarm = np.array(replies[0][1]["q"]) if replies else None
    return {"agents": agents, "q_swarm": q_swarm}


def _write(cfg: Config, out: Path, run_id: str, endpoint: str, tables: dict[str, Any], wall_s: float,
           interrupted: bool, faults: list[dict[str, Any]] | None = None) -> dict:
    record = load_record(out)
    meta, arrays = record if record is not None else ({"ticks": 0, "robot_ids": [], "members": []}, {})
    ids = sorted(set(meta["robot_ids"]) | set(tables["agents"]), key=agent_index)
    q_local, table_source = [], {}
    for agent in ids:  # queried, else the agent's last checkpoint, else zeros
        if agent in tables["agents"]:
            q_local.append(tables["agents"][agent]); table_source[agent] = "query"
            continue
        try:
            q_local.append(rundir.load_checkpoint(checkpoint_path(out, agent))[0]); table_source[agent] = "checkpoint"
        except rundir.CheckpointError:
            q_local.append(np.zeros((N_STATES, N_ACTIONS))); table_source[agent] = "none"
    q_local = np.array(q_local).reshape(len(ids), N_STATES, N_ACTIONS)
    q_swarm = tables["q_swarm"]
    if q_swarm is None and cfg.aggregation == "coordinator" and (out / "coordinator.npz").exists():
        try:
            q_swarm = rundir.load_checkpoint(out / "coordinator.npz")[0]
        except rundir.CheckpointError:
            q_swarm = None
    global_table = swarm_aggregate(q_local) if len(ids) else np.zeros((N_STATES, N_ACTIONS))
    if q_swarm is None:  # p2p / independent: eq. 3 over every member's final table, as the engine hashes
        q_swarm = global_table
    ticks = int(meta["ticks"])
    columns = [ids.index(a) for a in meta["robot_ids"]]
    rewards, inside, avoiding = _per_agent(arrays, ticks, len(ids), columns)
    result = TrainResult(config=cfg, q_local=q_local, q_swarm=q_swarm, rewards=rewards, inside=inside,
                         avoiding=avoiding, violations=meta.get("violations", {}),
                         certificate=meta.get("certificate", {}), wall_s=meta.get("wall_s", wall_s), ticks=ticks)
    summary = summarize(result, run_id=run_id, engine="bus", members=meta["members"], bus=_bus_stats(out),
                        faults=faults)
    summary.update(interrupted=interrupted, launcher_wall_s=round(wall_s, 3), endpoint=endpoint, agent_ids=ids, table_source=table_source,
                   q_swarm_matches_members=bool(np.array_equal(q_swarm, global_table)),
                   late_ticks=meta.get("late_ticks", 0), deadline_misses=meta.get("deadline_misses", 0))
    write_results(out, result, summary)
    return summary


def _per_agent(arrays: dict[str, np.ndarray], ticks: int, n: int, columns: list[int]):
    """(T, A) rewards / inside / avoiding by agent. A tick an agent was absent counts as the mean of the
    agents present then, so MCR (a mean over axis 1) and SRP are over the agents present."""
    rewards, inside, avoiding = np.zeros((ticks, n)), np.zeros((ticks, n)), np.zeros((ticks, n), dtype=bool)
    if not ticks or not arrays:
        return rewards, inside.astype(bool), avoiding
    present = arrays["present"] & np.isfinite(arrays["rewards"])
    count = np.maximum(present.sum(axis=1), 1)
    mean_reward = np.where(present, arrays["rewards"], 0.0).sum(axis=1) / count
    mean_inside = np.where(present, arrays["inside"], False).sum(axis=1) / count
    rewards[:] = mean_reward[:, None]
    inside[:] = mean_inside[:, None]
    for robot, column in enumerate(columns):
        rewards[present[:, robot], column] = arrays["rewards"][present[:, robot], robot]
        inside[present[:, robot], column] = arrays["inside"][present[:, robot], robot]
        avoiding[:, column] = arrays["avoiding"][:, robot]
    if present.all():
        inside = inside.astype(bool)
    return rewards, inside, avoiding


def _bus_stats(out: Path) -> dict[str, Any]:
    """Messages and bytes by kind (sent, received), rejections by reason, summed over the nodes' stats files."""
    total: dict[str, Any] = {"out": {}, "in": {}, "rejected": {}, "nodes": {}}
    for path in sorted((out / "nodes").glob("*.json")):
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        stats = record.get("stats", {})
        total["nodes"][path.stem] = {d: sum(v["messages"] for v in stats.get(d, {}).values()) for d in ("in", "out")}
        for direction in ("out", "in"):
            for kind, figures in stats.get(direction, {}).items():
                entry = total[direction].setdefault(kind, {"messages": 0, "bytes": 0})
                entry["messages"] += figures["messages"]
                entry["bytes"] += figures["bytes"]
        for reason, count in stats.get("rejected", {}).items():
            total["rejected"][reason] = total["rejected"].get(reason, 0) + count
    return total
