"""The plugin guide's example task works as written: registered in-process, it passes the
conformance kit and runs a small experiment by name."""

from __future__ import annotations

import re
import sys
import types
from pathlib import Path

import pytest

from capframe.config import config_from_mapping
from capframe.experiment import run_experiment
from capframe.plugins import build_registry
from capframe.testing import check_task

GUIDE = Path(__file__).resolve().parents[2] / "docs" / "plugins.md"


def _guide_block(index: int, name: str):
    """The guide's ``index``-th python block as an importable module (so instances pickle)."""
    code = re.findall(r"```python\n(.*?)```", GUIDE.read_text(), re.DOTALL)[index]
    mod = types.ModuleType(name)
    sys.modules[name] = mod
    exec(compile(code, str(GUIDE), "exec"), mod.__dict__)
    return mod


@pytest.fixture(scope="module")
def guide_module():
    yield _guide_block(0, "guide_doorbell")
    del sys.modules["guide_doorbell"]


@pytest.fixture(scope="module")
def guide_source():
    yield _guide_block(1, "guide_head_turn")
    del sys.modules["guide_head_turn"]


def test_guide_task_registers_and_passes_the_kit(guide_module):
    reg = build_registry(extra_plugins=[guide_module])
    spec = reg.get("task", "doorbell")
    assert "in-process plugin" in spec.provider
    passed = check_task(spec)
    assert len(passed) >= 6


def test_guide_task_runs_an_experiment(guide_module, tmp_path, monkeypatch):
    reg = build_registry(extra_plugins=[guide_module])
    from capframe import plugins

    monkeypatch.setattr(plugins, "_cached", reg)
    cfg = config_from_mapping({
        "seed": 3,
        "experiment": {"trials": 2, "episodes": 20, "agents": ["rl", "rlc"], "workers": 1},
        "task": {"name": "doorbell", "max_steps": 10},
        "pretrain": {"episodes": 200},
    }, registry=reg)
    summary = run_experiment(cfg, tmp_path / "out", workers=1, plots=False, log=lambda m: None)
    rows = (tmp_path / "out" / "returns.csv").read_text().splitlines()
    assert rows[0] == "agent,trial,combination,episode,return"
    assert len(rows) - 1 == 2 * 2 * 2 * 20  # agents x trials x combinations x episodes
    est = summary["agents"]["rlc"]["estimates"]
    # a person who cannot hear: the robot learns to wave, and the estimate of `hear` drops
    assert est["final_correct_by_capability"]["hear=0"] >= 0.5


def test_guide_evidence_source_passes_the_kit_and_reads_the_cues(guide_module, guide_source,
                                                                 tmp_path, monkeypatch):
    import csv

    from capframe.experiment import pretrain
    from capframe.testing import check_evidence_source

    reg = build_registry(extra_plugins=[guide_module, guide_source])
    from capframe import plugins

    monkeypatch.setattr(plugins, "_cached", reg)
    base = {"seed": 3, "task": {"name": "doorbell", "max_steps": 10},
            "pretrain": {"episodes": 200}}
    bank = pretrain(config_from_mapping(base, registry=reg), workers=1)
    assert len(check_evidence_source(reg.get("evidence", "head-turn"),
                                     reg.get("task", "doorbell"), bank)) == 3
    cfg = config_from_mapping({
        # the all-capable start rings first, so both persons show whether they turn
        **base, "experiment": {"trials": 2, "episodes": 20, "agents": ["rlc"], "workers": 1,
                               "record_contributions": True, "init": "all-capable"},
        "evidence": [{"name": "policy"}, {"name": "head-turn", "reliability": 0.8}],
    }, registry=reg)
    run_experiment(cfg, tmp_path / "out", workers=1, plots=False, log=lambda m: None)
    with open(tmp_path / "out" / "contributions.csv", newline="") as f:
        rows = list(csv.reader(f))[1:]
    turns = [(r[2], float(r[7]) - float(r[6])) for r in rows if r[4] == "head-turn"]
    assert turns
    # each ring the person answers (or ignores) moves `hear` their way
    assert sum(d for c, d in turns if c == "hear") > 0
    assert sum(d for c, d in turns if c == "none") < 0
