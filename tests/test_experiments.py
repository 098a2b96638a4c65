"""The paper's experiments: the configuration list, the --quick pipeline end to end, the results page."""

import json

import pytest
from click.testing import CliRunner

from qrts_swarm.cli.main import cli
from qrts_swarm.ops.analysis import experiments as ops
from qrts_swarm.ops.analysis.report import write_report

FIGURES = ("fig6_step_delay_1.png", "fig7_step_delay_4.png", "fig8_agents.png", "fig9_srp.png", "fig10_dynamic.png",
           "table2.png")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def quick_paper(tmp_path_factory):
    """`qrts-swarm experiment paper --quick` once for the module (about 30 s on 2 cores)."""
    out = tmp_path_factory.mktemp("paper_quick")
    result = CliRunner().invoke(cli, ["experiment", "paper", "--quick", "--out", str(out), "--seed", "3"])
    assert result.exit_code == 0, result.output
    return out, json.loads((out / "results.json").read_text())


def test_configuration_list_matches_the_paper():
    runs = {spec.name: spec for spec in ops.plan([ops.ALL], ops.FULL, seed=0)}
    assert len(runs) == 15  # 6 + 6 step delays, 8 agents at D = 1, 2 dynamic tracks; shared D = 1 runs once
    training = [s for s in runs.values() if not s.switch_to]
    assert all((s.episodes, s.iterations) == (200, 5000) for s in training)  # 1M iterations each
    for agents in (1, 4):
        assert sorted(s.step_delay for s in training if s.agents == agents) == [0, 1, 2, 3, 4, 5]
    assert [s.step_delay for s in training if s.agents == 8] == [1]
    assert [runs[f"agents{n}_d1"].evaluation_episodes for n in (1, 4, 8)] == [100, 100, 100]
    assert all(s.evaluation_episodes == 0 for s in runs.values() if s.step_delay != 1 or s.switch_to)
    assert {(s.track, s.switch_to, s.agents, s.step_delay) for s in runs.values() if s.switch_to} == \
        {("far_a1", "far_a2", 4, 1), ("shape_b1", "shape_b2", 4, 1)}
    assert ops.FULL.srp_episodes == 100 and ops.FULL.step_delays == (0, 1, 2, 3, 4, 5)
    costs = [s.estimated_s() for s in ops.plan([ops.ALL], ops.FULL, seed=0)]
    assert costs == sorted(costs, reverse=True)  # largest first


def test_an_experiment_run_alone_skips_evaluation_it_does_not_need():
    assert all(s.evaluation_episodes == 0 for s in ops.plan(["agents"], ops.FULL, 0))
    merged = ops.plan(["agents", "table2"], ops.FULL, 0)
    assert len(merged) == 3 and all(s.evaluation_episodes == 100 for s in merged)


def test_wall_time_estimate_schedules_largest_first_on_free_workers():
    a, b = (ops.RunSpec(n, 1, 1, episodes=10, iterations=100) for n in "ab")
    one = a.estimated_s({1: 1000.0})
    assert one == pytest.approx(1.0)
    assert ops.estimate_wall_s([a, b], jobs=2, ticks_per_s={1: 1000.0}) == pytest.approx(one)
    assert ops.estimate_wall_s([a, b], jobs=1, ticks_per_s={1: 1000.0}) == pytest.approx(2 * one)


def test_quick_paper_writes_every_figure(quick_paper):
    out, _ = quick_paper
    for name in FIGURES:
        assert (out / name).read_bytes()[:8] == PNG_MAGIC, name


def test_quick_paper_results_have_the_headline_figures(quick_paper):
    _, results = quick_paper
    assert results["schema"] == ops.RESULTS_SCHEMA and results["quick"] is True
    assert "experiment paper --quick" in results["command"]
    assert results["wall_s"] > 0 and results["cpu_s"] > 0
    assert set(results["srp_final"]) == {"1", "4", "8"}
    for n, final in results["srp_final"].items():
        assert 0.0 <= final["mean"] <= 100.0 and final["std"] >= 0.0
        assert final["episodes"] == ops.QUICK.evaluation_episodes
    for n, iteration in results["convergence_iteration"].items():
        ticks = results["runs"][f"agents{n}_d1"]["ticks"]
        if iteration is None:
            assert results["convergence_reason"][n]
        else:
            assert isinstance(iteration, int) and 0 <= iteration < ticks
    assert results["full_run_estimate"]["ticks"] == sum(s.ticks() for s in ops.plan([ops.ALL], ops.FULL, 0))
    assert results["full_run_estimate"]["wall_s"] > 0


def test_quick_paper_runs_are_small_and_complete(quick_paper):
    _, results = quick_paper
    assert set(results["runs"]) == {s.name for s in ops.plan([ops.ALL], ops.QUICK, 3)}
    for name, run in results["runs"].items():
        assert run["spec"]["seed"] == 3
        assert len(run["mcr_smoothed"]) == len(run["mcr_iteration"]) <= ops.CURVE_POINTS + 1
        assert len(run["srp_per_episode"]) == run["spec"]["episodes"]
        assert all(0.0 <= v <= 100.0 for v in run["srp_per_episode"])
        assert run["ticks"] == run["spec"]["episodes"] * run["spec"]["iterations"]
    for name in ("dynamic_far", "dynamic_shape"):
        dyn = results["runs"][name]["dynamic"]
        assert dyn["switch_iteration"] == ops.QUICK.iterations
        assert len(dyn["srp"]) == len(dyn["mcr"]) == len(dyn["iteration"])
        assert 0.0 <= dyn["srp_first_track_settled"] <= 100.0 and 0.0 <= dyn["srp_second_track_settled"] <= 100.0


def test_report_is_regenerated_from_results(quick_paper, tmp_path):
    _, results = quick_paper
    page = write_report(results, tmp_path / "docs" / "results.md")
    text = page.read_text()
    assert "QUICK RUN" in text
    for n, final in results["srp_final"].items():
        assert f"| {n} | {final['mean']:.2f} ± {final['std']:.2f} %" in text
    for name in FIGURES:
        assert f"](figures/{name})" in text
        assert (tmp_path / "docs" / "figures" / name).read_bytes()[:8] == PNG_MAGIC


@pytest.mark.parametrize("args, message", [
    (["experiment", "paper", "--jobs", "0"], "--jobs 0"),
    (["experiment", "srp", "--seed", "-1"], "--seed -1"),
    (["experiment", "report", "--results", "missing.json"], "no such file"),
])
def test_bad_input_is_one_line_and_exit_2(args, message, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 2
    assert message in result.output and len(result.output.strip().splitlines()) == 1


def test_report_rejects_a_file_that_is_not_results(tmp_path):
    other = tmp_path / "summary.json"
    other.write_text(json.dumps({"schema": "qrts-swarm/summary/1"}))
    result = CliRunner().invoke(cli, ["experiment", "report", "--results", str(other)])
    assert result.exit_code == 2 and "not a results.json" in result.output


def test_a_rerun_with_the_same_out_reuses_finished_runs_and_redoes_the_rest(quick_paper, tmp_path):
    """Each finished run is in <out>/runs/<name>.json; run again, only the missing or stale ones train."""
    out, results = quick_paper
    for name in results["runs"]:
        assert json.loads((out / "runs" / f"{name}.json").read_text()) == results["runs"][name]
    again = tmp_path / "again"
    (again / "runs").mkdir(parents=True)
    kept, stale = "agents1_d0", "agents1_d5"
    (again / "runs" / f"{kept}.json").write_text((out / "runs" / f"{kept}.json").read_text())
    tampered = json.loads((out / "runs" / f"{stale}.json").read_text())
    tampered["spec"]["episodes"] += 1  # another spec: not reused
    (again / "runs" / f"{stale}.json").write_text(json.dumps(tampered))
    (again / "runs" / "agents4_d0.json").write_text("{not json")  # unreadable: done again
    rerun = ops.run_experiments(["step-delay-1", "step-delay-4"], again, quick=True, seed=3, progress=False)
    assert rerun["reused_runs"] == [kept]
    assert rerun["runs"][kept] == results["runs"][kept]
    for name in (stale, "agents4_d0"):  # trained again, with the same seed: the same figures
        assert rerun["runs"][name]["mcr_smoothed"] == results["runs"][name]["mcr_smoothed"]
        assert json.loads((again / "runs" / f"{name}.json").read_text())["spec"] == results["runs"][name]["spec"]
