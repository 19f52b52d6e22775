"""Tabular Q-learning: learning a trivial task, the exact update, masks and checkpoints."""

from __future__ import annotations

import functools
import random

import numpy as np
import pytest

import capframe
from capframe.agent import PretrainParams, greedy_return, pretrain_policy
from capframe.errors import CheckpointError
from capframe.testing import ChainTask
from capframe_plugins.learners.tabular_q import TabularQ, TabularQParams

LEFT, RIGHT = 0, 1


# states 0..4 in a row; start at 0; reward 1 on reaching 4 (terminal), 0 otherwise;
# `left` at 0 stays at 0; time limit `max_steps` (truncated)
Chain = functools.partial(ChainTask, n=5, max_steps=20)


def analytic_q(gamma):
    """Optimal Q of the chain: Q(s, right) = gamma^(3-s); Q(s, left) = gamma * V(max(s-1, 0))."""
    v = [gamma ** (3 - s) for s in range(4)]
    q = np.zeros((5, 2))
    for s in range(4):
        q[s, RIGHT] = v[s]
        q[s, LEFT] = gamma * v[max(s - 1, 0)]
    return q


def test_q_learning_solves_the_chain():
    task = Chain()
    task.reset_index(seed=0)
    gamma = 0.9
    lr = TabularQ(5, 2, TabularQParams(alpha=0.5, gamma=gamma))
    pretrain_policy(task, lr, PretrainParams(epsilon_start=1.0, epsilon_end=0.3), 2000,
                    random.Random(0))
    for s in range(4):
        assert lr.greedy_action(s) == RIGHT
    np.testing.assert_allclose(lr.table[:4], analytic_q(gamma)[:4], atol=1e-3)
    assert lr.table[4].tolist() == [0.0, 0.0]  # terminal state never updated
    assert greedy_return(Chain(), lr, 5, seed=1) == 1.0


def test_untrained_ties_go_to_the_lowest_index():
    lr = TabularQ(5, 2)
    assert lr.greedy_action(0) == LEFT
    assert greedy_return(Chain(max_steps=7), lr, 2, seed=0) == 0.0  # left forever: truncated


def test_params_defaults_and_validation():
    p = TabularQParams()
    assert (p.alpha, p.gamma, p.initial_value) == (0.1, 0.95, 0.0)
    with pytest.raises(ValueError, match="alpha"):
        TabularQParams(alpha=1.5)
    with pytest.raises(ValueError, match="gamma"):
        TabularQParams(gamma=-0.1)
    with pytest.raises(ValueError):
        TabularQ(0, 2)
    lr = TabularQ(3, 4, TabularQParams(initial_value=2.5))
    assert lr.table.shape == (3, 4) and np.all(lr.table == 2.5)


def _learner(alpha=0.5, gamma=0.9):
    lr = TabularQ(3, 3, TabularQParams(alpha=alpha, gamma=gamma))
    lr.load_state_dict({"q": np.array([[1.0, 2.0, 3.0],
                                       [4.0, -1.0, 10.0],
                                       [0.0, 0.0, 0.0]])})
    return lr


def test_update_bootstraps_from_the_max_of_the_next_state():
    lr = _learner()
    lr.update(0, 1, 1.0, 1, False, False)
    # target = 1 + 0.9 * 10 = 10; Q = 2 + 0.5 * (10 - 2) = 6
    assert lr.table[0, 1] == pytest.approx(6.0)
    others = lr.table
    others[0, 1] = 2.0
    assert np.array_equal(others, _learner().table)  # nothing else changed


def test_terminated_stops_bootstrapping():
    lr = _learner()
    lr.update(0, 1, 1.0, 1, True, False)
    # target = 1; Q = 2 + 0.5 * (1 - 2) = 1.5
    assert lr.table[0, 1] == pytest.approx(1.5)


def test_truncated_still_bootstraps():
    lr = _learner()
    lr.update(0, 1, 1.0, 1, False, True)
    assert lr.table[0, 1] == pytest.approx(6.0)
    lr2 = _learner()
    lr2.update(0, 1, 1.0, 1, True, True)  # terminated wins over truncated
    assert lr2.table[0, 1] == pytest.approx(1.5)


def test_next_enabled_restricts_the_bootstrap_max():
    lr = _learner()
    lr.update(0, 1, 1.0, 1, False, False, next_enabled=[0, 1])
    # max over {4, -1} = 4: target = 1 + 3.6 = 4.6; Q = 2 + 0.5 * 2.6 = 3.3
    assert lr.table[0, 1] == pytest.approx(3.3)
    lr = _learner()
    lr.update(0, 1, 1.0, 1, False, False, next_enabled=[1])
    # max = -1: target = 0.1; Q = 2 + 0.5 * (0.1 - 2) = 1.05
    assert lr.table[0, 1] == pytest.approx(1.05)
    lr = _learner()
    lr.update(0, 1, 1.0, 1, False, False, next_enabled=[0, 1, 2])
    assert lr.table[0, 1] == pytest.approx(6.0)


def test_alpha_and_gamma_enter_the_update():
    lr = _learner(alpha=0.1, gamma=0.5)
    lr.update(1, 0, -2.0, 0, False, False)
    # target = -2 + 0.5 * 3 = -0.5; Q = 4 + 0.1 * (-0.5 - 4) = 3.55
    assert lr.table[1, 0] == pytest.approx(3.55)
    lr = _learner(alpha=1.0, gamma=0.0)
    lr.update(1, 0, 7.0, 0, False, False)
    assert lr.table[1, 0] == pytest.approx(7.0)


def test_greedy_action_respects_enabled():
    lr = _learner()
    assert lr.greedy_action(0) == 2
    assert lr.greedy_action(0, [0, 1]) == 1
    assert lr.greedy_action(0, [0]) == 0
    assert lr.greedy_action(1, [1]) == 1  # the only enabled action even if worst
    assert lr.greedy_action(1, [1, 0]) == 0
    assert lr.greedy_action(2) == 0  # ties: lowest index
    assert lr.greedy_action(2, [2, 1]) in (1, 2)


def test_action_values_and_batch():
    lr = _learner()
    v = lr.action_values(1)
    assert v.dtype == np.float64 and v.tolist() == [4.0, -1.0, 10.0]
    b = lr.batch_action_values([1, 0, 1])
    assert b.shape == (3, 3)
    assert b[0].tolist() == b[2].tolist() == [4.0, -1.0, 10.0]
    assert b[1].tolist() == [1.0, 2.0, 3.0]


def test_state_dict_round_trip_and_is_a_copy():
    lr = _learner()
    state = lr.state_dict()
    assert set(state) == {"q", "visits"} and state["q"].shape == (3, 3)
    assert state["q"].dtype == np.float64
    assert state["visits"].shape == (3,) and state["visits"].dtype == np.int64
    state["q"][0, 0] = 99.0
    assert lr.table[0, 0] == 1.0  # the dict is a copy
    other = TabularQ(3, 3)
    other.load_state_dict(lr.state_dict())
    assert np.array_equal(other.table, lr.table)
    assert other.visits == lr.visits
    other.update(0, 0, 5.0, 0, True, False)
    assert lr.table[0, 0] == 1.0  # independent after loading
    assert other.visits[0] == lr.visits[0] + 1  # each update in a state is counted


def test_visit_counts_survive_copy_and_a_wrong_shape_is_refused():
    lr = TabularQ(3, 2)
    for _ in range(4):
        lr.update(1, 0, 1.0, 2, False, False)
    assert lr.visits == [0, 4, 0]
    assert lr.copy().visits == [0, 4, 0]
    with pytest.raises(CheckpointError, match=r"saved \(2,\), expected \(3,\)"):
        TabularQ(3, 2).load_state_dict({"q": lr.table, "visits": np.zeros(2, np.int64)})


def test_load_state_dict_shape_mismatch_names_both_shapes():
    lr = TabularQ(3, 3)
    with pytest.raises(CheckpointError) as exc:
        lr.load_state_dict({"q": np.zeros((4, 3))})
    msg = str(exc.value)
    assert "(4, 3)" in msg and "(3, 3)" in msg
    assert msg.index("(4, 3)") < msg.index("(3, 3)")  # saved, then expected
    assert "saved" in msg and "expected" in msg
    assert isinstance(exc.value, capframe.CapframeError)


def test_load_state_dict_rejects_missing_and_non_finite():
    lr = TabularQ(2, 2)
    with pytest.raises(CheckpointError, match="'q'"):
        lr.load_state_dict({"w": np.zeros((2, 2))})
    with pytest.raises(CheckpointError, match="non-finite"):
        lr.load_state_dict({"q": np.array([[0.0, np.nan], [0.0, 0.0]])})
    assert np.all(lr.table == 0.0)  # a refused load changes nothing


def test_copy_is_independent():
    lr = _learner()
    c = lr.copy()
    assert np.array_equal(c.table, lr.table) and c.params == lr.params
    c.update(0, 0, 100.0, 0, True, False)
    assert lr.table[0, 0] == 1.0 and c.table[0, 0] != 1.0


def test_save_and_load_file_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    lr = TabularQ(50, 9)
    lr.load_state_dict({"q": rng.normal(size=(50, 9))})  # perturbed weights
    path = tmp_path / "q.npz"
    lr.save(path)
    assert path.is_file() and (tmp_path / "q.npz.json").is_file()
    fresh = TabularQ(50, 9)
    fresh.load(path)
    assert np.array_equal(fresh.table, lr.table)
    masks = [None, [0, 1, 2, 3], [8], [4, 5, 6, 7, 8]]
    for s in range(50):
        for m in masks:
            assert fresh.greedy_action(s, m) == lr.greedy_action(s, m)
    actions = [lr.greedy_action(s) for s in range(50)]
    assert len(set(actions)) > 3  # the perturbation makes the comparison meaningful


def test_load_file_into_wrong_shape_raises(tmp_path):
    lr = TabularQ(5, 2)
    lr.save(tmp_path / "q.npz")
    with pytest.raises(CheckpointError, match=r"saved \(5, 2\), expected \(6, 2\)"):
        TabularQ(6, 2).load(tmp_path / "q.npz")


def test_load_altered_file_raises(tmp_path):
    lr = TabularQ(5, 2)
    path = tmp_path / "q.npz"
    lr.save(path)
    data = bytearray(path.read_bytes())
    data[-10] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="checksum"):
        TabularQ(5, 2).load(path)


def test_registered_factory_sizes_the_table_from_the_task():
    reg = capframe.get_registry()
    spec = reg.get("learner", "tabular-q")
    task = reg.get("task", "navigation").factory(reg.get("task", "navigation").params())
    lr = spec.factory(spec.params(), task=task)
    assert isinstance(lr, TabularQ)
    assert lr.table.shape == (504, 9)
    assert lr.params == TabularQParams()
