"""experiments/dqn_fast_trace.py at a small size: tracing leaves the run as ``capframe run``
makes it, each batch's L is the sum of its pairs' log-probabilities, and the learner options
(frozen, online parameters) do what they say."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

import experiment_scripts

from capframe.config import load_config
from capframe.experiment import load_bank, pretrain, run_job

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    cfg = load_config(REPO / "configs" / "navigation-dqn-paper.toml", overrides={
        "learner.hidden": [16], "learner.learning_starts": 50, "pretrain.episodes": 20,
        "experiment.trials": 1, "experiment.episodes": 8})
    path = tmp_path_factory.mktemp("trace") / "bank.npz"
    pretrain(cfg, workers=1).save(path)
    return cfg, path


def test_tracing_leaves_the_run_unchanged_and_batches_add_up(small):
    from capframe_plugins.evidence.policy import PolicyEvidence

    mod = experiment_scripts.load("dqn_fast_trace")
    cfg, path = small
    bank = load_bank(cfg, path)
    original = PolicyEvidence.log_likelihood
    runs = mod.trace(cfg, bank, "fast", 1)
    assert PolicyEvidence.log_likelihood is original and "initial_policy" not in vars(bank)
    fast = [c for c in range(4) if c & 1]
    assert sorted({r["combination"] for r in runs}) == fast
    for r in runs:
        plain = run_job(cfg, load_bank(cfg, path), r["trial"], r["combination"])
        assert r["estimates"] == plain[r["agent"]][1]
        assert len(r["batches"]) == len(r["estimates"]) - 1 > 0
        for b in r["batches"]:
            np.testing.assert_allclose(np.sum(b["log_pi"], axis=1), b["L"], rtol=1e-9)
    summary = mod.summarise(runs, 0, cfg.agent.threshold, 10)
    for agent in ("rlc", "rlc-kexp"):
        rows = [r for r in runs if r["agent"] == agent]
        kept = sum(r["estimates"][-1][1][0] >= 0.5 for r in rows)
        assert summary[agent]["kept"] == f"{kept}/{len(rows)}"


def test_the_online_options_change_only_the_online_learner(small):
    mod = experiment_scripts.load("dqn_fast_trace")
    cfg, path = small
    bank = load_bank(cfg, path)
    # loaded_learning_starts 32: the copy trains within the first batches; 10**9: never
    soon = mod.trace(cfg, bank, "fast", 1)
    never = mod.trace(cfg, bank, "fast", 1, online={"loaded_learning_starts": 10 ** 9})
    frozen = mod.trace(cfg, bank, "fast", 1, frozen=True)
    assert all(b["trained"] for r in soon for b in r["batches"][3:])
    assert not any(b["trained"] for r in never for b in r["batches"])
    # a learner that never takes a gradient step acts as one that never updates
    for a, b in zip(never, frozen, strict=True):
        assert a["estimates"] == b["estimates"]
    assert any(a["estimates"] != b["estimates"] for a, b in zip(soon, never))


def test_advice_unlearned_withholds_exactly_the_advice_steps(small):
    mod = experiment_scripts.load("dqn_fast_trace")
    cfg, path = small
    plain = mod.trace(cfg, load_bank(cfg, path), "fast", 1)
    unlearned = mod.trace(cfg, load_bank(cfg, path), "fast", 1, advice_unlearned=True)
    for a, b in zip(plain, unlearned, strict=True):
        assert a["learned"] == a["steps"]  # normally every transition reaches the learner
        assert b["learned"] == b["steps"] - b["advice"]
        assert [x["advice"] for x in b["batches"]] == sorted(x["advice"] for x in b["batches"])
        if a["agent"] == "rlc":  # no advice: the option changes nothing
            assert a["advice"] == b["advice"] == 0 and a["estimates"] == b["estimates"]
        else:
            assert b["advice"] > 0
