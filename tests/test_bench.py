"""`qrts-swarm bench`: the JSON report's structure and consistency (no speed thresholds here:
speed targets live in the benchmarks and docs/performance.md, never in unit tests)."""

import json

from click.testing import CliRunner

from qrts_swarm.cli.main import cli
from qrts_swarm.ops import bench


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
    # how the distributed-bus benchmark plugs in: register a function, it appears in the report
    monkeypatch.setitem(bench.REGISTRY, "fake", lambda quick: {"description": "d", "cases": [{"quick": quick}]})
    report = bench.run_benchmarks(quick=True, only=["fake"])
    assert report["benchmarks"]["fake"]["cases"] == [{"quick": True}]
    assert report["benchmarks"]["fake"]["wall_s"] >= 0


def test_unknown_benchmark_is_a_usage_error():
    result = CliRunner().invoke(cli, ["bench", "--only", "nope"])
    assert result.exit_code == 2
    assert "unknown benchmark" in result.output
