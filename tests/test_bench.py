"""`qrts-swarm bench`: the JSON report's structure and consistency (no speed thresholds here:
speed targets live in the benchmarks and docs/performance.md, never in unit tests)."""

import json

import pytest
from click.testing import CliRunner

from qrts_swarm.cli.main import cli
from qrts_swarm.ops.bench import benchmarks as bench


def check_figure(figure):
    assert set(figure) >= {"median", "min", "max", "n"}
    assert 0 < figure["min"] <= figure["median"] <= figure["max"]


def test_bench_certificate_json():
    result = CliRunner().invoke(cli, ["bench", "--quick", "--json", "--only", "certificate"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert set(report["machine"]) >= {"nproc", "cpu", "python", "numpy", "osqp", "cvxopt"}
    assert report["machine"]["nproc"] >= 1 and report["quick"] is True
    assert list(report["benchmarks"]) == ["certificate"]
    cases = report["benchmarks"]["certificate"]["cases"]
    assert [case["robots"] for case in cases] == list(bench.ROBOT_COUNTS)
    for case in cases:
        check_figure(case["ours"]), check_figure(case["theirs"])
        assert case["ratio"] == case["theirs"]["median"] / case["ours"]["median"]
        assert case["outcomes"]["solved"] > 0  # the constraints were active: the QP really ran


def test_registered_benchmark_is_reported(monkeypatch):
    # how a benchmark plugs in: register a function, it appears in the report
    monkeypatch.setitem(bench.REGISTRY, "fake", lambda quick: {"description": "d", "cases": [{"quick": quick}]})
    report = bench.run_benchmarks(quick=True, only=["fake"])
    assert report["benchmarks"]["fake"]["cases"] == [{"quick": True}]
    assert report["benchmarks"]["fake"]["wall_s"] >= 0


def test_unknown_benchmark_is_a_usage_error():
    result = CliRunner().invoke(cli, ["bench", "--only", "nope"])
    assert result.exit_code == 2
    assert "unknown benchmark" in result.output


def test_bus_run_reports_ticks_and_every_process_peak_memory():
    # the distributed benchmarks' one run: the world's ticks/s and a VmHWM for each node process
    summary, peaks = bench.bus_run(agents=2, aggregation="coordinator", iterations=60)
    assert summary["iterations"] == 60 and summary["ticks_per_s"] > 0
    assert summary["bus"]["out"]["act"]["messages"] == 2 * 60
    assert {"world", "coordinator", "a0", "a1"} <= set(peaks)
    assert all(kb > 10_000 for kb in peaks.values())  # a Python process with numpy and zenoh: > 10 MB resident


def test_bus_cases_are_formatted():
    figure = {"median": 2.0, "min": 1.0, "max": 3.0, "n": 3}
    report = {"machine": {"nproc": 2, "cpu": "c", "python": "3", "numpy": "2", "osqp": "1", "cvxopt": "1"},
              "quick": True, "benchmarks": {
                  "bus_lockstep": {"description": "d", "cases": [
                      {"agents": 8, "aggregation": "p2p", "bus": figure, "inprocess": figure, "ratio": 1.0}]},
                  "bus_bytes": {"description": "d", "cases": [
                      {"agents": 8, "aggregation": "p2p", "bytes_per_tick_per_agent": 500.0,
                       "messages_per_tick_per_agent": 4.0, "lockstep_bytes_per_tick_per_agent": 450.0,
                       "whole_table_bytes": 3979, "ratio": 8.8, "knowledge_bytes_per_tick_per_agent": 114.0,
                       "knowledge_ratio": 34.9}]},
                  "bus_ceiling": {"description": "d", "cases": [
                      {"order": "pipelined", "agents": 8, "aggregation": "p2p", "bus": figure, "zenoh": figure,
                       "pipes": figure, "ratio": 1.0, "cpu_ms_per_tick": {"bus": {"total": 9.5}, "zenoh": {"total": 1.5},
                                                                          "pipes": {"total": 0.5}}}]},
                  "bus_memory": {"description": "d", "cases": [
                      {"agents": 8, "world": figure, "coordinator": figure, "agent": figure}]}}}
    text = bench.format_report(report)
    assert "p2p agents=8  bus       2" in text and "whole table 3979 B  ratio 8.8x  knowledge 114 B, ratio 34.9x" in text
    assert "pipelined         p2p agents=8  bus       2 [1-3]  zenoh replay       2" in text
    assert "CPU ms/tick bus 9.50 zenoh 1.50" in text
    assert "agents=8  world 2.0 [1.0-3.0]" in text


def test_tick_breakdown_phases_fit_in_the_tick_and_the_timers_are_removed():
    from qrts_swarm.core.learner import Learners
    from qrts_swarm.core.world import World
    observe, step = Learners.observe, World.step
    result = bench.bench_tick_breakdown(quick=True)
    assert Learners.observe is observe and World.step is step  # the timing wrappers are gone
    us = {case["phase"].strip(): case["us_per_tick"]["median"] for case in result["cases"]}
    top = ["learner observe (state, reward, eq. 2)", "swarm table update (eq. 3)",
           "learner decide (epsilon-greedy on Q')", "world step"]
    assert all(us[phase] > 0 for phase in top)
    assert sum(us[phase] for phase in top) <= us["tick (train wall time)"]  # phases are parts of the tick
    inside_step = us["world observe (rays, inside, nearby)"] + us["avoidance + robust certificate"]
    assert 0 < inside_step <= us["world step"]
    assert 0 < us["OSQP update (matrix refactorisation)"] + us["OSQP solve (ADMM + polish)"] \
        <= us["avoidance + robust certificate"]
    assert "world step" in bench.format_report({"machine": bench.machine_info(), "quick": True,
                                                "benchmarks": {"tick_breakdown": result}})


def test_scale_reports_each_swarm_beside_8_robots_on_one_site():
    result = CliRunner().invoke(cli, ["bench", "--quick", "--json", "--only", "scale"])
    assert result.exit_code == 0, result.output
    cases = json.loads(result.output)["benchmarks"]["scale"]["cases"]
    for aggregation in ("coordinator", "p2p"):
        mine = [case for case in cases if case["aggregation"] == aggregation]
        assert [(case["robots"], case["sites"]) for case in mine] == list(bench.SCALE_CASES)
        assert mine[0]["ratio_to_8"] == 1.0 and mine[0]["met"] is None
        for case in mine:
            check_figure(case["ms_per_tick"])
            assert case["ratio_to_8"] == case["ms_per_tick"]["median"] / mine[0]["ms_per_tick"]["median"]
            assert case["met"] is (None if case["goal_ratio"] is None else case["ratio_to_8"] <= case["goal_ratio"])
    text = bench.format_report(json.loads(result.output))
    assert "robots=256 sites=32" in text and "goal <= 34.0x" in text
    bus = json.loads(result.output)["benchmarks"]["scale"]["bus_cases"]  # --quick: 8 and 16 agents, 8 per site
    assert [(c["aggregation"], c["agents"], c["sites"]) for c in bus] == \
        [(a, n, n // 8) for a in ("coordinator", "p2p") for n in bench.BUS_SCALE_AGENTS[:2]]
    for case in bus:
        assert case["cpu_ms_per_agent_tick"] > 0 and case["ticks_per_s"] > 0 and case["agent_mib_max"] > 10
        roles = set(case["cpu_ms_per_tick_by_role"]) - {"total"}
        assert roles == ({"world", "agent", "coordinator", "router"} if case["aggregation"] == "coordinator"
                         else {"world", "agent", "router"})
        assert 0 <= case["cpu_ms_per_tick_by_role"]["router"] < case["cpu_ms_per_tick_by_role"]["total"]
        assert case["cpu_ms_per_agent_tick"] == pytest.approx(case["cpu_ms_per_tick_by_role"]["total"] / case["agents"],
                                                            abs=1e-3)
    assert [c["cpu_ratio_to_8"] for c in bus if c["agents"] == 8] == [1.0, 1.0]
    assert "ms CPU per agent-tick" in text
