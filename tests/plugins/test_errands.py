"""The ``errands`` task family (k capabilities as a parameter): the conformance kit at
several k (up to 24, where it samples the persons), its transition model against its own
simulation, the optimal policy it implies, bad parameters, and a small experiment whose
estimates end right."""

from __future__ import annotations

import functools
import json
import re

import attrs
import gymnasium as gym
import numpy as np
import pytest

from capframe import testing
from capframe.config import config_from_mapping
from capframe.errors import ConfigError
from capframe.planning import value_iteration
from capframe.testing.task_kit import EXHAUSTIVE_COMBINATIONS, kit_combinations
from capframe_plugins.tasks.errands import CAPABILITIES, SPEC, ErrandsParams, ErrandsTask


def _with_k(k, params, capabilities=None):
    return ErrandsTask(capabilities, attrs.evolve(params, n_capabilities=k))


@pytest.mark.parametrize("k", [1, 3, 5])
def test_the_task_kit_passes_at_several_k(k):
    spec = attrs.evolve(SPEC, factory=functools.partial(_with_k, k))
    report = testing.check_task(spec, n_steps=500)
    assert "each declared capability changes the dynamics or the rewards" in report


BUILT: list = []


def _counted(k, params, capabilities=None):
    BUILT.append(capabilities)
    return _with_k(k, params, capabilities)


def test_the_task_kit_samples_the_persons_at_k_24():
    """2**24 persons: the kit builds a seeded sample (none, all, each capability alone and
    each one missing, as many again at random), not every one, and passes."""
    BUILT.clear()
    spec = attrs.evolve(SPEC, factory=functools.partial(_counted, 24))
    report = testing.check_task(spec, n_steps=300)
    assert "each action's outcome depends only on the capabilities it requires" in report
    persons = kit_combinations(_with_k(24, ErrandsParams()).capability_space)
    full = (1 << 24) - 1
    assert {0, full} | {1 << j for j in range(24)} | {full ^ 1 << j for j in range(24)} \
        <= set(persons)
    assert len(persons) == 2 * (2 + 2 * 24)
    built = {c for c in BUILT if c is not None}
    assert set(persons) <= built and len(built) < 300, len(built)


def test_the_kit_lists_every_person_up_to_k_6():
    assert kit_combinations(_with_k(6, ErrandsParams()).capability_space) == list(range(64))
    sample = kit_combinations(_with_k(7, ErrandsParams()).capability_space, seed=3)
    assert len(sample) == len(set(sample)) == EXHAUSTIVE_COMBINATIONS < 128
    assert sample == kit_combinations(_with_k(7, ErrandsParams()).capability_space, seed=3)


def test_24_distinct_snake_case_capabilities():
    assert len(CAPABILITIES) == len(set(CAPABILITIES)) == 24
    assert all(re.fullmatch(r"[a-z]+(_[a-z]+)*", c) for c in CAPABILITIES)


def test_the_model_at_k_24_is_the_errand_rule():
    params = ErrandsParams(n_capabilities=24, errands=2, success_p=0.8)
    task = ErrandsTask("stairs+night_sight+speed_reading", params)
    model = task.transition_model()
    n, k = task.n_discrete_states, 24
    assert model.probs.shape == (n, 25, n)
    for s in range(n - 1):
        number, kind = divmod(s, k)
        for a in range(25):
            done = 1.0 if a == 0 else (0.8 if a - 1 == kind and kind in (1, 15, 23) else 0.0)
            assert model.probs[s, a, s] == pytest.approx(1.0 - done)
            assert model.probs[s, a].sum() == pytest.approx(1.0 if number == 0 else 1 - done)
            assert model.rewards[s, a] == pytest.approx(
                (-2.0 if a == 0 else -1.0) + (10.0 * done if number == 1 else 0.0))


@pytest.mark.parametrize("k", [1, 4, 16, 24])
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
    (0, "task.n_capabilities: n_capabilities must be an integer in 1..24 (the capabilities: "
        "walk_fast, stairs"),
    (25, "n_capabilities must be an integer in 1..24"),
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
