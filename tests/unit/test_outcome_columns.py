"""The outcome table computed with numpy (``OutcomeTable.columns``) is the table the loop
builds count by count: the same entries and columns in the same order, the same sums, and
the lock-step arrays and informativeness built from it are the same arrays."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from capframe import experiment as ex
from capframe.config import config_from_mapping
from capframe.outcomes import OutcomeCounts
from capframe_plugins.evidence.outcome_table import OutcomeTable
from .test_lockstep import SMALL, _toml
from .test_lockstep_validity import _config as hunt_config


@pytest.fixture(scope="module")
def bank():
    cfg = config_from_mapping(_toml(SMALL))
    return cfg, ex.pretrain(cfg, workers=1)


def _by_adding(counts, n_actions, reward):
    table = OutcomeTable(counts.n_combinations, n_actions, "state-reward" if reward else "state")
    for (c, s, a, s2, r, t), n in sorted(counts.counts.items()):
        table.add(c, s * n_actions + a, table.key(s2, r, t), float(n))
    return table.freeze()


@pytest.mark.parametrize("reward", [True, False])
def test_the_numpy_table_is_the_added_one_in_order(bank, reward):
    _, b = bank
    fast = OutcomeTable.from_counts(b.outcomes, b.n_actions, reward)
    assert fast.columns is not None
    slow = _by_adding(b.outcomes, b.n_actions, reward)
    assert list(fast.entries) == list(slow.entries)  # (s, a) as first seen
    for sa, (cols, totals, pooled) in slow.entries.items():
        f_cols, f_totals, f_pooled = fast.entries[sa]
        assert list(f_cols.items()) == list(cols.items())  # outcomes as first seen
        assert (f_totals, f_pooled) == (totals, pooled)
        assert all(type(x) is type(y) for k in cols for x, y in zip(k, next(iter(f_cols))))


def test_sorted_arrays_are_the_sorted_items_and_follow_changes(bank):
    _, b = bank
    counts = OutcomeCounts(b.outcomes.n_combinations).merge(b.outcomes)
    items = sorted(counts.counts.items())
    keys, rewards, n = counts.sorted_arrays()
    assert keys.tolist() == [[c, s, a, s2, int(t)] for (c, s, a, s2, _, t), _ in items]
    assert rewards.tolist() == [k[4] for k, _ in items]
    assert n.tolist() == [v for _, v in items]
    counts.record(0, 0, 0, 0, -7.5, True)
    assert (-7.5 in counts.sorted_arrays()[1].tolist())
    again = OutcomeCounts.from_arrays(counts.arrays())
    assert again.counts == counts.counts
    assert all(np.array_equal(x, y) for x, y in zip(again.sorted_arrays(), counts.sorted_arrays()))


def test_the_lock_step_arrays_and_informativeness_from_columns():
    cfg = hunt_config()  # counts, not a declared model as navigation's
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ex, "bank_quality", lambda *args, **kwargs: {})
        b = ex.pretrain(cfg, workers=1)
    person = ex.make_person(cfg, 1)
    src = ex.make_session(cfg, person, b).sources[0]
    assert src.table.columns is not None
    n_states = person.n_discrete_states
    fast = src.batched(2, n_states=n_states)
    slow_src = copy.copy(src)
    slow_src.table = copy.copy(src.table)
    slow_src.table.entries = src.table.entries  # built from the columns, then the loops'
    slow_src.table.columns, slow_src._info = None, {}
    slow = slow_src.batched(2, n_states=n_states)
    for name in ("codes", "counts", "pools", "totals", "has", "novel_pool", "rewards"):
        a, s = getattr(fast, name), getattr(slow, name)
        assert a.dtype == s.dtype and np.array_equal(a, s), name
    assert fast.n_codes == slow.n_codes
    assert np.array_equal(fast.informativeness_table(), slow.informativeness_table())
    assert fast.informativeness_table().max() > 0.0


def test_counts_merged_from_rows_are_the_dicts_merged(bank):
    _, b = bank
    items = list(b.outcomes.counts.items())
    rng = np.random.default_rng(4)
    parts = []
    for lo, hi in ((0, len(items) // 2), (len(items) // 3, len(items))):  # overlapping keys
        chosen = items[lo:hi]
        keys = np.array([(c, s, a, s2, int(t)) for (c, s, a, s2, _, t), _ in chosen], np.int64)
        rewards = np.array([k[4] for k, _ in chosen])
        n = rng.integers(1, 9, len(chosen))
        parts.append(OutcomeCounts.from_rows(b.outcomes.n_combinations, keys, rewards, n))
    by_dict = OutcomeCounts(b.outcomes.n_combinations)
    for p in parts:
        by_dict.merge(OutcomeCounts.from_rows(p.n_combinations, *p._rows))
    merged = OutcomeCounts.merged(b.outcomes.n_combinations, parts)
    assert (len(merged), merged.total) == (len(by_dict), by_dict.total)
    assert all(np.array_equal(x, y) for x, y in zip(merged.sorted_arrays(),
                                                     by_dict.sorted_arrays()))
    assert merged.counts == by_dict.counts
    assert list(parts[0].counts) == [k for k, _ in items[:len(items) // 2]]  # rows' order
