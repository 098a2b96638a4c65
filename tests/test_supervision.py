"""The launcher's supervisor (nodes/supervisor.py) on REAL processes: a crashed agent, coordinator or world is
restarted and the run ends as it should; one that keeps crashing makes `run` exit 1 with one line naming it.

Crashes are made with the test-only QRTS_SWARM_TEST_CRASH ("id@tick" once per run, "id@tick:always").
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time as clock
from pathlib import Path

import numpy as np
import pytest

from qrts_swarm.engine import rundir
from qrts_swarm.nodes.runtime import CRASH_ENV, crash_plan
from qrts_swarm.nodes.supervisor import MAX_CRASHES, crash_cause, role_of
from processes import processes_with  # tests/processes.py

pytestmark = pytest.mark.timeout(180)


def run(out: Path, crash: str, *args: str, timeout: float = 150) -> subprocess.CompletedProcess:
    """`qrts-swarm run` (bus) with CRASH_ENV set; every process it left is killed afterwards."""
    try:
        return subprocess.run([sys.executable, "-m", "qrts_swarm", "run", "--out", str(out), "--quiet", *args],
                              env={**os.environ, CRASH_ENV: crash}, capture_output=True, text=True, timeout=timeout)
    finally:
        for pid in processes_with(str(out)):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def summary_of(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def test_crash_cause_is_the_last_line_of_the_last_traceback(tmp_path):
    log = tmp_path / "a1.log"
    log.write_text("2026 started\nTraceback (most recent call last):\n  File \"x.py\", line 1\n    f()\n"
                   "KeyError: 'old'\n\nDuring handling of the above exception, another exception occurred:\n\n"
                   "Traceback (most recent call last):\n  File \"y.py\", line 2, in g\n    ^^^^\n"
                   "IndexError: index 8 is out of bounds\n2026 node finished\n")
    assert crash_cause(log, 1) == "IndexError: index 8 is out of bounds"
    assert crash_cause(log, -signal.SIGSEGV) == "killed by SIGSEGV after: IndexError: index 8 is out of bounds"
    (tmp_path / "plain.log").write_text("one\nthe last words\n\n")
    assert crash_cause(tmp_path / "plain.log", 2) == "the last words"
    assert crash_cause(tmp_path / "missing.log", -9) == "killed by SIGKILL"
    assert [role_of(n) for n in ("router", "world", "coordinator", "a3")] == ["router", "world", "coordinator", "agent"]
    assert crash_plan("a1", {CRASH_ENV: "world@5, a1@300:always"}) == (300, True)
    assert crash_plan("a2", {CRASH_ENV: "a1@300"}) is None


def test_an_agent_that_crashes_once_is_restarted_warm_and_the_run_completes(tmp_path):
    out = tmp_path / "once"
    done = run(out, "a1@300", "--agents", "3", "--episodes", "1", "--iterations", "1500")
    assert done.returncode == 0, done.stderr[-2000:]
    summary = summary_of(out)
    assert summary["completed"] and summary["iterations"] == 1500 and summary["failure"] is None
    [crash] = summary["crashes"]
    assert crash["id"] == "a1" and crash["role"] == "agent" and crash["restarted"] and crash["exit_code"] == 1
    assert "injected crash" in crash["cause"] and crash["log"] == str(out / "logs" / "a1.log")
    assert [r["id"] for r in summary["restarts"]] == ["a1"]
    a1 = [m for m in summary["members"] if m["id"] == "a1"]
    assert len(a1) == 2 and a1[1]["joined_tick"] > 300  # it left and came back
    assert "injected crash" in (out / "logs" / "a1.log").read_text()  # the restart appends: the traceback stays
    assert "a1 crashed at tick" in done.stderr


def test_an_agent_that_keeps_crashing_ends_the_run_with_exit_1_naming_it(tmp_path):
    out = tmp_path / "always"
    done = run(out, "a1@200:always", "--agents", "3", "--episodes", "1", "--iterations", "100000")
    assert done.returncode == 1, done.stderr[-2000:]
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith("qrts-swarm: error: a1 (agent) crashed") and "injected crash" in last
    assert str(out / "logs" / "a1.log") in last
    summary = summary_of(out)  # what was learned is written
    assert summary["status"] == "failed" and summary["failure"] in last and not summary["completed"]
    assert len(summary["crashes"]) == MAX_CRASHES + 1 and not summary["crashes"][-1]["restarted"]
    assert 200 <= summary["iterations"] < 100000
    q = np.load(out / "tables.npz")["q"]
    assert rundir.q_swarm_sha256(q) == summary["q_swarm_sha256"] and np.abs(q).max() > 0


def test_a_coordinator_of_ten_members_that_crashes_is_restored_from_its_checkpoint(tmp_path):
    # on 27cda3b a coordinator restored with more than 8 members died at once (IndexError in set_table)
    out = tmp_path / "coordinator"
    done = run(out, "coordinator@1100", "--agents", "10", "--episodes", "1", "--iterations", "1600")  # checkpoint at 1000
    assert done.returncode == 0, done.stderr[-2000:]
    summary = summary_of(out)
    assert summary["completed"] and summary["iterations"] == 1600
    assert [(c["id"], c["restarted"]) for c in summary["crashes"]] == [("coordinator", True)]
    _, meta, members = rundir.load_tables(out / "coordinator.npz")
    assert len(meta["members"]) == 10 and members.shape[0] == 10
    assert "rebuilt Q_sw from {'checkpoint'" in (out / "logs" / "coordinator.log").read_text().split("injected crash")[-1]


@pytest.mark.parametrize("mode", ["once", "always"])
def test_a_crashed_world_resumes_from_its_snapshot_or_ends_the_run_with_exit_1(tmp_path, mode):
    out = tmp_path / mode
    crash = "world@700" if mode == "once" else "world@700:always"
    done = run(out, crash, "--agents", "2", "--episodes", "1", "--iterations", "2000")
    summary = summary_of(out)
    assert {c["id"] for c in summary["crashes"]} == {"world"}
    if mode == "once":
        assert done.returncode == 0, done.stderr[-2000:]
        assert summary["completed"] and summary["iterations"] == 2000 and len(summary["crashes"]) == 1
    else:
        assert done.returncode == 1
        last = done.stderr.strip().splitlines()[-1]
        assert last.startswith("qrts-swarm: error: world (world) crashed") and str(out / "logs" / "world.log") in last
        assert len(summary["crashes"]) == MAX_CRASHES + 1 and summary["status"] == "failed"


class ChildrenOf:
    """nodes/children.Children's interface over real short-lived processes (`python -c CODE`), for the policy."""

    def __init__(self, tmp_path: Path, codes: dict[str, str]):
        self.codes, self.procs, self.logs = codes, {}, tmp_path
        self.started: list[str] = []

    def start(self, name: str, _args: list[str]) -> subprocess.Popen:
        self.started.append(name)
        self.procs[name] = subprocess.Popen([sys.executable, "-c", self.codes[name]])
        return self.procs[name]

    def running(self, name: str) -> bool:
        return name in self.procs and self.procs[name].poll() is None


def supervised(tmp_path, codes: dict[str, str]):
    from qrts_swarm.nodes.supervisor import Supervisor

    children = ChildrenOf(tmp_path, codes)
    supervisor = Supervisor(children, {role: (lambda name: []) for role in ("agent", "world", "coordinator", "router")})
    for name in codes:
        supervisor.start(name)
    return supervisor, children


def settle(supervisor, tick: int = 5, rounds: int = 40) -> None:
    for proc in supervisor.children.procs.values():
        proc.wait(timeout=20) if proc.args[-1] != SLEEP else None
    for _ in range(rounds):
        supervisor.watch(tick)


SLEEP = "import time; time.sleep(30)"


def test_the_policy_restarts_crashes_not_exits_ordered_or_by_churn(tmp_path):
    codes = {"world": SLEEP, "a0": "raise SystemExit(3)", "a1": "import os; os.kill(os.getpid(), 11)",
             "a2": "import os; os.kill(os.getpid(), 9)", "a3": "import time; time.sleep(0.2)",
             "coordinator": "raise SystemExit(0)"}
    supervisor, children = supervised(tmp_path, codes)
    try:
        supervisor.ordered[children.procs["a3"].pid] = "kill"
        settle(supervisor, rounds=1)
        # a0 (exit 3) and a1 (SIGSEGV) crashed; a2 (SIGKILL from outside) left; a3 ordered; coordinator finished
        assert sorted(c["id"] for c in supervisor.crashes) == ["a0", "a1"]
        assert children.started.count("a0") == 2 and children.started.count("a1") == 2
        assert {c["id"]: c["exit_code"] for c in supervisor.crashes} == {"a0": 3, "a1": -11}
        assert supervisor.crashes[1]["cause"].startswith("killed by SIGSEGV")
        for _ in range(MAX_CRASHES):  # a0 goes on crashing: the 4th crash gives up
            settle(supervisor, rounds=1)
        assert supervisor.failure is not None and supervisor.failure.startswith("a0 (agent) crashed 4 times")
        assert supervisor.report()["status"] == "failed"
    finally:
        for proc in children.procs.values():
            proc.kill()


def test_the_run_fails_when_no_agent_is_left_a_killed_world_never_returns_or_nothing_ticks(tmp_path, monkeypatch):
    from qrts_swarm.nodes import supervisor as policy

    monkeypatch.setattr(policy, "NO_AGENT_GRACE_S", 0.2)
    supervisor, children = supervised(tmp_path, {"world": SLEEP, "a0": "import os; os.kill(os.getpid(), 9)"})
    try:
        settle(supervisor)
        clock.sleep(0.3)
        supervisor.watch(5)
        assert supervisor.failure.startswith("no agent is left since tick 5")
    finally:
        children.procs["world"].kill()

    monkeypatch.setattr(policy, "GONE_S", 0.2)
    supervisor, children = supervised(tmp_path, {"world": "import os; os.kill(os.getpid(), 9)", "a0": SLEEP})
    try:
        supervisor.ordered[children.procs["world"].pid] = "kill"
        children.procs["world"].wait(timeout=20)
        supervisor.watch(7)
        assert supervisor.failure is None and not supervisor.done()  # waiting for `ctl spawn --role world`
        clock.sleep(0.3)
        supervisor.watch(7)
        assert supervisor.failure.startswith("world was killed through ctl at tick 7")
    finally:
        children.procs["a0"].kill()

    monkeypatch.setattr(policy, "STALL_WARN_S", 0.05)
    monkeypatch.setattr(policy, "STALL_FAIL_S", 0.3)
    supervisor, children = supervised(tmp_path, {"world": SLEEP, "a0": SLEEP})
    try:
        supervisor.held.add("world")  # stopped through ctl: held, not stalled
        for tick in (1, 2, 2, 2):
            supervisor.watch(tick)
            clock.sleep(0.15)
        assert supervisor.failure is None
        supervisor.held.clear()
        for _ in range(4):
            supervisor.watch(2)
            clock.sleep(0.15)
        assert supervisor.failure.startswith("the swarm has not ticked for") and "since tick 2" in supervisor.failure
        assert supervisor.failure.endswith(f"see {children.logs / 'world.log'}")
    finally:
        for proc in children.procs.values():
            proc.kill()

    supervisor, children = supervised(tmp_path, {"world-0": SLEEP, "world-1": SLEEP, "a0": SLEEP})  # two sites
    try:
        for _ in range(4):
            supervisor.watch(3)
            clock.sleep(0.15)
        assert supervisor.failure.endswith(f"see {children.logs / 'world-*.log'}")  # no world.log with sites
    finally:
        for proc in children.procs.values():
            proc.kill()
