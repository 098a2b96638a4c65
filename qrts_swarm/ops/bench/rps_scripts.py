"""The acceptance of the drop-in: every example script of rps 2.1 (third_party/), run unchanged under rps
2.1 and through `qrts-swarm rps`, with the same seed, headless and unthrottled on both sides, side by
side: wall time of the whole process (ratio = rps's / ours), the end state and the error counts.

    qrts-swarm bench --only rps_scripts          # benchmarks.py registers it; needs .venv-rps2

rps 2.1 runs in its own environment (QRTS_RPS2_PYTHON, else .venv-rps2/bin/python, as .ci/run makes
it) through rps_reference.py. The rule (docs/robotarium.md, fixed before the numbers): a script is
accepted when both runs end normally, every robot ends within MATCH_DISTANCE of its rps 2.1 position
(the examples' own position_error) and the error counts are equal. Where the end state differs, a third
run on the drop-in with rps 2.1's own cvxopt certificates (rps_retrace.py) says whether the solver is
all that differs: it must retrace rps 2.1 (RETRACE_DISTANCE, same iterations and error counts).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[3]
EXAMPLES = REPO / "third_party" / "robotarium_python_simulator-2.1.0" / "rps" / "examples"
REFERENCE = Path(__file__).with_name("rps_reference.py")
MATCH_DISTANCE = 0.05  # m
RETRACE_DISTANCE = 1e-6  # m: rounding, not the solver (tests/test_robotarium.py asserts the same)
SEED = 1
TIMEOUT_S = 1800


def rps2_python() -> Path | None:
    python = Path(os.environ.get("QRTS_RPS2_PYTHON") or REPO / ".venv-rps2" / "bin" / "python")
    return python if python.exists() else None


def example_scripts() -> list[Path]:
    """The examples that make a Robotarium (uni_ekf.py is a module one of them imports)."""
    return sorted(p for p in EXAMPLES.rglob("*.py") if "robotarium.Robotarium(" in p.read_text())


def _timed(command: list[str], cwd: Path, record: Path) -> tuple[float, dict, str]:
    start = time.perf_counter()
    done = subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=TIMEOUT_S,
                          env={**os.environ, "MPLBACKEND": "Agg"})
    seconds = time.perf_counter() - start
    state = json.loads(record.read_text()) if record.exists() else {"poses": None, "iterations": 0, "errors": {}}
    verdict = "ok" if done.returncode == 0 else f"exit {done.returncode}: {done.stderr.strip().splitlines()[-1:]}"
    return seconds, state, verdict


def _distance(a: dict, b: dict) -> float | None:
    """The largest distance between a robot's end positions in two records (None if one has no Robotarium)."""
    if a["poses"] is None or b["poses"] is None:
        return None
    a, b = np.array(a["poses"]), np.array(b["poses"])
    return float(np.max(np.hypot(a[0] - b[0], a[1] - b[1])))


def compare_script(script: Path, rps2: Path, seed: int = SEED) -> dict:
    """One example under both (and, if the end states differ, retraced with rps 2.1's certificates); its case."""
    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        ours_t, ours, ours_run = _timed([sys.executable, "-m", "qrts_swarm", "rps", "--no-figure", "--fast", "--seed",
                                         str(seed), "--record", str(work / "ours.json"), str(script)], work,
                                        work / "ours.json")
        theirs_t, theirs, theirs_run = _timed([str(rps2), str(REFERENCE), "--seed", str(seed), "--record",
                                               str(work / "theirs.json"), str(script)], work, work / "theirs.json")
        distance = _distance(ours, theirs)
        retrace = None
        if distance is None or distance > MATCH_DISTANCE:
            _, retraced, retrace_run = _timed([sys.executable, "-m", "qrts_swarm.ops.bench.rps_retrace", "--seed",
                                               str(seed), "--record", str(work / "retrace.json"), str(script)], work,
                                              work / "retrace.json")
            retrace_distance = _distance(retraced, theirs)
            retrace = {"run": retrace_run, "iterations": retraced["iterations"],
                       "drive_iterations": retraced.get("drive_iterations"), "errors": retraced["errors"],
                       "max_position_difference_m": retrace_distance,
                       "solver_only": retrace_run == "ok" and retrace_distance is not None
                       and retrace_distance <= RETRACE_DISTANCE and retraced["iterations"] == theirs["iterations"]
                       and retraced["errors"] == theirs["errors"]}
    case = {"script": str(script.relative_to(EXAMPLES)), "seed": seed, "ours_s": ours_t, "rps_s": theirs_t,
            "ratio": theirs_t / ours_t, "ours_run": ours_run, "rps_run": theirs_run,
            # the scripts loop until done, so the two sides may run other step counts: the time per step too
            "ratio_per_iteration": theirs_t * ours["iterations"] / (ours_t * theirs["iterations"])
            if ours["iterations"] and theirs["iterations"] else None,
            "iterations": {"ours": ours["iterations"], "rps": theirs["iterations"]},
            "drive_iterations": {"ours": ours.get("drive_iterations"), "rps": theirs.get("drive_iterations")},
            "errors": {"ours": ours["errors"], "rps": theirs["errors"]},
            "max_position_difference_m": distance,
            "end_state_match": distance is not None and distance <= MATCH_DISTANCE,
            "same_errors": ours["errors"] == theirs["errors"], "retrace_with_rps_certificates": retrace}
    case["accepted"] = ours_run == theirs_run == "ok" and case["end_state_match"] and case["same_errors"]
    return case


def compare_examples(quick: bool) -> dict:
    """Every example, ours then rps 2.1's, one run each (a run is seconds to minutes of simulated time)."""
    result = {"description": "rps 2.1's example scripts: rps 2.1 (cvxopt) beside `qrts-swarm rps` (OSQP), whole "
                             "process wall time, end state, errors", "cases": []}
    rps2 = rps2_python()
    if rps2 is None:
        result["note"] = "no rps 2.1 environment (.venv-rps2 or QRTS_RPS2_PYTHON): see .ci/run"
        return result
    result["note"] = (f"seed {SEED}; headless (figure built, not redrawn) and unthrottled on both sides; accepted if "
                      f"both end normally, every robot ends within {MATCH_DISTANCE} m of its rps 2.1 position and the "
                      f"error counts are equal; a differing end state is retraced with rps 2.1's certificates")
    for script in example_scripts():
        result["cases"].append(compare_script(script, rps2))
    return result


def format_case(case: dict) -> str:
    diff, retrace = case["max_position_difference_m"], case.get("retrace_with_rps_certificates")
    drive = case.get("drive_iterations") or {}
    line = (f"  {case['script']:<58} {'ACCEPTED' if case.get('accepted') else 'not accepted'}  ours "
            f"{case['ours_s']:7.1f} s  rps {case['rps_s']:7.1f} s  ratio {case['ratio']:.1f}x (per iteration "
            f"{case.get('ratio_per_iteration') or 0:.1f}x)  end "
            f"{'same' if case['end_state_match'] else 'DIFFERS'} ({'-' if diff is None else f'{diff:.3f} m'})  "
            f"iterations {case['iterations']['ours']}/{case['iterations']['rps']} (drive {drive.get('ours')}/"
            f"{drive.get('rps')})  errors ours {case['errors']['ours'] or 'none'} rps "
            f"{case['errors']['rps'] or 'none'}  runs {case['ours_run']}/{case['rps_run']}")
    if retrace is not None:
        rd = retrace["max_position_difference_m"]
        line += (f"  retrace with rps's certificates: {'solver only' if retrace['solver_only'] else 'NOT the solver'}"
                 f" ({'-' if rd is None else f'{rd:.1e} m'}, iterations {retrace['iterations']}, errors "
                 f"{retrace['errors'] or 'none'}, run {retrace['run']})")
    return line
