"""The ``errands`` task family (k capabilities as a parameter): the conformance kit at
several k, its transition model against its own simulation, the optimal policy it implies,
bad parameters, and a small experiment whose estimates end right."""

from __future__ import annotations

import functools
import json

import attrs
import gymnasium as gym
import numpy as np
import pytest

from capframe import testing
from capframe.config import config_from_mapping
from capframe.errors import ConfigError
from capframe.planning import value_iteration
from capframe_plugins.tasks.errands import CAPABILITIES, SPEC, ErrandsParams, ErrandsTask


def _with_k(k, params, capabilities=None):
    return ErrandsTask(capabilities, attrs.evolve(params, n_capabilities=k))


@pytest.mark.parametrize("k", [1, 3, 5])
def test_the_task_kit_passes_at_several_k(k):
    spec = attrs.evolve(SPEC, factory=functools.partial(_with_k, k))
    report = testing.check_task(spec, n_steps=500)
    assert "each declared capability changes the dynamics or the rewards" in report


@pytest.mark.parametrize("k", [1, 4, 16])
def test_declarations_follow_k(k):
    task = ErrandsTask(params=ErrandsParams(n_capabilities=k))
    assert task.capability_names == CAPABILITIES[:k]
    assert task.action_space.n == k + 1 and task.action_requirements[0] == ()
    assert all(task.action_requirements[1 + j] == (c,) for j, c in enumerate(CAPABILITIES[:k]))
    assert task.capability_space.n_combinations == 2 ** k
    assert task.n_discrete_states == ErrandsParams().errands * k + 1


def test_the_model_is_what_the_simulation_does():
    params = ErrandsParams(n_capabilities=3, errands=2, success_p=0.7)
    task = ErrandsTask("walk_fast+lift", params)
    model = task.transition_model()
    n, a_n = task.n_discrete_states, task.action_space.n
    counts = np.zeros((n, a_n, n + 1))  # last column: the episode ended
    rewards = np.zeros((n, a_n))
    rng = np.random.default_rng(0)
    s = task.reset_index(seed=1)
    for _ in range(60_000):
        a = int(rng.integers(a_n))
        s2, r, term, trunc = task.step_index(a)
        counts[s, a, n if term else s2] += 1
        rewards[s, a] += r
        s = task.reset_index() if term or trunc else s2
    seen = counts.sum(axis=2)
    for s in range(n - 1):
        for a in range(a_n):
            assert seen[s, a] > 300, (s, a)
            freq = counts[s, a] / seen[s, a]
            np.testing.assert_allclose(freq[:n], model.probs[s, a], atol=0.06)
            assert rewards[s, a] / seen[s, a] == pytest.approx(model.rewards[s, a], abs=0.7)


def test_the_optimal_policy_asks_exactly_for_what_the_person_can_do():
    params = ErrandsParams(n_capabilities=3)
    for combo in range(8):
        task = ErrandsTask(combo, params)
        q = value_iteration(task.transition_model(), 0.95)
        for s in range(task.n_discrete_states - 1):
            kind = s % params.n_capabilities
            best = int(np.argmax(q[s]))
            assert best == (1 + kind if combo >> kind & 1 else 0), (combo, s, q[s])


@pytest.mark.parametrize("k, expected", [
    (0, "task.n_capabilities: n_capabilities must be an integer in 1..16 (the capabilities: "
        "walk_fast, stairs"),
    (17, "n_capabilities must be an integer in 1..16"),
    (True, "task.n_capabilities: expected int, got bool"),
    (2.5, "task.n_capabilities: expected int, got float")])
def test_a_bad_k_is_refused_naming_what_is_valid(k, expected):
    with pytest.raises(ConfigError) as err:
        config_from_mapping({"task": {"name": "errands", "n_capabilities": k}})
    assert expected in str(err.value)


def test_gymnasium_makes_it_with_k():
    env = gym.make("capframe/Errands-v0", n_capabilities=2, capabilities="stairs")
    obs, info = env.reset(seed=0)
    assert env.unwrapped.capability_names == ("walk_fast", "stairs")
    assert env.observation_space.contains(obs)


def test_a_small_experiment_ends_right_for_every_person(tmp_path):
    from capframe.experiment import run_experiment

    cfg = config_from_mapping({
        "seed": 0, "task": {"name": "errands", "n_capabilities": 2},
        "experiment": {"trials": 2, "episodes": 60, "early_episodes": 20,
                       "agents": ["rl", "rlc"], "workers": 1},
        "pretrain": {"episodes": 600}})
    summary = run_experiment(cfg, tmp_path / "out", plots=False, log=lambda m: None)
    est = summary["agents"]["rlc"]["estimates"]
    assert est["runs_all_right_at_end"] == 1.0, json.dumps(est["final_correct_by_capability"])
