"""Where the two rps packages live for the tests: each in its own environment, as both are `rps`.

rps 0.0.0 (PyPI robotarium-python-simulator) is in this test environment (pyproject's `test` extra);
rps 2.1.0 (the Robotarium's simulator today, vendored in third_party/) in its own venv, .venv-rps2 (or the
interpreter named by QRTS_RPS2_PYTHON). The suite makes .venv-rps2 on first use, as CI does (from a copy of
the vendored source: pip writes build files beside it), so README's test command runs every test; if it
cannot be made, the tests that need it skip with the reason (on CI, CI=true, they fail).
"""

from __future__ import annotations

import fcntl
import functools
import json
import os
import shutil
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
RPS2_SOURCE = REPO / "third_party" / "robotarium_python_simulator-2.1.0"
EXAMPLES = RPS2_SOURCE / "rps" / "examples"
REFERENCE = REPO / "qrts_swarm" / "ops" / "bench" / "rps_reference.py"  # an rps script under rps 2.1, recorded
MAKE_RPS2 = ("python3 -m venv .venv-rps2 && cp -r third_party/robotarium_python_simulator-2.1.0 /tmp/rps2 && "
             ".venv-rps2/bin/pip install /tmp/rps2")


def _usable(python: str) -> bool:
    return Path(python).exists() and subprocess.run([python, "-c", "import rps.robotarium_abc, cvxopt"],
                                                    capture_output=True).returncode == 0


@functools.lru_cache(maxsize=1)
def _make_rps2() -> str | None:
    """Make .venv-rps2 (once, under a lock: tests may run in several processes); None, or why it failed."""
    venv = REPO / ".venv-rps2"
    with open(REPO / ".venv-rps2.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if _usable(str(venv / "bin" / "python")):
            return None
        print(f"\nmaking {venv} (rps 2.1 from {RPS2_SOURCE.relative_to(REPO)}), once", file=sys.stderr)
        with tempfile.TemporaryDirectory() as copy:
            source = shutil.copytree(RPS2_SOURCE, Path(copy) / RPS2_SOURCE.name)
            for step in ([sys.executable, "-m", "venv", "--clear", str(venv)],
                         [str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet", str(source)]):
                done = subprocess.run(step, capture_output=True, text=True, timeout=900)
                if done.returncode != 0:
                    return f"`{' '.join(step)}` failed: {(done.stderr or done.stdout).strip().splitlines()[-1:]}"
    return None


def rps2_python() -> str:
    """The interpreter of the rps 2.1 environment, made on first use; skips (fails on CI) if it cannot be had."""
    named = os.environ.get("QRTS_RPS2_PYTHON")
    python = named or str(REPO / ".venv-rps2" / "bin" / "python")
    why = None if _usable(python) else (f"QRTS_RPS2_PYTHON={named} has no rps 2.1" if named else _make_rps2())
    if why is not None or not _usable(python):
        reason = f"no rps 2.1 environment at {python}: {why or 'made, but rps 2.1 does not import'} (make it: {MAKE_RPS2})"
        if os.environ.get("CI", "").lower() in ("true", "1", "yes"):
            pytest.fail(reason)
        pytest.skip(reason)
    return python


def under_rps2(code: str, data) -> object:
    """Run code under rps 2.1 with `data` (JSON) bound; it prints one JSON value, returned here."""
    done = subprocess.run([rps2_python(), "-c", "import json, sys, numpy as np\ndata = json.loads(sys.stdin.read())\n"
                           + textwrap.dedent(code)], input=json.dumps(data), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def run_dropin(script: Path, cwd: Path, certificates: str = "osqp", args: tuple = (), seed: int = 1):
    """`qrts-swarm rps --no-figure --fast` of script: (its completed process, its --record end state)."""
    record = cwd / f"dropin-{certificates}.json"
    done = subprocess.run([sys.executable, "-m", "qrts_swarm", "rps", "--no-figure", "--fast", "--certificates",
                           certificates, "--seed", str(seed), "--record", str(record), str(script), *args],
                          capture_output=True, text=True, timeout=600, cwd=cwd)
    assert done.returncode == 0, done.stderr[-2000:]
    return done, json.loads(record.read_text())


def run_rps2(script: Path, cwd: Path, args: tuple = (), seed: int = 1):
    """The same script under the real rps 2.1, headless and unthrottled: (completed process, end state)."""
    record = cwd / "rps2.json"
    done = subprocess.run([rps2_python(), str(REFERENCE), "--seed", str(seed), "--record", str(record), str(script),
                           *args], capture_output=True, text=True, timeout=600, cwd=cwd,
                          env={"MPLBACKEND": "Agg", "PATH": "/usr/bin:/bin"})
    assert done.returncode == 0, done.stderr[-2000:]
    return done, json.loads(record.read_text())
