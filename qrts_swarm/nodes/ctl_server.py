"""The launcher's control server: answers `ctl` directives sent to `ctl/req/launcher` (list, spawn, kill,
stop, cont; docs/operations.md) on `ctl/reply/<request_id>`, and records every fault directive and
process signal for summary.json "faults". Processes start through the Supervisor (nodes/supervisor.py),
which learns of every kill it sends; `stop` with `for_s` sends SIGCONT itself after that long (a stopped
router could not carry the `cont`)."""

from __future__ import annotations

import os
import signal
import socket
import time
from typing import Any

from qrts_swarm.core.streams import agent_index
from qrts_swarm.core.sites import agent_site
from qrts_swarm.bus import Bus, Inbox, Membership, keys
from qrts_swarm.nodes.supervisor import Supervisor, role_of

CTL_OPS = ("list", "spawn", "kill", "stop", "cont")
SIGNALS = {"kill": signal.SIGKILL, "stop": signal.SIGSTOP, "cont": signal.SIGCONT, "term": signal.SIGTERM}


class ControlServer:
    """The launcher's answers to `ctl` directives: spawn, kill, stop, cont one node, list every node.

    list merges the bus's Membership with this process table and the nodes' metrics (pid, host), so an
    agent started by hand in another shell is listed too (started_by "external") and can be signalled
    when it runs on this host.
    """

    def __init__(self, bus: Bus, supervisor: Supervisor, sites: int = 1):
        self.bus, self.supervisor, self.sites = bus, supervisor, sites
        self.children, self.commands = supervisor.children, supervisor.commands
        self.requests, self.fault_requests, self.metrics = Inbox(), Inbox(), Inbox()
        bus.subscribe(keys.ctl(bus.run_id, keys.LAUNCHER_ID), "ctl", self.requests)
        bus.subscribe(keys.ctl(bus.run_id, keys.ALL_TARGETS), "ctl", self.requests)
        bus.subscribe(keys.fault(bus.run_id), "fault", self.fault_requests)
        bus.subscribe(keys.metrics_all(bus.run_id), "metrics", self.metrics)
        self.membership = Membership(bus)
        self.seen: dict[tuple[str, str], dict[str, Any]] = {}  # latest metrics per (role, id)
        self.faults: list[dict[str, Any]] = []
        self.tick = 0
        self._host = socket.gethostname()
        self._answered: dict[str, dict[str, Any]] = {}  # request_id -> reply (bounded)
        self._cont_at: dict[str, float] = {}  # node id -> when to SIGCONT it (`stop` with `for_s`)
        supervisor.live_agents = lambda: self.membership.ids("agent")
        supervisor.node_metrics = lambda node_id: self.seen.get((role_of(node_id), node_id))

    def keep_up(self) -> None:
        """SIGCONT the nodes whose timed stop is over."""
        now = time.monotonic()
        for node_id in [n for n, at in self._cont_at.items() if at <= now]:
            del self._cont_at[node_id]
            self.supervisor.held.discard(node_id)
            try:
                os.kill(self._pid_of(node_id), signal.SIGCONT)
            except (ValueError, ProcessLookupError):
                pass

    def serve_requests(self) -> None:
        self.keep_up()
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
            role, site = str(args.get("role", "agent")), args.get("site")
            if role not in self.commands:
                raise ValueError(f"role {role!r}: spawn one of {', '.join(self.commands)}")
            if site is not None and (type(site) is not int or not 0 <= site < self.sites):
                raise ValueError(f"site {site!r}: this run has {self.sites} site(s), numbered 0 to {self.sites - 1}")
            node_id = self._spawned_id(role, args.get("id"), site)
            if role_of(node_id) != role:
                raise ValueError(f"{node_id!r} names the {role_of(node_id)}, not an agent: pick another id")
            if self.children.running(node_id) or node_id in self.membership.ids(role):
                raise ValueError(f"{node_id} is already running; kill it first or pick another id")
            proc = self.supervisor.start(node_id)
            return {"id": node_id, "role": role, "pid": proc.pid}
        if op in SIGNALS:
            node_id = str(args["id"])
            pid = self._pid_of(node_id)
            if op in ("kill", "term"):  # the supervisor must not take this exit for a crash
                self.supervisor.ordered[pid] = op
            os.kill(pid, SIGNALS[op])
            if op == "stop":  # a swarm that stops ticking meanwhile is held, not stalled
                self.supervisor.held.add(node_id)
            else:
                self.supervisor.held.discard(node_id)
            if op == "stop" and args.get("for_s") is not None:
                self._cont_at[node_id] = time.monotonic() + float(args["for_s"])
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
            row = rows.setdefault(name, {"id": name, "role": role_of(name), "alive": False})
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

    def _spawned_id(self, role: str, given: Any, site: int | None) -> str:
        """The id a spawn starts: an agent's given id (in `site`, if named) or the first free one (of `site`); a
        world's, its site's (the site must be named when the run has several); the coordinator's."""
        if role == "world":
            if site is None and self.sites > 1:
                raise ValueError(f"this run has {self.sites} sites: name the world's with --site (0 to {self.sites - 1})")
            return keys.world_id(site or 0, self.sites)
        if role != "agent":
            return role
        if given:
            agent = keys.check_id(str(given), "agent id")
            if site is not None and agent_site(agent, self.sites) != site:
                raise ValueError(f"{agent} is in site {agent_site(agent, self.sites)} (agents of site s are a<i> with "
                                 f"i mod {self.sites} == s): give no --id, or one of site {site}")
            return agent
        known = set(self.children.procs) | {m.node_id for m in self.membership.history()}
        k = 0
        while f"a{k}" in known or (site is not None and k % self.sites != site):
            k += 1
        return f"a{k}"
