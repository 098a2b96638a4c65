"""The scale study (ops/analysis/scale.py): the declared grid, its rules (alpha, knee, plateau), the --quick
pipeline end to end and docs/scale.json's contract."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from qrts_swarm.cli.main import cli
from qrts_swarm.core.config import Config
from qrts_swarm.ops.analysis import scale, scale_report, study

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_the_full_grid_is_the_declared_one():
    p = scale.FULL
    runs = scale.plan(p)
    assert p.agents == (1, 2, 4, 8, 16, 32, 64) and p.seeds == (0, 1, 2, 3, 4)
    assert [p.sites(n) for n in p.agents] == [1, 1, 1, 1, 2, 4, 8]
    assert len(runs) == 2 * len(p.agents) * 5 + 5 + len(p.fleet_seeds)
    assert all(s.episodes * s.iterations == 150_000 and s.extra_evaluation_starts == ("track",) for s in runs)
    assert [s.name for s in runs][-len(p.fleet_seeds):] == [f"fleet_n64_s{seed}" for seed in p.fleet_seeds]
    core = [s.estimated_s() for s in runs if not s.name.startswith("fleet")]
    assert core == sorted(core, reverse=True)  # largest first, the fleet after
    assert scale.estimate_scale_wall_s(p, 2) < 120 * 60  # the budget on 2 cores


def test_each_arm_is_the_reproduction_arm_with_its_sites_and_links():
    base = json.loads(study.arm_file(study.REPRODUCTION_ARM).read_text())
    by_name = {s.name: s.config().validate() for s in scale.plan(scale.FULL)}
    qrts64, independent, crowd, fleet = (by_name[n] for n in ("qrts_n64_s0", "independent_n64_s0", "crowd_n16_s0",
                                                              "fleet_n64_s0"))
    assert qrts64.learning.epsilon == base["learning"]["epsilon"] == 0.2
    assert (qrts64.agents, qrts64.sites, qrts64.aggregation) == (64, 8, "coordinator")
    assert (independent.sites, independent.aggregation) == (8, "independent")
    assert (crowd.agents, crowd.sites) == (16, 1)
    assert (fleet.agents, fleet.sites, fleet.aggregation, fleet.links.comm_range) == (64, 8, "relay", 0.5)
    pairs = {tuple(e["sites"]) for e in fleet.links.site_loss}
    assert len(pairs) == 28 and all(e["loss"] == 0.3 for e in fleet.links.site_loss)  # every pair, none inside
    assert all(a != b for a, b in pairs) and fleet.links.loss == 0
    assert by_name["qrts_n8_s3"] == Config(agents=8, iterations=5000, episodes=30, seed=3)  # today's defaults


def test_knee_is_the_first_doubling_that_gains_less_than_half_the_one_before():
    assert scale.knee({1: 160, 2: 80, 4: 40, 8: 20, 16: 10}) is None  # a power law halves: exactly half, no knee
    assert scale.knee({1: 100, 2: 50, 4: 25, 8: 20, 16: 18}) == 4  # 4 -> 8 gains 5 < 25 / 2
    assert scale.knee({1: 100, 2: 90, 4: 40, 8: 35}) == 4  # 2 -> 4 gains 50 over 10 before: not a knee at 2
    assert scale.knee({1: 100, 2: None, 4: 40, 8: 39, 16: 38.9}) == 8  # a never-converged median skips its triple
    assert scale.knee({1: 100, 4: 50, 8: 45, 16: 44}) == 8  # 2 not run yet: (1, 4, 8) is no pair of doublings


def test_alpha_recovers_a_known_exponent_with_an_interval_over_seeds():
    rng = np.random.default_rng(1)
    by_seed = {n: [int(60_000 * n ** -0.5 * f) for f in rng.lognormal(0, 0.15, 5)] for n in (1, 2, 4, 8, 16, 32, 64)}
    fitted = scale.alpha(by_seed, np.random.default_rng(0), resamples=400)
    assert fitted["estimate"] == pytest.approx(0.5, abs=0.08) and fitted["fitted_n"] == [2, 4, 8, 16, 32, 64]
    low, high = fitted["ci95"]
    assert low < fitted["estimate"] < high and low < 0.5 < high and low > 0
    flat = scale.alpha({n: [1000, 1100, 900, 1050, 950] for n in (2, 4, 8)}, np.random.default_rng(0), resamples=200)
    assert abs(flat["estimate"]) < 1e-9 and flat["ci95"][0] < 0 < flat["ci95"][1]  # no trend: the interval holds 0
    never = scale.alpha({2: [10, None, None, None, 12], 4: [5, 6, 7, 8, 9]}, np.random.default_rng(0), resamples=200)
    assert never["estimate"] is None and never["fitted_n"] == [4] and never["resamples_undefined"] > 0
    one = scale.alpha({1: [9, 9, 9], 2: [5, 6, 7]}, np.random.default_rng(0), resamples=50)  # a grid just begun
    assert one["estimate"] is None and one["ci95"] is None


def _run(curve: np.ndarray, window: int = 100) -> dict:
    iteration = np.arange(1, curve.size + 1)
    return {"mcr_iteration": iteration.tolist(), "mcr_smoothed": curve.tolist(), "ticks": curve.size,
            "mcr_window": window}


def test_late_rise_tells_a_plateau_from_a_curve_still_climbing():
    t = np.arange(1000, dtype=float)
    assert scale.late_rise(_run(1 - np.exp(-t / 60))) == pytest.approx(0.0, abs=0.01)
    climbing = scale.late_rise(_run(t / 1000))
    assert climbing == pytest.approx((0.95 - 0.65) / (0.95 - 0.05), abs=0.01) and climbing > scale.PLATEAU_LATE_RISE
    assert scale.late_rise(_run(1 - t / 1000)) is None  # falls: no rise


@pytest.fixture(scope="module")
def quick_scale(tmp_path_factory):
    out = tmp_path_factory.mktemp("scale_quick")
    result = CliRunner().invoke(cli, ["experiment", "scale", "--quick", "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    return out, json.loads((out / "scale.json").read_text())


def test_quick_scale_writes_the_contract(quick_scale):
    out, results = quick_scale
    p = scale.QUICK
    assert results["schema"] == scale.SCALE_SCHEMA and results["quick"] is True
    assert set(results["n"]) == {str(n) for n in p.agents}
    assert set(results["n"][str(p.crowd)]) >= {"qrts", "independent", "crowd"} and "fleet" in results["n"][str(p.fleet)]
    for n, arms in results["n"].items():
        for arm, entry in arms.items():
            seeds = p.fleet_seeds if arm == "fleet" else p.seeds
            conv, final = entry["convergence_iteration"], entry["srp_final"]
            assert len(conv["by_seed"]) == len(final["by_seed"]) == len(seeds)
            assert conv["median"] == study.median_iteration(conv["by_seed"])
            assert final["mean"] == pytest.approx(np.mean(final["by_seed"]), abs=1e-3) and final["std"] >= 0
            if entry["sites"] > 1:  # each site's SRP alone, and the pooled mean is their robots' mean
                assert len(entry["srp_final_by_site"]) == entry["sites"]
                assert np.mean(entry["srp_final_by_site"]) == pytest.approx(final["mean"], abs=0.01)
    for n, speedup in results["sharing_speedup"].items():
        q, i = (results["n"][n][a]["convergence_iteration"]["by_seed"] for a in ("qrts", "independent"))
        assert speedup["by_seed"] == [None if a is None or b is None else round(b / a, 3) for a, b in zip(q, i)]
    assert set(results["alpha"]) >= {"estimate", "ci95"} and "knee" in results
    for figure in scale_report.SCALE_FIGURES.values():
        assert (out / figure).read_bytes()[:8] == PNG_MAGIC, figure


def test_one_robot_with_a_coordinator_is_an_independent_learner(quick_scale):
    _, results = quick_scale  # eq. 3 of one table is that table: the two arms are one learner at N = 1
    for seed in scale.QUICK.seeds:
        q, i = (results["runs"][scale.run_name(arm, 1, seed)] for arm in ("qrts", "independent"))
        assert q["q_local_sha256"] == i["q_local_sha256"]


def test_quick_scale_resumes_without_training_again(quick_scale):
    out, first = quick_scale
    again = CliRunner().invoke(cli, ["experiment", "scale", "--quick", "--out", str(out), "--quiet"])
    assert again.exit_code == 0, again.output
    second = json.loads((out / "scale.json").read_text())
    assert second["reused_runs"] == sorted(s.name for s in scale.plan(scale.QUICK))
    assert second["n"] == first["n"] and len(second["invocations"]) == 1  # nothing trained: no second wall time


def test_the_scale_page_gives_every_goal_a_verdict(quick_scale, tmp_path):
    out, results = quick_scale
    page = tmp_path / "scale.md"
    result = CliRunner().invoke(cli, ["experiment", "report", "--results", str(out / "scale.json"), "--out", str(page)])
    assert result.exit_code == 0, result.output
    text = page.read_text()
    assert "QUICK RUN" in text and scale_report.headline(results) in text
    goals = text.split("## Goals")[1].split("\n## ")[0]
    verdicts = [line for line in goals.splitlines() if line.startswith("| ") and not line.startswith("| goal")]
    assert len(verdicts) == 3 and all("**met**" in v or "**not met**" in v for v in verdicts)
    assert all(rule in text for rule in scale_report.declared_rules())
    for figure in scale_report.SCALE_FIGURES.values():
        assert (tmp_path / "figures" / figure).read_bytes()[:8] == PNG_MAGIC


def test_dry_run_prints_the_grid_and_trains_nothing(tmp_path):
    result = CliRunner().invoke(cli, ["experiment", "scale", "--dry-run", "--out", str(tmp_path / "never")])
    assert result.exit_code == 0, result.output
    assert "77 runs" in result.output and "min with 2 worker(s)" in result.output
    assert not (tmp_path / "never").exists()


def test_finished_only_reports_a_grid_cut_short_without_training(quick_scale, tmp_path):
    import shutil

    out, _ = quick_scale
    cut = tmp_path / "cut"
    shutil.copytree(out, cut)
    gone = [scale.run_name("fleet", scale.QUICK.fleet, 0), scale.run_name("qrts", 2, 1)]
    for name in gone:
        (cut / "runs" / f"{name}.json").unlink()
    result = CliRunner().invoke(cli, ["experiment", "scale", "--quick", "--out", str(cut), "--finished-only", "--quiet"])
    assert result.exit_code == 0, result.output
    results = json.loads((cut / "scale.json").read_text())
    assert results["complete"] is False and sorted(results["missing_runs"]) == sorted(gone)
    assert not (cut / "runs" / f"{gone[0]}.json").exists()  # nothing was trained
    assert "fleet" not in results["n"][str(scale.QUICK.fleet)] and "qrts" not in results["n"]["2"]
    assert "2" not in results["sharing_speedup"] and results["goals"]["sharing"]["met"] is None
    assert results["goals"]["alpha"]["met"] is None and 2 not in results["alpha"]["fitted_n"]
    page = tmp_path / "cut.md"
    assert CliRunner().invoke(cli, ["experiment", "report", "--results", str(cut / "scale.json"),
                                    "--out", str(page)]).exit_code == 0
    text = page.read_text()
    assert "INCOMPLETE GRID: 2 of" in text and text.count("**not judged yet**") == 3 and "not run yet" in text  # + knee
