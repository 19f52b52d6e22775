"""The navigation task's declared model (``transition_model``) against its simulator, and
value iteration (``capframe.planning``) on it: the exact ``Q*`` that docs/results/dqn.md
measures the learned banks against."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
from capframe_plugins.tasks.navigation import N_DIST, NavigationParams, NavigationTask

from capframe.planning import TabularModel, exact_tables, value_iteration

GAMMA = 0.95  # paper Fig. 2b


def _place(task: NavigationTask, s: int) -> None:
    """Put the simulator in state index ``s`` (true distance = bucket, noise-free reading)."""
    task.door_bits, task.distance, task.cell = s % 4, (s // 4) % N_DIST, s // (4 * N_DIST)
    task._u = 0.5  # the noise uniform: no noise
    task.t = 0


@pytest.fixture(scope="module")
def models():
    return [NavigationTask(capabilities=c).transition_model() for c in range(4)]


def test_rows_are_distributions_and_the_goal_ends_the_episode(models):
    task = NavigationTask(capabilities=0)
    for m in models:
        total = m.probs.sum(axis=2)
        assert np.all(m.probs >= 0)
        assert np.all(total <= 1 + 1e-12)
        ends = total < 1 - 1e-12
        # exactly the steps that reach (or stay at) the goal end the episode, with probability 1
        for s, a in zip(*np.nonzero(ends)):
            assert total[s, a] == pytest.approx(0.0, abs=1e-12)
            cell = s // (4 * N_DIST)
            reached = cell if a == 8 else task._moves[cell][s % 4][a][0]
            assert reached == task._goal
    assert "1.5e-23" in models[0].note  # P(|noise| >= 0.5) at sigma = 0.05


@pytest.mark.parametrize("combo", range(4))
def test_model_matches_the_simulator(models, combo):
    """From sampled states and actions, the simulator's next states and mean reward agree
    with the model within 4 standard errors (1,500 steps each)."""
    task = NavigationTask(capabilities=combo)
    task.reset_index(seed=combo)
    model = models[combo]
    rng = np.random.default_rng(combo)
    # states next to the doors and at distance 1 (where the person's rules act), and others
    door_cells = [5 * 7 + 1, 5 * 7 + 3, 0 * 7 + 3, 0 * 7 + 5]
    states = [(c * N_DIST + d) * 4 + b for c in door_cells for d in (0, 1) for b in (0, 3)]
    states += rng.choice(task.n_discrete_states, 12, replace=False).tolist()
    n = 1500
    for s in states:
        for a in (0, 4, 5, 8):
            got, rewards = Counter(), []
            for _ in range(n):
                _place(task, s)
                s2, r, term, _trunc = task.step_index(a)
                got["end" if term else s2] += 1
                rewards.append(r)
            want = {int(k): p for k, p in enumerate(model.probs[s, a]) if p > 0}
            end = 1.0 - sum(want.values())
            if end > 1e-12:
                want["end"] = end
            assert set(got) <= set(want), (s, a, set(got) - set(want))
            for k, p in want.items():
                se = math.sqrt(p * (1 - p) / n) + 1e-9
                assert abs(got[k] / n - p) <= 4 * se + 1e-9, (s, a, k, got[k] / n, p)
            r_sd = np.std(rewards) / math.sqrt(n) + 1e-9
            assert abs(np.mean(rewards) - model.rewards[s, a]) <= 4 * r_sd + 1e-9


def test_value_iteration_is_the_bellman_fixed_point(models):
    q = value_iteration(models[3], GAMMA)
    m = models[3]
    n, a, _ = m.probs.shape
    backup = m.rewards + GAMMA * (m.probs.reshape(n * a, n) @ q.max(axis=1)).reshape(n, a)
    assert np.abs(backup - q).max() < 1e-8


def test_each_capability_raises_the_optimal_value_at_the_start():
    """The map's design claim (module docstring), now exactly: V*(start) rises with fast,
    with open, and with both, doors closed."""
    task = NavigationTask()
    q = exact_tables(lambda c: NavigationTask(capabilities=c), task.capability_space, GAMMA)
    start = ((5 * 7 + 0) * N_DIST + 0) * 4
    v = q[:, start].max(axis=1)
    none, fast, opn, both = v
    assert none < fast < both and none < opn < both
    # without open the robot never asks for the door in the exact policy of none
    assert q[0, start].argmax() != 8


def test_greedy_exact_policy_earns_its_value():
    """The exact policy's discounted return, simulated (with the time limit and the
    perceived-distance noise), is its value at the start within 4 standard errors."""
    task = NavigationTask(capabilities=3, params=NavigationParams(door_open_p=0.0))
    q = value_iteration(task.transition_model(), GAMMA)
    returns = []
    for ep in range(400):
        s = task.reset_index(seed=ep) if ep == 0 else task.reset_index()
        g, disc = 0.0, 1.0
        while True:
            s, r, term, trunc = task.step_index(int(q[s].argmax()))
            g += disc * r
            disc *= GAMMA
            if term or trunc:
                break
        returns.append(g)
    start = ((5 * 7 + 0) * N_DIST + 0) * 4
    se = np.std(returns) / math.sqrt(len(returns))
    assert abs(np.mean(returns) - q[start].max()) <= 4 * se + 1e-6


def test_bad_models_and_tasks_are_refused():
    with pytest.raises(ValueError, match="fixed person"):
        NavigationTask().transition_model()
    with pytest.raises(ValueError, match=r"\(n, A, n\)"):
        TabularModel(np.zeros((3, 2, 4)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="sum to at most 1"):
        TabularModel(np.full((2, 1, 2), 0.8), np.zeros((2, 1)))
    with pytest.raises(ValueError, match="gamma"):
        value_iteration(TabularModel(np.zeros((1, 1, 1)), np.zeros((1, 1))), 1.0)
