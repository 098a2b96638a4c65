"""The launcher's supervision of every child it started: router, world, coordinator and agents, one policy.

    supervisor = Supervisor(children, commands, out)
    while not supervisor.done() and supervisor.failure is None:
        supervisor.watch(world_tick)          # classify each exit once; restart what crashed

Each exit of a child is classified once:
- finished: exit code 0 (the world at the run's end, a node after SIGTERM);
- ordered: a kill or term sent through `ctl` (ctl_server.py): the operator's will. An agent has left; a world
  or coordinator waits for `ctl spawn` (at most GONE_S, then the run fails); the router is started again;
- left: an agent stopped by SIGKILL/SIGTERM/SIGINT/SIGHUP from outside (a robot losing power is churn);
- crashed: anything else, an error exit (a traceback) or a signal nobody ordered for the world, coordinator or
  router. A crash is logged with the last line of the traceback, recorded (`crashes` in summary.json) and
  restarted with the node's own command (the world resumes from its snapshot, the coordinator and an agent
  from their checkpoints) up to MAX_CRASHES times per node; one more and the run fails. It also fails when
  no agent is left for NO_AGENT_GRACE_S, or when the world's tick has not moved for STALL_FAIL_S while no
  node is held by `ctl stop` (a warning every STALL_WARN_S before). A failure is one line naming the node,
  the cause and its log.
"""

from __future__ import annotations

import logging
import signal
import time
from pathlib import Path
from typing import Any, Callable

from qrts_swarm.nodes.children import Children

log = logging.getLogger("qrts_swarm.nodes.launcher")
MAX_CRASHES = 3  # restarts per node; the next crash of that node ends the run
GONE_S = 120.0  # a world or coordinator killed through ctl and not spawned again within this long ends the run
NO_AGENT_GRACE_S = 10.0  # time to `ctl spawn` an agent after the last one is gone
STALL_WARN_S = 30.0  # no new world tick for this long: a warning (then again every STALL_WARN_S)
STALL_FAIL_S = 300.0  # ... and for this long, with no node held by `ctl stop`: the run fails
LEFT_BY_SIGNAL = {signal.SIGKILL, signal.SIGTERM, signal.SIGINT, signal.SIGHUP}
CAUSE_CHARS = 300


def role_of(name: str) -> str:
    """A child's role from its name: router, world (a site's: world-<s>), coordinator, else an agent id."""
    if name == "world" or name.startswith("world-"):
        return "world"
    return name if name in ("router", "coordinator") else "agent"


def crash_cause(log_file: Path, returncode: int) -> str:
    """The last line of the last traceback in a node's log (else its last line), after the signal if any."""
    try:
        with open(log_file, "rb") as f:
            f.seek(0, 2)
            f.seek(max(0, f.tell() - 64 * 1024))
            lines = [line.rstrip() for line in f.read().decode(errors="replace").splitlines()]
    except OSError:
        lines = []
    lines = [line for line in lines if line.strip()]
    starts = [i for i, line in enumerate(lines) if line.startswith("Traceback (most recent call last)")]
    after = lines[starts[-1] + 1:] if starts else []
    raised = next((line for line in after if not line[:1].isspace()), None)
    text = raised or (lines[-1] if lines else "no output")
    if returncode < 0:
        try:
            name = signal.Signals(-returncode).name
        except ValueError:
            name = f"signal {-returncode}"
        text = f"killed by {name}" + ("" if raised is None else f" after: {text}")
    return text[:CAUSE_CHARS]


class Supervisor:
    """Watches the launcher's children; restarts crashed ones a bounded number of times; else `failure`."""

    def __init__(self, children: Children, commands: dict[str, Callable[[str], list[str]]],
                 live_agents: Callable[[], list[str]] = lambda: []):
        self.children, self.commands, self.live_agents = children, commands, live_agents
        self.crashes: list[dict[str, Any]] = []
        self.restarts: list[dict[str, Any]] = []
        self.failure: str | None = None
        self.ordered: dict[int, str] = {}  # pid -> the ctl op that signalled it (kill, term)
        self.held: set[str] = set()  # nodes stopped through ctl (SIGSTOP) and not continued yet
        self.node_metrics: Callable[[str], dict | None] = lambda _name: None  # a node's last metrics, if seen
        self.tick = 0
        self._classified: set[int] = set()
        self._gone: dict[str, tuple[float, int]] = {}  # world/coordinator killed through ctl: (since, tick)
        self._no_agent_since: tuple[float, int] | None = None  # (since, tick): no agent running nor on the bus
        self._ticked_at, self._warned_at = time.monotonic(), 0.0  # when the world's tick last moved; last warning

    def start(self, name: str) -> Any:
        """Start (or start again) child `name` with its role's command."""
        self._gone.pop(name, None)
        return self.children.start(name, self.commands[role_of(name)](name))

    def check_started(self) -> None:
        """Before the first tick every child must be alive: a start-up error is not restarted but reported."""
        for name, proc in self.children.procs.items():
            if proc.poll() is not None:
                raise RuntimeError(f"{name} exited with code {proc.returncode} before the run began: "
                                   f"{crash_cause(self._log(name), proc.returncode)}; see {self._log(name)}")

    def done(self) -> bool:
        """Every world ended the run itself (exit code 0), or none was started."""
        return all(proc.poll() == 0 for name, proc in self.children.procs.items() if role_of(name) == "world")

    def watch(self, tick: int) -> None:
        """Classify every new exit (restart a crash, or fail), and check that a world and an agent remain and
        that the swarm ticks."""
        now = time.monotonic()
        if tick != self.tick:
            self._ticked_at = now
        self.tick = tick
        for name, proc in list(self.children.procs.items()):
            if proc.poll() is not None and proc.pid not in self._classified:
                self._classified.add(proc.pid)
                self._exited(name, proc.pid, proc.returncode)
        self._check_stall(now)
        for name, (since, tick_gone) in self._gone.items():
            if now - since > GONE_S:
                self._fail(f"{name} was killed through ctl at tick {tick_gone} and not spawned again within "
                           f"{GONE_S:.0f} s (`qrts-swarm ctl spawn --role {name}`); see {self._log(name)}")
        if any(self.children.running(n) for n in self.children.procs if role_of(n) == "agent") or self.live_agents():
            self._no_agent_since = None
        elif self._no_agent_since is None:
            self._no_agent_since = (now, self.tick)
        elif now - self._no_agent_since[0] > NO_AGENT_GRACE_S:
            last = next((c for c in reversed(self.crashes) if c["role"] == "agent"), None)
            why = f"; the last crash: {last['id']} at tick {last['tick']}: {last['cause']}; see {last['log']}" if last else ""
            self._fail(f"no agent is left since tick {self._no_agent_since[1]} (for {NO_AGENT_GRACE_S:.0f} s){why}")

    def _check_stall(self, now: float) -> None:
        stalled = now - self._ticked_at
        if stalled < STALL_WARN_S or self.held:
            return
        running = sorted(n for n in self.children.procs if self.children.running(n))
        if stalled > STALL_FAIL_S:
            self._fail(f"the swarm has not ticked for {stalled:.0f} s (since tick {self.tick}; running: "
                       f"{', '.join(running)}); see {self._world_logs()}")
        elif now - self._warned_at >= STALL_WARN_S:
            self._warned_at = now
            log.warning("no new tick for %.0f s (tick %d); running: %s", stalled, self.tick, ", ".join(running))

    def _exited(self, name: str, pid: int, code: int) -> None:
        role, ordered = role_of(name), self.ordered.pop(pid, None)
        if code == 0 or (role == "agent" and (ordered is not None or -code in LEFT_BY_SIGNAL)):
            return  # finished, or an agent that left the swarm: churn, not a crash
        if ordered is not None and role != "router":
            self._gone[name] = (time.monotonic(), self.tick)  # chaos or an operator spawns it again
            return
        if ordered is not None:  # the router carries every session: start it again on the same endpoint
            self._restart(name, role, f"killed through ctl ({ordered})", crash=None)
            return
        own = self.node_metrics(name)  # its own last tick if this process published one, else the world's
        tick = int(own["tick"]) if own is not None and own.get("pid") == pid else self.tick
        crash = {"time": round(time.time(), 3), "role": role, "id": name, "tick": tick,
                 "exit_code": code, "cause": crash_cause(self._log(name), code), "log": str(self._log(name))}
        self.crashes.append(crash)
        count = sum(1 for c in self.crashes if c["id"] == name)
        log.warning("%s crashed at tick %s (exit code %s): %s; see %s", name, crash["tick"], code, crash["cause"],
                    crash["log"])
        if count > MAX_CRASHES:
            crash["restarted"] = False
            self._fail(f"{name} ({role}) crashed {count} times, the last at tick {crash['tick']}: {crash['cause']}; "
                       f"see {crash['log']}")
            return
        self._restart(name, role, crash["cause"], crash)

    def _restart(self, name: str, role: str, cause: str, crash: dict[str, Any] | None) -> None:
        try:
            proc = self.start(name)
        except OSError as exc:
            self._fail(f"{name} ({role}) could not be started again: {exc}; see {self._log(name)}")
            return
        if crash is not None:
            crash["restarted"] = True
        tick = self.tick if crash is None else max(self.tick, crash["tick"])
        self.restarts.append({"time": round(time.time(), 3), "tick": tick, "role": role, "id": name,
                              "pid": proc.pid, "cause": cause})
        log.warning("%s started again (pid %d) after: %s", name, proc.pid, cause)

    def _fail(self, message: str) -> None:
        if self.failure is None:
            self.failure = message
            log.error("giving up: %s", message)

    def _log(self, name: str) -> Path:
        return self.children.logs / f"{name}.log"

    def _world_logs(self) -> str:
        """The world's log, or with sites every site's world's (world-<s>.log)."""
        worlds = sorted(n for n in self.children.procs if role_of(n) == "world")
        return str(self._log(worlds[0] if worlds else "world")) if len(worlds) <= 1 else \
            str(self.children.logs / "world-*.log")

    def report(self) -> dict[str, Any]:
        """summary.json's supervision fields."""
        return {"crashes": self.crashes, "restarts": self.restarts, "failure": self.failure,
                **({"status": "failed"} if self.failure is not None else {})}
