"""The chaos report tells the truth: stalls on the tick stream itself (an open one at the end too), a swarm
that stops ticking is reported stopped and makes `fault chaos` exit 1, and the router's stop ends on its
schedule (or is retried and reported late). Real processes: a `qrts-swarm run` on 127.0.0.1 (conftest)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from qrts_swarm.bus import keys
from qrts_swarm.ops.live.faults import HEAL_GRACE_S, SETTLE_S, Stall, _process_state, _recovery_figures, longest_stall

from .conftest import wait_until


class ProcStates:
    """The kernel's view of one process, polled from /proc every 5 ms: when it was stopped (state T). A change
    happened between the poll before it and the poll that saw it: on a loaded machine a poll can come 100 ms late,
    so both ends are kept."""

    def __init__(self, pid: int):
        self.pid, self.state = pid, None
        self.changes: list[tuple[float, str, float]] = []  # (Unix time seen, new state, time of the poll before)
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()

    def _poll(self) -> None:
        before = time.time()
        while not self._done.wait(0.005):
            state = _process_state(self.pid) or "gone"
            if state != self.state:
                self.state = state
                self.changes.append((time.time(), state, before))
            before = time.time()

    def close(self) -> None:
        self._done.set()
        self._thread.join(timeout=2)

    def stopped_intervals(self) -> list[tuple[float, float, float]]:
        """(from, to, to at the earliest) Unix times of every stretch in state T that ended."""
        intervals, since = [], None
        for at, state, before in self.changes:
            if state == "T" and since is None:
                since = at
            elif state != "T" and since is not None:
                intervals.append((since, at, before))
                since = None
        return intervals


def test_longest_stall_is_the_largest_gap_between_ticks_or_the_one_left_open_at_the_end():
    arrivals = [(10.0, 5), (10.1, 6), (10.9, 7), (11.0, 8)]
    inner = longest_stall(arrivals, until=11.2)
    assert inner == Stall(pytest.approx(0.8), 10.1, 6, False)
    open_ = longest_stall(arrivals, until=15.0)  # no tick since 11.0: the stream stopped at tick 8
    assert open_ == Stall(pytest.approx(4.0), 11.0, 8, True)
    assert longest_stall([(3.0, 1)], until=3.5) == Stall(pytest.approx(0.5), 3.0, 1, True)


def test_recovery_figures_count_a_fault_that_never_recovered_as_endless():
    assert _recovery_figures([0.1, 0.3, 0.2]) == (0.2, 0.3)
    assert _recovery_figures([0.1, None, 0.2]) == (0.2, None)  # the max is unknown, not 0.2
    assert _recovery_figures([None, None, 0.1]) == (None, None)  # so is the median
    assert _recovery_figures([]) == (None, None)


@pytest.mark.timeout(180)
def test_a_swarm_whose_ticks_stop_during_chaos_is_reported_stopped_and_the_cli_exits_1(swarm_factory):
    swarm = swarm_factory("--agents", "3", "--episodes", "1", "--iterations", "200000", "--seed", "21")
    swarm.wait_tick(200)
    run = swarm.ops.ref.run_id
    seen: list[tuple[float, int]] = []  # (Unix time, tick) of every tick this test receives
    swarm.ops.bus.subscribe(keys.tick(run), "tick", lambda _k, m: seen.append((time.time(), m["tick"])))
    directives: list[float] = []  # Unix times of the chaos's fault directives
    swarm.ops.bus.subscribe(keys.fault(run), "fault", lambda _k, _m: directives.append(time.time()))
    duration = 8.0
    cli = subprocess.Popen([sys.executable, "-m", "qrts_swarm", "fault", "--run", str(swarm.out), "chaos",
                            "--duration", str(duration), "--seed", "4", "--kinds", "drop,delay", "--roles", "agent",
                            "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        wait_until(lambda: directives, 60, "the chaos's first fault")
        time.sleep(1.5)
        swarm.ops.stop("world")  # outside the chaos's schedule, and never continued: the ticks stop for good
        stdout, stderr = cli.communicate(timeout=150)
    finally:
        if cli.poll() is None:
            cli.kill()
    last_time, last_tick = seen[-1]
    assert cli.returncode == 1, stderr.decode()
    assert stderr.decode().count("\n") == 1 and "stopped ticking at tick" in stderr.decode()
    report = json.loads(stdout)
    assert abs(report["started_at"] - directives[0]) < 0.5  # its clock is the one the directives came by
    assert report["stopped"] is True and report["stopped_at_tick"] == last_tick
    assert abs(report["started_at"] + report["stopped_at_s"] - last_time) < 0.1
    # the open gap, from the last tick this test saw to the end of the chaos's observation, is the stall
    assert report["longest_stall_open"] is True
    assert abs(report["longest_stall_s"] - (report["started_at"] + report["observed_s"] - last_time)) < 0.1
    assert report["longest_stall_s"] >= report["started_at"] + duration + SETTLE_S - last_time
    problems = report["verdict"]["problems"]
    assert report["verdict"]["ok"] is False
    assert any(p["reason"] == "stopped" and p["tick"] == last_tick for p in problems)
    assert any(p["reason"] == "not_back" and p["node"] == "world" for p in problems)
    after = [e for e in report["faults"] if e["planned_end_s"] > report["stopped_at_s"]]
    assert after and all(e["recovery_s"] is None and not e["recovered"] for e in after)
    assert report["recovery_s_max"] is None
    assert {report["faults"].index(e) for e in after} <= set(report["unrecovered_faults"])


@pytest.mark.timeout(150)
def test_a_router_stop_in_chaos_ends_on_its_schedule(swarm_factory):
    swarm = swarm_factory("--agents", "3", "--episodes", "1", "--iterations", "200000", "--seed", "22")
    swarm.wait_tick(200)
    router = next(m for m in swarm.ops.list() if m["id"] == "router")
    states = ProcStates(router["pid"])
    try:
        report = swarm.ops.chaos(duration_s=6, seed=5, kinds=("stop",), roles=("router",), hold_s=(1.5, 2.5))
    finally:
        states.close()
    events = report["faults"]
    stops = states.stopped_intervals()
    assert len(events) >= 2 and all(e["applied"] and e["kind"] == "stop" for e in events)
    assert len(stops) == len(events), (stops, events)
    for event, (began, ended, ended_earliest) in zip(events, stops):
        planned = report["started_at"] + event["planned_end_s"]
        assert event["planned_end_s"] == pytest.approx(event["at_s"] + event["hold_s"], abs=0.002)
        assert abs(ended - planned) <= 1.0, (event, ended - planned)  # SIGCONT came on time (the kernel says)
        assert abs(event["ended_s"] - event["planned_end_s"]) <= 1.0, event  # and the report says so too,
        # at the kernel's time: between the two polls around the change (50 ms before the first, 0.3 s after the last)
        assert ended_earliest - report["started_at"] - 0.05 <= event["ended_s"] <= ended - report["started_at"] + 0.3, event
        assert event["late_s"] == pytest.approx(event["ended_s"] - event["planned_end_s"], abs=0.002)
        assert "heal_retries" not in event  # the launcher's SIGCONT came: no retry was needed
    assert report["late_heals"] == [] and not report["stopped"]
    assert report["verdict"] == {"ok": True, "problems": []}


@pytest.mark.timeout(150)
def test_a_router_heal_the_launcher_cannot_send_is_retried_from_here_and_reported_late(swarm_factory):
    swarm = swarm_factory("--agents", "3", "--episodes", "1", "--iterations", "200000", "--seed", "23")
    swarm.wait_tick(200)
    router = next(m for m in swarm.ops.list() if m["id"] == "router")
    states = ProcStates(router["pid"])
    launcher_pid = swarm.proc.pid

    def hang_the_launcher() -> None:  # once the router is stopped, its timed SIGCONT from the launcher never comes
        wait_until(lambda: states.state == "T", 30, "the router stopped", every=0.005)
        os.kill(launcher_pid, signal.SIGSTOP)
        try:
            wait_until(lambda: states.state != "T", 30, "the router continued by the chaos", every=0.005)
        finally:
            os.kill(launcher_pid, signal.SIGCONT)

    hanger = threading.Thread(target=hang_the_launcher, daemon=True)
    hanger.start()
    try:
        report = swarm.ops.chaos(duration_s=1, seed=6, kinds=("stop",), roles=("router",), hold_s=(1.5, 1.5))
    finally:
        hanger.join(timeout=40)
        states.close()
        os.kill(launcher_pid, signal.SIGCONT)
    [event] = report["faults"]
    [(_, ended, ended_earliest)] = states.stopped_intervals()
    planned = report["started_at"] + event["planned_end_s"]
    assert ended - planned == pytest.approx(HEAL_GRACE_S, abs=0.3)  # continued by the chaos's retry, not before
    assert event["heal_retries"] >= 1 and event["late_s"] >= HEAL_GRACE_S
    assert event["ended_s"] >= ended_earliest - report["started_at"] - 0.05
    assert report["late_heals"] == [0]
