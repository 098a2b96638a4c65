"""`experiment resilience --quick`: the same pipeline as the full grid at CI sizes, then the page."""

from __future__ import annotations

import json

from click.testing import CliRunner

from qrts_swarm.cli.main import cli
from qrts_swarm.ops.analysis import resilience


def test_the_quick_grid_writes_its_results_the_contract_and_the_page(tmp_path):
    out = tmp_path / "grid"
    result = CliRunner().invoke(cli, ["experiment", "resilience", "--quick", "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    results = json.loads((out / "results.json").read_text())
    assert results["schema"] == resilience.RESILIENCE_SCHEMA and len(results["runs"]) == len(
        resilience.plan(resilience.QUICK))
    contract = json.loads((out / "resilience.json").read_text())
    assert set(contract) == {"command", "seeds", "loss30", "relay_speedup", "relay_range_m", "churn_srp_gap_points",
                             "bus_loss30_tick_ratio"}
    assert set(contract["loss30"]) == {"srp_gap_points", "convergence_ratio"}
    assert all(run["tables_equal"] for run in results["bus"].values()), results["bus"]  # each bus run is its twin
    assert len(results["bus"]) == 6 and all(run["deadline_misses"] == 0 for run in results["bus"].values())
    again = CliRunner().invoke(cli, ["experiment", "resilience", "--quick", "--out", str(out), "--quiet"])
    assert again.exit_code == 0 and json.loads((out / "results.json").read_text())["reused_runs"]  # resumed
    page = tmp_path / "docs" / "resilience.md"
    report = CliRunner().invoke(cli, ["experiment", "report", "--results", str(out / "results.json"), "--out", str(page)])
    assert report.exit_code == 0, report.output
    text = page.read_text()
    assert "## Goals" in text and "## What breaks first" in text and "figures/resilience_loss.png" in text
    assert (page.parent / "figures" / "resilience_churn.png").stat().st_size > 10_000
    assert json.loads(page.with_suffix(".json").read_text()) == contract


def test_the_dry_run_prints_the_grid_and_its_time():
    result = CliRunner().invoke(cli, ["experiment", "resilience", "--dry-run"])
    assert result.exit_code == 0 and "170 runs (5 seeds)" in result.output and "min with 2 worker(s)" in result.output


def test_a_truncated_resilience_results_file_is_one_line_and_writes_nothing(tmp_path):
    results = tmp_path / "results.json"
    results.write_text(json.dumps({"schema": resilience.RESILIENCE_SCHEMA, "runs": {}}))
    result = CliRunner().invoke(cli, ["experiment", "report", "--results", str(results), "--out", str(tmp_path / "p.md")])
    assert result.exit_code == 2 and "without" in result.output and "Traceback" not in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]
