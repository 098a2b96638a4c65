"""Where the two rps packages live for the tests: each in its own environment, as both are `rps`.

rps 0.0.0 (PyPI robotarium-python-simulator) is in this test environment (pyproject's `test` extra);
rps 2.1.0 (the Robotarium's simulator today, vendored in third_party/) in its own venv, made by
.ci/run as .venv-rps2 (or named by QRTS_RPS2_PYTHON). Off CI a missing one skips with the command
that makes it; on CI (CI=true) it fails, so CI never passes without running rps 2.1.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
RPS2_SOURCE = REPO / "third_party" / "robotarium_python_simulator-2.1.0"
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
