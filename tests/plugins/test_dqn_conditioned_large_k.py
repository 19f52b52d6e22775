"""``dqn-conditioned`` beyond k = 6 (plugins/learners/dqn/slots.py): no table of size
``2**k``, views for combinations pre-training never met, the record of the ones it met, and
experiments/dqn_unseen.py's split of persons into seen and unseen."""

from __future__ import annotations

import random
import tracemalloc
from types import SimpleNamespace

import experiment_scripts
import numpy as np
import pytest

pytest.importorskip("torch")

import capframe_plugins.learners.dqn.bank as B  # noqa: E402
from capframe_plugins.learners.dqn import ConditionedView  # noqa: E402
from capframe_plugins.learners.dqn.slots import (  # noqa: E402
    SEEN_IN_META,
    code_rows,
    combination_code,
)

from capframe.config import config_from_mapping  # noqa: E402
from capframe.errors import ConfigError  # noqa: E402
from capframe.experiment import load_bank, pretrain  # noqa: E402


def errands_cfg(k: int, episodes: int, evidence=({"name": "outcome"},), **pretrain_extra):
    return config_from_mapping({
        "seed": 3, "task": {"name": "errands", "n_capabilities": k},
        "learner": {"name": "dqn-conditioned", "hidden": [16], "learning_starts": 40},
        "pretrain": {"episodes": 1, "random_episodes": episodes, **pretrain_extra},
        "capability_model": {"name": "factored" if k > 12 else "joint"},
        "evidence": list(evidence), "experiment": {"persons": 2}})


def _no_tables(monkeypatch):
    def refuse(*a, **kw):
        raise AssertionError("a table over every code was built")

    monkeypatch.setattr(B, "condition_codes", refuse)


@pytest.fixture(scope="module")
def bank24():
    """A bank at k = 24 from 40 episodes, built with ``condition_codes`` refusing, and the
    peak of numpy/Python allocations while it was built."""
    cfg = errands_cfg(24, 40)
    with pytest.MonkeyPatch.context() as mp:
        _no_tables(mp)
        pretrain(cfg, workers=1)  # warm: imports and first allocations out of the measure
        tracemalloc.start()
        try:
            bank = pretrain(cfg, workers=1)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
    return cfg, bank, peak


def test_the_code_of_a_combination_is_its_row_of_the_table():
    for k in (1, 3, 5):
        table = B.condition_codes(k)
        for c in range(2 ** k):
            np.testing.assert_array_equal(combination_code(c, k), table[c])
    assert combination_code(2 ** 24 - 1, 24).tolist() == [1.0] * 24
    assert combination_code(1 << 23, 24).tolist() == [-1.0] * 23 + [1.0]
    feats = np.arange(6, dtype=np.float32).reshape(3, 2)
    rows = code_rows(feats, combination_code(2, 2))
    assert rows.dtype == np.float32 and rows.tolist() == [[0, 1, -1, 1], [2, 3, -1, 1],
                                                          [4, 5, -1, 1]]


def test_the_patch_sees_a_table_of_every_code(monkeypatch):
    # the guard of the next test is live: at k = 6 the bank does build that table
    _no_tables(monkeypatch)
    cfg = errands_cfg(6, 5)
    with pytest.raises(AssertionError, match="table over every code"):
        B.conditioned_master(cfg.learner.params, cfg.task.spec.factory(cfg.task.params))


def test_a_bank_at_k_24_builds_without_tables_of_2_to_the_k(bank24, tmp_path):
    cfg, bank, peak = bank24
    assert peak < 8 * 2 ** 20, peak  # one byte per combination would be 16 MiB
    n = 6 * 24 + 1
    assert bank.slotted and bank.master.features is None
    assert bank.master.n_states == 41 * n and len(bank.master.visits) == 41 * n
    assert bank.master._row_source._codes.shape == (41, 24)
    assert len(bank.policies) == 2 ** 24 and bank._views.keys() <= set(
        B.quality_persons(bank)) | {2 ** 24}
    # what pre-training told the network, bounded in the meta, whole in the file
    seen = bank.meta["pretrain_seen"]
    assert seen["episodes_told"] + seen["episodes_unknown"] == 40
    assert seen["distinct"] == len(bank.seen) == len(set(bank.seen)) > 20
    assert seen["first"] == bank.seen[:SEEN_IN_META] and seen["of"] == 2 ** 24
    assert bank.master._row_source.combinations == bank.seen
    assert set(bank.seen) <= {key[0] for key in bank.outcomes.counts}
    # every combination at once is refused, with the reason
    with pytest.raises(ValueError, match=r"2\*\*24 = 16,777,216 combinations"):
        bank.values([0])
    with pytest.raises(ValueError, match="one combination at a time"):
        _ = bank.visits
    with pytest.raises(ValueError, match="more than the 4096"):
        list(bank.policies)
    # a round trip keeps the slots, the record and the values
    bank.save(tmp_path / "bank.npz")
    back = load_bank(cfg, tmp_path / "bank.npz")
    assert back.slotted and back.seen == bank.seen
    for c in (bank.seen[0], 12345, 2 ** 24 - 1):
        np.testing.assert_array_equal(back.policy_of(c).batch_action_values(range(n)),
                                      bank.policy_of(c).batch_action_values(range(n)))


def _mlp(state: dict, x: np.ndarray) -> np.ndarray:
    j = 0
    while f"layer{j}.weight" in state:
        x = x @ state[f"layer{j}.weight"] + state[f"layer{j}.bias"]
        j += 1
        if f"layer{j}.weight" in state:
            x = np.maximum(x, 0.0)
    return x


def test_a_view_for_a_combination_pre_training_never_met_answers(bank24):
    bank = bank24[1]
    n, k = bank.n_states, 24
    rng = random.Random(0)
    unseen = next(c for c in iter(lambda: rng.randrange(2 ** k), None) if c not in bank.seen)
    view = bank.policies[unseen]
    assert isinstance(view, ConditionedView) and view.slot == unseen
    assert bank.policy_of(unseen) is view and view.visits == [0] * n
    got = view.batch_action_values(range(n))
    assert got.shape == (n, 25) and np.all(np.isfinite(got))
    # Q(s, c) of the one network, fed the code of the unseen combination
    feats = bank.master._row_source.base
    want = _mlp(bank.master.state_dict(), code_rows(feats, combination_code(unseen, k)))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    assert not np.allclose(got, bank.policies[unseen ^ 1].batch_action_values(range(n)))
    assert bank.greedy_action(unseen, 3) == int(np.argmax(got[3]))
    copy = bank.initial_policy(bank.space.combination_name(unseen))
    np.testing.assert_array_equal(copy.batch_action_values(range(n)), got)
    # a combination it met: its slot's visits
    met = bank.seen[0]
    slot = bank.master._row_source.slot_of(met, create=False)
    assert bank.policies[met].visits == bank.master.visits[slot * n:(slot + 1) * n]
    assert sum(bank.policies[met].visits) > 0
    with pytest.raises(IndexError):
        bank.policies[2 ** k]


def test_slots_train_the_network_the_table_of_every_code_trains(monkeypatch):
    """At k = 3 the slotted network (forced) learns what the table of every code learns:
    the index of a row changes, not its input, minibatch or target."""
    cfg = errands_cfg(3, 30)
    eager = pretrain(cfg, workers=1)
    monkeypatch.setattr(B, "EAGER_LIMIT", 4)
    slotted = pretrain(cfg, workers=1)
    assert slotted.slotted and not eager.slotted and slotted.seen == eager.seen
    assert slotted.master.n_states == (8 + 1) * 19 and eager.master.steps == \
        slotted.master.steps
    np.testing.assert_allclose(slotted.values(range(19)), eager.values(range(19)),
                               rtol=1e-6, atol=1e-6)
    table, full = slotted.meta["greedy_returns"], eager.meta["greedy_returns"]
    assert len(table) == B.QUALITY_PERSONS + 1 < len(full)  # a sample of the persons
    assert all(table[p] == {c: full[p][c] for c in table[p]} for p in table)


def test_the_builder_refuses_what_it_cannot_answer_at_large_k():
    policy = SimpleNamespace(enabled=True, name="policy",
                             spec=SimpleNamespace(params=SimpleNamespace(needs_every_policy=True)))
    outcome = SimpleNamespace(enabled=True, name="outcome", spec=SimpleNamespace(params=object))
    space = SimpleNamespace(n_combinations=2 ** 13, k=13)

    def cfg(evidence, random_episodes=100, episodes=1):
        return SimpleNamespace(evidence=evidence, pretrain=SimpleNamespace(
            random_episodes=random_episodes, episodes=episodes))

    problems = B.ConditionedBankBuilder.config_problems(cfg([outcome, policy]), space)
    assert len(problems) == 1 and "evidence[1] (policy)" in problems[0]
    assert B.ConditionedBankBuilder.config_problems(cfg([outcome]), space) == []
    small = SimpleNamespace(n_combinations=2 ** 12, k=12)
    assert B.ConditionedBankBuilder.config_problems(cfg([policy]), small) == []
    unbounded = B.ConditionedBankBuilder.config_problems(cfg([outcome], 0, 200), space)
    assert len(unbounded) == 1 and "random_episodes" in unbounded[0]
    with pytest.raises(ConfigError, match="random_episodes"):
        pretrain(errands_cfg(20, 0), workers=1)  # 2**20 episodes by default


def test_the_split_into_seen_and_unseen_persons():
    split = experiment_scripts.load("dqn_unseen").split_persons
    seen = list(range(0, 256, 2))
    told, unseen = split(seen, 256, 10, random.Random(1))
    assert len(told) == len(set(told)) == 10 and set(told) <= set(seen)
    assert len(unseen) == len(set(unseen)) == 10 and all(c % 2 for c in unseen)
    # fewer unseen than asked: all of them
    _, few = split(range(250), 256, 10, random.Random(1))
    assert sorted(few) == list(range(250, 256))
    # beyond enumeration: drawn, never a seen one
    draw = random.Random(2)
    big_seen = [draw.randrange(2 ** 24) for _ in range(50)]
    told, unseen = split(big_seen + [5], 2 ** 24, 30, random.Random(3))
    assert set(told) <= set(big_seen) | {5} and len(told) == 30
    assert len(set(unseen)) == 30 and not set(unseen) & (set(big_seen) | {5})
    rigged = random.Random(4)
    draws = iter([5, 5, 7, 9])
    rigged.randrange = lambda n: next(draws)  # a seen one drawn, twice
    assert split([5], 2 ** 20, 1, rigged)[1] == [7]


def test_the_unseen_experiment_runs_small(tmp_path, capsys):
    import json

    mod = experiment_scripts.load("dqn_unseen")
    mod.main(["--out", str(tmp_path), "--ks", "8", "--episodes", "60", "--persons", "3",
              "--eval", "2", "--hidden", "8"])
    (r,) = json.loads((tmp_path / "dqn_unseen.json").read_text())
    assert r["k"] == 8 and r["slotted"] and r["split_ok"] and 0 < r["seen"] <= 60
    assert r["master_states"] == (min(256, 60) + 1) * 49
    for group in ("seen", "unseen"):
        row = r["rows"][group]
        assert len(row["persons"]) == len(row["told"]) == len(row["optimal"]) == 3
        # value iteration's greedy policy is no worse than doing every errand alone
        assert min(row["optimal"]) >= 10 - 2 * 6 - 1e-9
    assert "| 8 | 60 |" in capsys.readouterr().out
