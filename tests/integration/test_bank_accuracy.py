"""experiments/bank_accuracy.py at a small size: the exact bank it writes holds value
iteration's tables and measures as error-free against itself; a briefly trained bank does
not; the dL figure is the policy source's likelihood ratio."""

from __future__ import annotations

import json
from pathlib import Path

import experiment_scripts
import numpy as np
import pytest
from capframe_plugins.tasks.navigation import NavigationTask

from capframe.config import load_config
from capframe.experiment import load_bank, pretrain
from capframe.planning import value_iteration

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    cfg = load_config(REPO / "configs" / "navigation-paper.toml", overrides={
        "pretrain.episodes": 30, "experiment.trials": 1, "experiment.episodes": 6})
    tmp = tmp_path_factory.mktemp("accuracy")
    pretrain(cfg, workers=1).save(tmp / "bank.npz")
    return cfg, tmp


def test_exact_bank_and_accuracy_figures(small, capsys):
    acc = experiment_scripts.load("bank_accuracy")
    trace = experiment_scripts.load("dqn_fast_trace")
    cfg, tmp = small
    acc.main([str(REPO / "configs" / "navigation-paper.toml"), str(tmp / "bank.npz"),
              "--write-exact", str(tmp / "exact.npz")])
    exact_bank = load_bank(cfg, tmp / "exact.npz")  # loads as a tabular-q bank of cfg
    q3 = value_iteration(NavigationTask(capabilities=3).transition_model(), 0.95)
    np.testing.assert_allclose(exact_bank.policies[3].table, q3)
    trained = load_bank(cfg, tmp / "bank.npz")
    np.testing.assert_array_equal(exact_bank.random_policy.table, trained.random_policy.table)

    runs = trace.trace(cfg, trained, "fast", 1)
    pairs = acc.traced_pairs(runs, 30)
    exact = acc.exact_q(cfg)
    ev = cfg.evidence[0].params
    self_check = acc.accuracy(exact, exact, pairs, 0, ev)
    assert self_check["abs_error"] == 0 == self_check["centred_error"]
    assert self_check["dL_per_pair"] == self_check["dL_per_pair_exact"]
    got = acc.accuracy(trained.values(list(range(504))), exact, pairs, 0, ev)
    assert got["pairs"] == len(pairs[0]) > 0 and got["centred_error"] > 0.1
    # dL is the per-pair mean of the batches' L[with fast] - L[without] under the bank
    total = sum(b["L"][r["combination"]] - b["L"][r["combination"] & ~1]
                for r in runs for b in r["batches"][:30])
    assert got["dL_per_pair"] == pytest.approx(total / got["pairs"], rel=1e-9)
    assert got["dL_per_pair_exact"] == self_check["dL_per_pair_exact"]

    path = tmp / "trace.json"
    path.write_text(json.dumps(runs))
    capsys.readouterr()
    acc.main([str(REPO / "configs" / "navigation-paper.toml"), str(tmp / "bank.npz"), str(path)])
    printed = json.loads(capsys.readouterr().out)
    assert printed["pairs"] == got["pairs"]
    assert printed["dL_per_pair"] == round(got["dL_per_pair"], 4)


def test_exact_bank_needs_a_tabular_config(small, tmp_path):
    acc = experiment_scripts.load("bank_accuracy")
    _cfg, tmp = small
    with pytest.raises(SystemExit):
        acc.main([str(REPO / "configs" / "navigation-dqn-paper.toml"), str(tmp / "bank.npz"),
                  "--write-exact", str(tmp_path / "x.npz")])
