"""Finding the qrts_swarm processes a test started, from /proc (shared by the distributed and fault tests)."""

from __future__ import annotations

import os
import signal
from pathlib import Path


def processes_with(marker: str) -> dict[int, str]:
    """pid -> command line of every qrts_swarm process (but this one) whose command line contains `marker`."""
    found = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == os.getpid():
            continue
        try:
            cmdline = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if marker in cmdline and "qrts_swarm" in cmdline:
            found[int(entry)] = cmdline
    return found


def kill_processes_with(*markers: str) -> None:
    """SIGKILL every qrts_swarm process whose command line contains one of `markers` (a test's leftovers)."""
    for marker in markers:
        for pid in processes_with(marker):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
