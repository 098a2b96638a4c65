"""Helpers of the fault-injection suite: a live `qrts-swarm run` on 127.0.0.1, driven through the ops API.

Every process a test starts is killed in a `finally` (the launcher by its pid, its children by the
run directory in their command line, which is unique to the test).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, TypeVar

import pytest

from qrts_swarm.bus import Inbox, keys
from qrts_swarm.ops.live.control import OpsError
from qrts_swarm.ops.live.faults import Faults
from qrts_swarm.ops.live.monitor import Monitor
from processes import kill_processes_with  # tests/processes.py

T = TypeVar("T")


def wait_until(condition: Callable[[], T], timeout: float, what: str, every: float = 0.05) -> T:
    """Poll `condition` until it returns something truthy (returned) or fail after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


class Swarm:
    """`qrts-swarm run` in the background plus a Faults session (control + faults) and a Monitor on it."""

    def __init__(self, out: Path, *args: str):
        self.out = out
        self.proc = subprocess.Popen([sys.executable, "-m", "qrts_swarm", "run", "--out", str(out), "--quiet", *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        self.ops: Faults | None = None
        self.monitor: Monitor | None = None
        self.world_ticks = Inbox()
        try:
            wait_until(lambda: (out / "run.json").exists(), 20, "run.json")
            self.ops = wait_until(self._connect, 30, "the launcher on the bus", every=0.2)
            self.monitor = Monitor(self.ops.ref, bus=self.ops.bus)
            self.ops.bus.subscribe(keys.metrics(self.ops.ref.run_id, "world", "world"), "metrics",
                                   lambda _k, m: self.world_ticks(time.monotonic(), m["tick"]))  # (time, tick) pairs
        except BaseException:  # a launcher that never came up: its processes go too
            self.close()
            raise

    def _connect(self) -> Faults | None:
        try:
            return Faults(self.out, timeout=5.0)
        except OpsError:
            return None

    @property
    def membership(self):
        return self.ops.membership

    def tick(self, timeout: float = 30) -> int:
        """The world's latest tick (waits for one metrics message)."""
        items = self.world_ticks.drain()
        if not items:
            item = self.world_ticks.get(timeout)
            assert item is not None, "the world published no metrics"
            items = [item]
        return items[-1][1]

    def wait_tick(self, at_least: int, timeout: float = 60) -> int:
        return wait_until(lambda: (t := self.tick()) >= at_least and t, timeout, f"world tick {at_least}")

    def view(self) -> dict:
        self.monitor.poll()
        return self.monitor.view()

    def member(self, node_id: str) -> dict:
        return next(m for m in self.view()["members"] if m["id"] == node_id)

    def finish(self, timeout: float = 120) -> dict:
        output, _ = self.proc.communicate(timeout=timeout)
        assert self.proc.returncode == 0, output.decode()[-3000:]
        return json.loads((self.out / "summary.json").read_text())

    def log(self, name: str) -> str:
        return (self.out / "logs" / f"{name}.log").read_text(errors="replace")

    def close(self) -> None:
        if self.ops is not None:
            self.ops.close()
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)
        kill_processes_with(str(self.out))


@pytest.fixture
def swarm_factory(tmp_path):
    started: list[Swarm] = []

    def start(*args: str) -> Swarm:
        swarm = Swarm(tmp_path / f"run{len(started)}", *args)
        started.append(swarm)
        return swarm

    try:
        yield start
    finally:
        for swarm in started:
            swarm.close()


def figure(name: str, value: float, unit: str = "s") -> None:
    """A measured figure, printed (pytest -s) and appended to $QRTS_FAULT_FIGURES if set (docs/operations.md)."""
    print(f"FIGURE {name} = {value:.3f} {unit}")
    path = os.environ.get("QRTS_FAULT_FIGURES")
    if path:
        with open(path, "a") as f:
            f.write(json.dumps({"name": name, "value": round(value, 4), "unit": unit}) + "\n")
