"""experiments/estimator.py at a small size (the full scale is docs/estimator.md): capframe's
estimator against the paper's on navigation, a person unlike the simulator, and one who
loses a capability half-way."""

from __future__ import annotations

import json
from pathlib import Path

import experiment_scripts
import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def small_navigation(tmp_path_factory):
    mod = experiment_scripts.load("estimator")
    out = tmp_path_factory.mktemp("estimator")
    mod.main(["navigation", "--out", str(out), "--workers", "2", "--trials", "2",
              "--episodes", "300", "--mismatch", "3"])
    return mod, out, json.loads((out / "estimator.json").read_text())


def test_mismatched_params_scale_every_probability():
    mod = experiment_scripts.load("estimator")
    from capframe.config import config_from_mapping

    cfg = config_from_mapping({"task": {"name": "navigation"}})
    assert mod.mismatched_params(cfg.task, 3) == {"door_open_p": 0.3, "slow_step_p": 0.15,
                                                  "refuse_p": 0.15}
    assert mod.scaled(0.7, 2) == pytest.approx(0.4) and mod.scaled(0.5, 4) == 1.0
    assert mod.scaled(0.95, 4) == pytest.approx(0.8)


def test_capframe_estimates_right_where_the_papers_loses_present_capabilities(
        small_navigation):
    _, out, res = small_navigation
    results = res["results"]
    assert set(results) == {"paper", "capframe", "mismatch-x3", "change-lose-fast"}
    for setting in ("capframe", "mismatch-x3", "change-lose-fast"):
        for agent in ("rlc", "rlc-kexp"):
            m = results[setting][agent]
            assert m["lowest_present"] == 1.0 and m["lowest_absent"] == 1.0, (setting, m)
    # the paper's: absent capabilities found, present ones lost in some runs
    paper = results["paper"]
    assert min(paper[a]["lowest_absent"] for a in paper) == 1.0
    assert min(paper[a]["lowest_present"] for a in paper) < 1.0
    # every setting shares the paper run's bank (the same policies and counts)
    for setting in ("capframe", "mismatch-x3"):
        manifest = json.loads((out / setting / "manifest.json").read_text())
        paper_bank = json.loads((out / "paper" / "manifest.json").read_text())["bank"]
        assert manifest["bank"]["greedy_returns"] == paper_bank["greedy_returns"]
        assert manifest["bank"]["outcome_counts"] == 1
    # the mismatched person really is another person, the changing one changes
    mm = json.loads((out / "mismatch-x3" / "manifest.json").read_text())["config"]
    assert mm["person"]["task"]["slow_step_p"] == pytest.approx(0.15)
    ch = json.loads((out / "change-lose-fast" / "manifest.json").read_text())["config"]
    assert ch["person"]["changes"] == [{"episode": 150, "lose": ["fast"]}]
    assert "| capframe | rlc |" in (out / "estimator.md").read_text()
