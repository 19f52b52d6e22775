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


@pytest.fixture(scope="module")
def guide_module():
    text = GUIDE.read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    mod = types.ModuleType("guide_doorbell")
    sys.modules["guide_doorbell"] = mod  # importable, so instances pickle
    exec(compile(code, str(GUIDE), "exec"), mod.__dict__)
    yield mod
    del sys.modules["guide_doorbell"]


def test_guide_task_registers_and_passes_the_kit(guide_module):
    reg = build_registry(extra_plugins=[guide_module])
    spec = reg.get("task", "doorbell")
    assert "in-process plugin" in spec.provider
    passed = check_task(spec)
    assert len(passed) >= 6


def test_guide_task_runs_an_experiment(guide_module, tmp_path, monkeypatch):
    reg = build_registry(extra_plugins=[guide_module])
    import capframe.plugins as plugins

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
