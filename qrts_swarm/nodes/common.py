"""What every node process shares: stop on SIGINT/SIGTERM, metrics once a second, the final stats file,
the swarm table over members' rows, and how a node learns the run's Config.

    node = NodeRuntime(bus, out)              # installs the signal handlers
    node.loop_started()                       # the CPU from here on is recorded as cpu_s_loop
    while not node.stop.is_set():
        ...
        node.tick_done(t, reward=...)         # publishes `metrics` about once a second
    node.finish(extra)                        # writes <out>/nodes/<role>-<id>.json, closes the session
"""

from __future__ import annotations

import json
import logging
import os
import resource
import signal
import socket
import sys
import threading
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from qrts_swarm.bus import Bus, Membership, keys
from qrts_swarm.bus.codec import q_bound
from qrts_swarm.core.config import Config
from qrts_swarm.core.qrts import swarm_aggregate
from qrts_swarm.core.reward import reward_bound
from qrts_swarm.core.state import N_ACTIONS, N_STATES
from qrts_swarm.engine import rundir

log = logging.getLogger("qrts_swarm.nodes")
METRICS_EVERY_S = 1.0
POLL_S = 0.02  # how long a barrier wait blocks before it re-checks liveliness and the deadline
DEFAULT_DEADLINE_S = 2.0  # lockstep: a silent live member is skipped after this long
CONFIG_REQUEST = "config"  # request id of the world's `reply` on keys.config(run)


def setup_logging() -> None:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s: %(message)s")
    sys.setswitchinterval(0.0005)  # hand Zenoh-thread messages to the loop sooner (4 agents: 181 vs 174 ticks/s, noise-level)


def run_q_bound(cfg: Config) -> float:
    return q_bound(reward_bound(cfg.reward), cfg.learning.gamma)


def agent_index(agent_id: str) -> int:
    """The agent's random-stream index: "a5" -> 5 (as in the in-process engine); other ids hash above 10**6."""
    if agent_id[:1] == "a" and agent_id[1:].isdigit():
        return int(agent_id[1:])
    return 1_000_000 + zlib.crc32(agent_id.encode()) % 1_000_000


def config_as_data(cfg: Config) -> dict[str, Any]:
    """Config.to_dict() as plain JSON data (tuples -> lists), fit for a `reply` result map."""
    return json.loads(json.dumps(cfg.to_dict()))


def fetch_config(bus: Bus, timeout: float = 3.0) -> Config | None:
    """The run's Config from the world's config queryable, or None if nobody answers."""
    for _, message in bus.get(keys.config(bus.run_id), "reply", timeout=timeout):
        if message.get("ok") and isinstance(message.get("result"), dict):
            return Config.from_dict(message["result"]).validate()
    return None


PARENT_ENV = "QRTS_SWARM_PARENT_PID"  # set by the launcher: its children stop when it is gone


def watch_parent(stop: threading.Event) -> None:
    """If started by the launcher, set `stop` once the launcher's process is gone (no orphans after a kill -9)."""
    parent = os.environ.get(PARENT_ENV)
    if not parent or not parent.isdigit():
        return

    def watch() -> None:
        while not stop.wait(0.5):
            if os.getppid() != int(parent):
                log.warning("launcher %s is gone; stopping", parent)
                stop.set()

    threading.Thread(target=watch, name="qrts-parent-watch", daemon=True).start()


class NodeRuntime:
    """The loop's stop flag (set by SIGINT/SIGTERM), periodic metrics and the stats file at exit."""

    def __init__(self, bus: Bus, out: Path | None):
        self.bus, self.out = bus, out
        self.stop = threading.Event()
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, lambda *_: self.stop.set())
        watch_parent(self.stop)
        self.started = time.monotonic()
        self._last_metrics = 0.0
        self._last_tick, self._ticks_at_last = 0, 0
        self._metrics_key = keys.metrics(bus.run_id, bus.role, bus.node_id)
        self._host, self._pid = socket.gethostname(), os.getpid()
        self.faults_applied = 0
        self._cpu_at_loop: float | None = None
        bus.subscribe(keys.fault(bus.run_id), "fault", self._on_fault)  # before the token: directives reach us

    def loop_started(self) -> None:
        """Mark the start of the main loop: finish() then also records the CPU spent since (cpu_s_loop),
        the steady-state cost without imports and set-up."""
        self._cpu_at_loop = _cpu_s()

    def tick_done(self, tick: int, **figures: float) -> None:
        """Publish `metrics` if a second has passed since the last ones."""
        if self.metrics_due():
            self.publish_metrics(tick, **figures)

    def metrics_due(self) -> bool:
        """A second has passed since the last metrics (a loop with costly figures computes them only then)."""
        return time.monotonic() - self._last_metrics >= METRICS_EVERY_S

    def publish_metrics(self, tick: int, now: float | None = None, **figures: float) -> None:
        now = time.monotonic() if now is None else now
        elapsed = now - self._last_metrics if self._last_metrics else now - self.started
        rate = (tick - self._ticks_at_last) / elapsed if elapsed > 0 else 0.0
        self._last_metrics, self._ticks_at_last = now, tick
        stats = self.bus.stats()
        totals = {f"{name}_{d}": sum(v[field] for v in stats[d].values())
                  for d in ("in", "out") for name, field in (("msgs", "messages"), ("bytes", "bytes"))}
        fields = {k: v for k, v in figures.items() if v is not None and np.isfinite(v)}
        faults = self.bus.faults()
        try:
            self.bus.put(self._metrics_key, "metrics", time=time.time(), role=self.bus.role, id=self.bus.node_id,
                         pid=self._pid, host=self._host, tick=int(tick), ticks_per_s=round(rate, 1),
                         rejected=sum(stats["rejected"].values()), dropped_in=stats["dropped"]["in"],
                         dropped_out=stats["dropped"]["out"], faults_active=len(faults["in"]) + len(faults["out"]),
                         **totals, **fields)
        except Exception:  # metrics are best effort; the loop must go on
            log.exception("%s/%s: cannot publish metrics", self.bus.role, self.bus.node_id)

    def _on_fault(self, _key: str, message: dict[str, Any]) -> None:
        """Apply a fault directive to this node's bus (Zenoh's thread) and reply; a bad one is answered, not raised."""
        try:
            applied = apply_fault(self.bus, message["op"], message["args"])
            self.faults_applied += 1
            reply = {"ok": True, "result": {"node": self.bus.node_id, "role": self.bus.role, "applied": applied,
                                            "faults": self.bus.faults()}}
        except (KeyError, TypeError, ValueError) as exc:
            log.warning("%s/%s: bad fault directive %s: %s", self.bus.role, self.bus.node_id, message["op"], exc)
            reply = {"ok": False, "error": f"{self.bus.node_id}: {exc}"[:1000]}
        self.bus.put(keys.fault_reply(self.bus.run_id, message["request_id"]), "reply",
                     request_id=message["request_id"], **reply)

    def finish(self, extra: dict[str, Any] | None = None) -> None:
        """Write <out>/nodes/<role>-<id>.json (bus stats + `extra`) and close the session."""
        try:
            if self.out is not None:
                cpu = _cpu_s()
                record = {"stats": self.bus.stats(), "pid": self._pid, "cpu_s": round(cpu, 3),
                          "cpu_s_loop": None if self._cpu_at_loop is None else round(cpu - self._cpu_at_loop, 3),
                          "wall_s": round(time.monotonic() - self.started, 3), **(extra or {})}
                rundir.write_json(self.out / "nodes" / f"{self.bus.role}-{self.bus.node_id}.json", record)
        finally:
            self.bus.close()


def _cpu_s() -> float:
    """User + system CPU seconds of this process, every thread's (Zenoh's included)."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


FAULT_OPS = ("link", "partition", "heal")


def apply_fault(bus: Bus, op: str, args: dict[str, Any]) -> int:
    """One fault directive on this node's bus; returns the fault entries it set (0: not for this node).

    link {src, dst, rate, delay_s, channel?}: messages from src to dst ("*" = any node) are dropped with
    probability rate and delayed delay_s; applied by the receiver dst (an "in" fault on src, or on
    `channel` when src is "*"), or by src itself on everything it sends when dst is "*".
    partition {groups: [[ids]...]}: a member of one group drops every message from the members of
    the others; nodes in no group (world, coordinator unless listed) stay linked to all.
    heal {}: clear every fault of this node.
    """
    me = bus.node_id
    if op == "heal":
        bus.clear_faults()
        return 1
    if op == "link":
        src, dst = str(args.get("src", "*")), str(args.get("dst", "*"))
        rate, delay = float(args.get("rate", 0.0)), float(args.get("delay_s", 0.0))
        if src == me and dst == "*":
            bus.set_fault("out", rate, delay)
            return 1
        if dst in (me, "*") and src != me:
            bus.set_fault("in", rate, delay, peer=src if src != "*" else str(args.get("channel") or "*"))
            return 1
        return 0
    if op == "partition":
        groups = [[str(member) for member in group] for group in args["groups"]]
        mine = [group for group in groups if me in group]
        if not mine:
            return 0
        others = {member for group in groups if group is not mine[0] for member in group} - set(mine[0])
        for member in sorted(others):
            bus.set_fault("in", 1.0, peer=member)
        return len(others)
    raise ValueError(f"unknown fault op {op!r}: use one of {', '.join(FAULT_OPS)}")


def from_member(bus: Bus, membership: Membership, agent: str, *known) -> bool:
    """Rows count only from an agent in one of `known` (a tick's list, the swarm's members) or whose token
    is alive: a forged id would add a member to eq. 3. Otherwise the message is refused and counted."""
    if any(agent in ids for ids in known) or agent in membership.ids("agent"):
        return True
    bus.reject("unknown_sender", f"q_rows from {agent!r}, neither a member nor alive")
    return False


class WorldStarts:
    """A Membership callback counting world (re)starts: a restarted world replays ticks from its snapshot,
    so a node resets its tick order (and its bus's tick window) when `count` moves."""

    def __init__(self, bus: Bus):
        self.bus, self.count = bus, 0

    def __call__(self, event: str, member) -> None:
        if event == "joined" and member.role == "world":
            self.bus.tick_guard.current = None  # the window restarts from the world's first tick
            self.count += 1


def table_digest(table: np.ndarray) -> int:
    """A short digest of a table (crc32 of its float64 bytes): equal digests, equal tables (monitor agreement)."""
    return zlib.crc32(np.ascontiguousarray(table, dtype=np.float64).tobytes())


class MemberTables:
    """Every member's latest Q table and the swarm table over them, eq. 3 recomputed on the rows that change.

    The same rule as engine.train.SwarmTable (view[rows] = swarm_aggregate(q_local[:, rows])), over
    the rows members sent instead of tables in memory. A member joins with a zero table unless one is
    given: a zero table never changes eq. 3's result, so joining alone does not move Q_sw.
    """

    def __init__(self, capacity: int = 8):
        self.ids: list[str] = []
        self.index: dict[str, int] = {}
        self.tables = np.zeros((capacity, N_STATES, N_ACTIONS))
        self.view = np.zeros((N_STATES, N_ACTIONS))
        self._dirty = np.zeros(N_STATES, dtype=bool)
        self.lock = threading.Lock()  # queries read view/tables from Zenoh's thread

    def add(self, member: str, table: np.ndarray | None = None) -> int:
        if member in self.index:
            return self.index[member]
        n = len(self.ids)
        if n == self.tables.shape[0]:
            self.tables = np.concatenate([self.tables, np.zeros_like(self.tables)])
        self.ids.append(member)
        self.index[member] = n
        if table is not None:
            self.tables[n] = table
            self.view[:] = swarm_aggregate(self.tables[:n + 1])  # a whole table joined: every row may move
        return n

    def set_rows(self, member: str, states: np.ndarray, values: np.ndarray) -> None:
        if states.size:
            self.tables[self.add(member), states] = values
            self._dirty[states] = True

    def set_table(self, member: str, table: np.ndarray) -> None:
        """Replace a member's whole table (a re-sync or a rebuild); every row is recomputed at the next refresh."""
        self.tables[self.add(member)] = table
        self._dirty[:] = True

    def refresh(self) -> np.ndarray:
        """Recompute the rows set since the last refresh; return them (sorted)."""
        rows = np.flatnonzero(self._dirty)
        if rows.size:
            self._dirty[rows] = False
            self.view[rows] = swarm_aggregate(self.tables[:len(self.ids), rows])
        return rows

    def table_of(self, member: str) -> np.ndarray | None:
        i = self.index.get(member)
        return None if i is None else self.tables[i]

    def members(self) -> np.ndarray:
        return self.tables[:len(self.ids)]
