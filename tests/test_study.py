"""The reproduction study (ops/analysis/study.py): the declared grid, the arms as config files, the --quick pipeline."""

import json

import pytest
from click.testing import CliRunner

from qrts_swarm.cli.main import cli
from qrts_swarm.cli.options import load_config
from qrts_swarm.core.config import Config
from qrts_swarm.ops.analysis import study

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_the_full_grid_is_the_declared_one():
    runs = study.plan(study.FULL)
    assert len(study.FULL.seeds) >= 5
    assert len(runs) == len(study.FULL.seeds) * sum(len(a.agents) for a in study.ARMS.values())
    assert all(s.episodes * s.iterations == 500_000 and s.step_delay == 1 for s in runs)
    assert all(s.evaluation_episodes * len(study.FULL.seeds) == 100 for s in runs)  # the paper's 100 per arm
    both = {s.name for s in runs if s.extra_evaluation_starts == ("track",)}
    assert both == {s.name for s in runs if s.name.startswith(("text_", "figures_a"))}
    assert study.REPRODUCTION_ARM in study.ARMS and study.ARMS["figures_independent"].agents == (4, 8)
    assert [a.name for a in study.ARMS.values() if a.post_hoc] == ["figures_cert2_boundary"]
    costs = [s.estimated_s() for s in runs]
    assert costs == sorted(costs, reverse=True)
    assert study.estimate_study_wall_s(study.FULL, 2) < 120 * 60  # the budget on 2 cores


def test_every_arm_is_a_config_file_that_run_accepts():
    expected = {"text": (0.8, "coordinator", 0.17, True, "all"), "figures": (0.2, "coordinator", 0.17, True, "all"),
                "figures_independent": (0.2, "independent", 0.17, True, "all"),
                "figures_cert2": (0.2, "coordinator", 0.12, False, "all"),
                "figures_local": (0.2, "coordinator", 0.17, True, "avoiding"),
                "figures_cert2_boundary": (0.2, "coordinator", 0.12, True, "all")}
    assert set(expected) == set(study.ARMS)
    for name, (epsilon, aggregation, radius, boundary, scope) in expected.items():
        cfg = load_config(str(study.arm_file(name)), {})
        assert (cfg.learning.epsilon, cfg.aggregation, cfg.avoidance.safety_radius, cfg.avoidance.arena_boundary,
                cfg.avoidance.certificate_scope) == (epsilon, aggregation, radius, boundary, scope), name
        spec = next(s for s in study.plan(study.QUICK) if s.name.startswith(name + "_a"))
        assert spec.config() == Config.from_dict(json.loads(study.arm_file(name).read_text())).replace(
            agents=spec.agents, iterations=spec.iterations, episodes=spec.episodes, seed=spec.seed)
    cert2 = load_config(str(study.arm_file("figures_cert2")), {}).avoidance
    assert (cert2.barrier_gain, cert2.projection_distance, cert2.disturbance) == (150.0, 0.03, 7.0)


def test_median_counts_a_seed_that_never_converged_as_the_latest():
    assert study.median_iteration([10, 30, 20]) == 20
    assert study.median_iteration([10, None, 20]) == 20
    assert study.median_iteration([10, None, None]) is None
    assert study.median_iteration([10, 20, 30, 40]) == 25
    assert study.median_iteration([10, 20, None, None]) is None


@pytest.fixture(scope="module")
def quick_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study_quick")
    result = CliRunner().invoke(cli, ["experiment", "study", "--quick", "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    return out, json.loads((out / "results.json").read_text())


def test_quick_study_writes_the_contract(quick_study):
    out, results = quick_study
    assert results["schema"] == study.STUDY_SCHEMA and results["quick"] is True
    assert results["reproduction_arm"] == "figures"
    assert set(results["arms"]) == set(study.ARMS)
    for name, arm in results["arms"].items():
        assert arm["seeds"] == list(study.QUICK.seeds)
        assert arm["config"] == json.loads(study.arm_file(name).read_text())
        for n in map(str, study.ARMS[name].agents):
            final = arm["srp_final"][n]
            assert len(final["by_seed"]) == len(study.QUICK.seeds) and final["std"] >= 0
            assert final["mean"] == pytest.approx(sum(final["by_seed"]) / len(final["by_seed"]), abs=1e-3)
            conv = arm["convergence_iteration"][n]
            assert len(conv["by_seed"]) == len(study.QUICK.seeds)
            assert conv["median"] == study.median_iteration(conv["by_seed"])
        assert ("srp_final_track" in arm) == study.ARMS[name].both_starts
    assert set(results["sharing_speedup"]) == {"4", "8"}
    for n in ("1", "4", "8"):
        assert results["srp_final"][n]["mean"] == results["arms"]["figures"]["srp_final"][n]["mean"]
        assert results["convergence_iteration"][n] == results["arms"]["figures"]["convergence_iteration"][n]["median"]
    for name in study.plan(study.QUICK):
        run = results["runs"][name.name]
        assert "convergence_iteration_settled" in run and run["mcr_final"] is not None
    for figure in ("study_readings.png", "study_sharing.png", "study_certificates.png", "study_srp.png",
                   "study_table2.png"):
        assert (out / figure).read_bytes()[:8] == PNG_MAGIC, figure


def test_quick_study_resumes_without_training_again(quick_study):
    out, first = quick_study
    again = CliRunner().invoke(cli, ["experiment", "study", "--quick", "--out", str(out), "--quiet"])
    assert again.exit_code == 0, again.output
    second = json.loads((out / "results.json").read_text())
    assert second["reused_runs"] == sorted(s.name for s in study.plan(study.QUICK))
    assert second["arms"] == first["arms"]


def test_the_results_page_gives_every_claim_a_verdict(quick_study, tmp_path):
    out, results = quick_study
    page = tmp_path / "results.md"
    result = CliRunner().invoke(cli, ["experiment", "report", "--results", str(out / "results.json"),
                                      "--out", str(page)])
    assert result.exit_code == 0, result.output
    text = page.read_text()
    assert "QUICK RUN" in text and "(post hoc)" in text
    verdicts = [line for line in text.splitlines() if line.startswith("| Table 2, ") or line.startswith("| convergence")
                or line.startswith("| Fig. 9") or line.startswith("| Q-RTS over") or line.startswith("| 8-agent Table 2")]
    assert len(verdicts) == 3 + 3 + 3 + 1 + 2 + 1
    assert all("**met**" in line or "**not met**" in line for line in verdicts)
    for figure in ("study_readings.png", "study_table2.png"):
        assert (tmp_path / "figures" / figure).read_bytes()[:8] == PNG_MAGIC


def test_the_post_hoc_text_order_gives_table_2s_highest_figure_to_one_agent(quick_study, tmp_path):
    out, results = quick_study
    page = tmp_path / "results.md"
    assert CliRunner().invoke(cli, ["experiment", "report", "--results", str(out / "results.json"),
                                    "--out", str(page)]).exit_code == 0
    section = page.read_text().split("## Table 2 read in the text's order (post hoc)")[1].split("\n## ")[0]
    assert "**Post hoc**" in section and "declared verdicts above stand" in section
    rows = [line.split(" | ") for line in section.splitlines() if line.startswith("| ") and line[2].isdigit()]
    paper = sorted((v["mean"] for v in results["paper"]["srp_final"].values()), reverse=True)
    assert [float(r[1].split(" ")[0]) for r in rows] == pytest.approx(paper, abs=0.005)  # 99.63, 98.29, 92.66
    arm = results["arms"][results["reproduction_arm"]]["srp_final"]
    for row in rows:
        met = arm[row[0][2:]]["mean"] >= float(row[1].split(" ")[0])
        assert ("**met**" in row[3]) == met and ("**not met**" in row[3]) == (not met)
