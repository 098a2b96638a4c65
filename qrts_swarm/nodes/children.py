"""The launcher's child processes: one process group, logs in <out>/logs/, killed on every exit path."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from qrts_swarm.bus.session import wait_for_listener
from qrts_swarm.nodes.runtime import PARENT_ENV

log = logging.getLogger("qrts_swarm.nodes.launcher")
GRACE_S = 2.0  # SIGTERM -> SIGKILL
ROUTER_READY_S = 30.0


class Children:
    """The launched processes, one process group, killed on every exit path."""

    def __init__(self, out: Path):
        self.procs: dict[str, subprocess.Popen] = {}
        self.pgid: int | None = None
        self.logs = out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)

    def start(self, name: str, args: list[str]) -> subprocess.Popen:
        log_file = open(self.logs / f"{name}.log", "ab")  # a restart appends: the crash before it stays readable
        proc = subprocess.Popen([sys.executable, "-m", "qrts_swarm", *args], stdin=subprocess.DEVNULL,
                                stdout=log_file, stderr=subprocess.STDOUT, env={**os.environ, PARENT_ENV: str(os.getpid())},
                                process_group=0 if self.pgid is None else self.pgid)
        log_file.close()
        if self.pgid is None:
            self.pgid = proc.pid
        self.procs[name] = proc
        return proc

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


def wait_for_port(port: int, children: Children) -> None:
    try:
        wait_for_listener(port, lambda: children.running("router"), ROUTER_READY_S)
    except RuntimeError as exc:
        raise RuntimeError(f"{exc}; see {children.logs / 'router.log'}") from None
