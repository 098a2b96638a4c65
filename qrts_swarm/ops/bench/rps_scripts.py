"""The acceptance of the drop-in: every example script of rps 2.1, run unchanged under rps 2.1 and through
`qrts-swarm rps` in both certificate modes, with the same seed, headless and unthrottled everywhere, side by
side: wall time of the whole process, the end state, the error counts and the report.

    qrts-swarm bench --only rps_scripts          # benchmarks.py registers it; needs .venv-rps2
    QRTS_RPS_EXAMPLES=/path/to/robotarium_python_simulator/rps/examples qrts-swarm bench --only rps_scripts

The examples: those of the vendored rps 2.1.0 (third_party/), and those of a folder the user names in
QRTS_RPS_EXAMPLES (the Robotarium's GitHub repository has more than its 2.1.0 release; they are not
vendored, see docs/robotarium.md); a script there with the same path and bytes as a vendored one is
the same example, run once. rps 2.1 runs in its own environment (QRTS_RPS2_PYTHON, else
.venv-rps2/bin/python, as .ci/run makes it) through rps_reference.py. The rule (docs/robotarium.md):
an example is accepted when every run ends normally, (a) the default run (OSQP) prints rps 2.1's
verdict line, and (b) the `--certificates rps` run ends within EXACT_DISTANCE of rps 2.1's end state,
with its iterations and error counts.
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
EXACT_DISTANCE = 1e-6  # m: rps 2.1's own certificates leave only rounding (tests/test_robotarium.py asserts it too)
SEED = 1
TIMEOUT_S = 1800
# rps 2.1's report (robotarium.py debug()): the line after "Your simulation took ..." is one of these
VERDICTS = ("No errors or warnings in your simulation!", "No hard errors detected", "Errors detected")
TOOK = "Your simulation took approximately"


def rps2_python() -> Path | None:
    python = Path(os.environ.get("QRTS_RPS2_PYTHON") or REPO / ".venv-rps2" / "bin" / "python")
    return python if python.exists() else None


def _makes_robotarium(path: Path) -> bool:
    return "robotarium.Robotarium(" in path.read_text()  # uni_ekf.py is a module an example imports


def example_scripts(extra: Path | None = None) -> list[tuple[str, Path, Path]]:
    """(source, examples folder, script) of every example that makes a Robotarium: the vendored ones, then
    those of `extra` that are not a vendored one (same path, same bytes)."""
    scripts = [("rps 2.1.0 (vendored)", EXAMPLES, p) for p in sorted(EXAMPLES.rglob("*.py")) if _makes_robotarium(p)]
    if extra is not None:
        for path in sorted(extra.rglob("*.py")):
            vendored = EXAMPLES / path.relative_to(extra)
            if _makes_robotarium(path) and not (vendored.exists() and vendored.read_bytes() == path.read_bytes()):
                scripts.append((str(extra), extra, path))
    return scripts


def report_lines(stdout: str) -> list[str]:
    """The last debug() report in stdout, from its verdict line to its end (without the "took" line, which
    names the iteration count); [] if the script printed none."""
    lines = stdout.splitlines()
    starts = [i for i, line in enumerate(lines) if line.startswith(TOOK)]
    if not starts:
        return []
    report = []
    for line in lines[starts[-1] + 1:]:
        if line.strip() or report:
            report.append(line)
        if line.startswith(VERDICTS[0]) or line.startswith("         differences between") \
                or line.startswith("Please fix the noted errors"):
            break
    return [line for line in report if line.strip()]


def _run(command: list[str], cwd: Path, record: Path) -> dict:
    """One run: its wall time, outcome ("ok" or the exit and last stderr line), end-state record and report."""
    start = time.perf_counter()
    done = subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=TIMEOUT_S,
                          env={**os.environ, "MPLBACKEND": "Agg"})
    seconds = time.perf_counter() - start
    state = json.loads(record.read_text()) if record.exists() else {"poses": None, "iterations": 0, "errors": {}}
    outcome = "ok" if done.returncode == 0 else f"exit {done.returncode}: {done.stderr.strip().splitlines()[-1:]}"
    report = report_lines(done.stdout)
    return {"s": seconds, "run": outcome, "iterations": state["iterations"],
            "drive_iterations": state.get("drive_iterations"), "errors": state["errors"], "poses": state["poses"],
            "verdict": report[0] if report else None, "report": report}


def _distance(a: dict, b: dict) -> float | None:
    """The largest distance between a robot's end positions in two runs (None if one has no Robotarium)."""
    if a["poses"] is None or b["poses"] is None or np.shape(a["poses"]) != np.shape(b["poses"]):
        return None
    a, b = np.array(a["poses"]), np.array(b["poses"])
    return float(np.max(np.hypot(a[0] - b[0], a[1] - b[1])))


def compare_script(source: str, folder: Path, script: Path, rps2: Path, seed: int = SEED) -> dict:
    """One example under rps 2.1 and under `qrts-swarm rps` with each certificate mode; its case."""
    runs = {}
    with tempfile.TemporaryDirectory() as work:  # the scripts' own files (data_saving's .npy) land here
        work = Path(work)
        for name in ("osqp", "rps"):
            runs[name] = _run([sys.executable, "-m", "qrts_swarm", "rps", "--no-figure", "--fast", "--certificates",
                               name, "--seed", str(seed), "--record", str(work / f"{name}.json"), str(script)], work,
                              work / f"{name}.json")
        runs["rps2.1"] = _run([str(rps2), str(REFERENCE), "--seed", str(seed), "--record", str(work / "theirs.json"),
                               str(script)], work, work / "theirs.json")
    theirs = runs["rps2.1"]
    case = {"script": str(script.relative_to(folder)), "source": source, "seed": seed}
    for name in ("osqp", "rps"):
        mine = runs[name]
        distance = _distance(mine, theirs)
        case[name] = {**{k: v for k, v in mine.items() if k != "poses"}, "max_position_difference_m": distance,
                      "same_iterations": mine["iterations"] == theirs["iterations"],
                      "same_errors": mine["errors"] == theirs["errors"],
                      "same_verdict": mine["verdict"] is not None and mine["verdict"] == theirs["verdict"],
                      "same_report": bool(mine["report"]) and mine["report"] == theirs["report"]}
    case["rps2.1"] = {k: v for k, v in theirs.items() if k != "poses"}
    exact = case["rps"]
    case["rps"]["exact"] = exact["max_position_difference_m"] is not None \
        and exact["max_position_difference_m"] <= EXACT_DISTANCE and exact["same_iterations"] and exact["same_errors"]
    case["accepted"] = all(run["run"] == "ok" for run in runs.values()) and case["osqp"]["same_verdict"] \
        and case["rps"]["exact"]
    return case


def compare_examples(quick: bool) -> dict:
    """Every example, each run once per side (a run is seconds to minutes of simulated time)."""
    result = {"description": "rps 2.1's example scripts: rps 2.1 (cvxopt) beside `qrts-swarm rps` by default (OSQP) "
                             "and with --certificates rps (rps 2.1's cvxopt code); whole-process wall time, end state, "
                             "errors, report", "cases": []}
    rps2 = rps2_python()
    if rps2 is None:
        result["note"] = "no rps 2.1 environment (.venv-rps2 or QRTS_RPS2_PYTHON): see .ci/run"
        return result
    extra = os.environ.get("QRTS_RPS_EXAMPLES")
    if extra and not Path(extra).is_dir():
        raise FileNotFoundError(f"QRTS_RPS_EXAMPLES={extra}: no such folder (a folder of rps 2.1 example scripts)")
    result["note"] = (f"seed {SEED}; headless (figure built, not redrawn) and unthrottled on every side; accepted if "
                      f"every run ends normally, the default run prints rps 2.1's verdict line and the "
                      f"--certificates rps run ends within {EXACT_DISTANCE:g} m of rps 2.1's end state with its "
                      f"iterations and error counts; examples: the vendored rps 2.1.0"
                      + (f" and {extra}" if extra else " (QRTS_RPS_EXAMPLES names a folder of more)"))
    for source, folder, script in example_scripts(Path(extra) if extra else None):
        result["cases"].append(compare_script(source, folder, script, rps2))
    return result


def _errors(errors: dict) -> str:
    short = {"exceeded_actuator_limits": "actuator", "robots_too_close": "too close",
             "robots_outside_boundaries": "outside"}
    return ", ".join(f"{short.get(k, k)} {v}" for k, v in sorted(errors.items()) if v) or "none"


def format_case(case: dict) -> str:
    osqp, exact, theirs = case["osqp"], case["rps"], case["rps2.1"]

    def metres(d):
        return "-" if d is None else f"{d:.1e} m"

    return (f"  {case['script']:<50} {'ACCEPTED' if case['accepted'] else 'not accepted'}  "
            f"default: verdict {'same' if osqp['same_verdict'] else 'DIFFERS'}, report "
            f"{'same' if osqp['same_report'] else 'differs'}, end {metres(osqp['max_position_difference_m'])}, "
            f"iterations {osqp['iterations']}, errors {_errors(osqp['errors'])}, {osqp['s']:.1f} s  |  "
            f"--certificates rps: {'EXACT' if exact['exact'] else 'NOT exact'} "
            f"({metres(exact['max_position_difference_m'])}, iterations {exact['iterations']}, errors "
            f"{_errors(exact['errors'])}), {exact['s']:.1f} s  |  rps 2.1: iterations {theirs['iterations']} (drive "
            f"{theirs['drive_iterations']}), errors {_errors(theirs['errors'])}, {theirs['s']:.1f} s, verdict "
            f"{theirs['verdict']!r}  |  runs {osqp['run']}/{exact['run']}/{theirs['run']}"
            f"  [{case['source']}]")
