"""Where the two rps packages live for the tests: each in its own environment, as both are `rps`.

rps 0.0.0 (PyPI robotarium-python-simulator) is in this test environment (pyproject's `test` extra);
rps 2.1.0 (the Robotarium's simulator today, vendored in third_party/) in its own venv, made by
.ci/run as .venv-rps2 (or named by QRTS_RPS2_PYTHON). Off CI a missing one skips with the command
that makes it; on CI (CI=true) it fails, so CI never passes without running rps 2.1.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
RPS2_SOURCE = REPO / "third_party" / "robotarium_python_simulator-2.1.0"
EXAMPLES = RPS2_SOURCE / "rps" / "examples"
REFERENCE = REPO / "qrts_swarm" / "ops" / "bench" / "rps_reference.py"  # an rps script under rps 2.1, recorded
MAKE_RPS2 = ("python3 -m venv .venv-rps2 && cp -r third_party/robotarium_python_simulator-2.1.0 /tmp/rps2 && "
             ".venv-rps2/bin/pip install /tmp/rps2")


def rps2_python() -> str:
    """The interpreter of the rps 2.1 environment; skips (fails on CI) if there is none."""
    python = os.environ.get("QRTS_RPS2_PYTHON") or str(REPO / ".venv-rps2" / "bin" / "python")
    probe = subprocess.run([python, "-c", "import rps.robotarium_abc, cvxopt"], capture_output=True, text=True) \
        if Path(python).exists() else None
    if probe is None or probe.returncode != 0:
        reason = f"no rps 2.1 environment at {python} (make it: {MAKE_RPS2}, or set QRTS_RPS2_PYTHON)"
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
