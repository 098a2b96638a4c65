"""What every node process shares: stop on SIGINT/SIGTERM, metrics once a second, the final stats file.

    node = NodeRuntime(bus, out)              # installs the signal handlers
    node.loop_started()                       # the CPU from here on is recorded as cpu_s_loop
    while not node.stop.is_set():
        ...
        node.tick_done(t, reward=...)         # publishes `metrics` about once a second
    node.finish(extra)                        # writes <out>/nodes/<role>-<id>.json, closes the session
"""

from __future__ import annotations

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

from qrts_swarm.bus import Bus, keys
from qrts_swarm.engine import rundir
from qrts_swarm.nodes.fault_directives import apply_fault

log = logging.getLogger("qrts_swarm.nodes")
METRICS_EVERY_S = 1.0
CHECKPOINT_EVERY = 1000  # ticks between an agent's (and the coordinator's) table checkpoints


def setup_logging() -> None:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s: %(message)s")
    sys.setswitchinterval(0.0005)  # hand messages from Zenoh's threads to the loop sooner


PARENT_ENV = "QRTS_SWARM_PARENT_PID"  # set by the launcher: its children stop when it is gone
# Test only: "a1@300" makes node a1 raise once it publishes metrics at tick >= 300, once per run directory
# (a marker in <out>/logs/); "a1@300:always" raises in every process of a1 that gets there.
CRASH_ENV = "QRTS_SWARM_TEST_CRASH"


class InjectedCrash(RuntimeError):
    """The test-only crash of CRASH_ENV."""


def crash_plan(node_id: str, environ: dict[str, str] | None = None) -> tuple[int, bool] | None:
    """(tick, always) for this node from CRASH_ENV ("id@tick[:always]", comma-separated), else None."""
    for item in (environ if environ is not None else os.environ).get(CRASH_ENV, "").split(","):
        target, _, when = item.strip().partition("@")
        if target == node_id and when:
            tick, _, mode = when.partition(":")
            return int(tick), mode == "always"
    return None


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
        self.site: int | None = None  # a run with sites: the node's site, in every metrics message (monitors group by it)
        self._cpu_at_loop: float | None = None
        self._crash = crash_plan(bus.node_id)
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
        if self._crash is not None and tick >= self._crash[0]:
            self._inject_crash(tick)
        now = time.monotonic() if now is None else now
        elapsed = now - self._last_metrics if self._last_metrics else now - self.started
        rate = (tick - self._ticks_at_last) / elapsed if elapsed > 0 else 0.0
        self._last_metrics, self._ticks_at_last = now, tick
        stats = self.bus.stats()
        totals = {f"{name}_{d}": sum(v[field] for v in stats[d].values())
                  for d in ("in", "out") for name, field in (("msgs", "messages"), ("bytes", "bytes"))}
        fields = {k: v for k, v in figures.items() if v is not None and np.isfinite(v)}
        if self.site is not None:
            fields["site"] = self.site
        faults = self.bus.faults()
        try:
            self.bus.put(self._metrics_key, "metrics", time=time.time(), role=self.bus.role, id=self.bus.node_id,
                         pid=self._pid, host=self._host, tick=int(tick), ticks_per_s=round(rate, 1),
                         rejected=sum(stats["rejected"].values()), dropped_in=stats["dropped"]["in"],
                         dropped_out=stats["dropped"]["out"], faults_active=len(faults["in"]) + len(faults["out"]),
                         **totals, **fields)
        except Exception:  # metrics are best effort; the loop must go on
            log.exception("%s/%s: cannot publish metrics", self.bus.role, self.bus.node_id)

    def _inject_crash(self, tick: int) -> None:
        at, always = self._crash
        self._crash = None
        if not always and self.out is not None:
            marker = self.out / "logs" / f"{self.bus.node_id}.crashed-at-{at}"
            if marker.exists():
                return
            marker.parent.mkdir(parents=True, exist_ok=True)
            marker.touch()
        raise InjectedCrash(f"{self.bus.role} {self.bus.node_id}: injected crash at tick {tick} ({CRASH_ENV})")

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


def table_digest(table: np.ndarray) -> int:
    """A short digest of a table (crc32 of its float64 bytes): equal digests, equal tables (monitor agreement)."""
    return zlib.crc32(np.ascontiguousarray(table, dtype=np.float64).tobytes())
