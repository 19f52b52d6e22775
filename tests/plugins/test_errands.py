"""The ``errands`` task family (k capabilities as a parameter): the conformance kit at
several k (up to 24, where it samples the persons) and with pair kinds, its transition
model against its own simulation, the optimal policy it implies, pair_kinds = 0 as before,
bad parameters, and a small experiment whose estimates end right."""

from __future__ import annotations

import functools
import hashlib
import json
import re

import attrs
import gymnasium as gym
import numpy as np
import pytest

from capframe import testing
from capframe.config import config_from_mapping
from capframe.errors import ConfigError
from capframe.interfaces import Task
from capframe.planning import value_iteration
from capframe.testing import ConformanceError
from capframe.testing.requirements_kit import check_requirements
from capframe.testing.task_kit import EXHAUSTIVE_COMBINATIONS, kit_combinations
from capframe_plugins.tasks.errands import CAPABILITIES, SPEC, ErrandsParams, ErrandsTask


def _with_k(k, params, capabilities=None, pair_kinds=0, cls=ErrandsTask):
    return cls(capabilities, attrs.evolve(params, n_capabilities=k, pair_kinds=pair_kinds))


@pytest.mark.parametrize("k, m", [(1, 0), (3, 0), (5, 0), (2, 2), (4, 2), (8, 8)])
def test_the_task_kit_passes_at_several_k(k, m):
    spec = attrs.evolve(SPEC, factory=functools.partial(_with_k, k, pair_kinds=m))
    report = testing.check_task(spec, n_steps=500)
    assert "each declared capability changes the dynamics or the rewards" in report
    assert "each action's outcome depends only on the capabilities it requires" in report


class ErrandsNoModel(ErrandsTask):
    transition_model = Task.transition_model


def _understated(cls, params, capabilities=None):
    """Errands with pair kinds whose pair actions declare only their first capability."""
    task = _with_k(4, params, capabilities, pair_kinds=2, cls=cls)
    task.action_requirements = task.action_requirements[:5] + tuple(
        r[:1] for r in task.action_requirements[5:])
    task.requirement_matrix = task.capability_space.requirement_matrix(
        task.action_requirements)
    return task


def test_the_kit_passes_pair_kinds_without_a_model_too():
    spec = attrs.evolve(SPEC, factory=functools.partial(_with_k, 4, pair_kinds=3,
                                                        cls=ErrandsNoModel))
    check_requirements(spec)


@pytest.mark.parametrize("cls", [ErrandsTask, ErrandsNoModel])
def test_a_pair_action_declaring_one_capability_fails_the_kit(cls):
    spec = attrs.evolve(SPEC, factory=functools.partial(_understated, cls))
    with pytest.raises(ConformanceError) as err:
        testing.check_task(spec, n_steps=300)
    assert "action 'ask_walk_fast_and_stairs' (C(a) = ('walk_fast',)) depends on 'stairs'" \
        in str(err.value)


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


@pytest.mark.parametrize("m, person", [(0, "walk_fast+lift"), (3, "walk_fast+stairs")])
def test_the_model_is_what_the_simulation_does(m, person):
    params = ErrandsParams(n_capabilities=3, errands=2, success_p=0.7, pair_kinds=m)
    task = ErrandsTask(person, params)
    model = task.transition_model()
    n, a_n = task.n_discrete_states, task.action_space.n
    counts = np.zeros((n, a_n, n + 1))  # last column: the episode ended
    rewards = np.zeros((n, a_n))
    rng = np.random.default_rng(0)
    s = task.reset_index(seed=1)
    for _ in range(60_000 if m == 0 else 100_000):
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


@pytest.mark.parametrize("k, m", [(3, 3), (4, 2)])
def test_the_optimal_policy_asks_the_pair_helper_exactly_when_the_person_has_both(k, m):
    params = ErrandsParams(n_capabilities=k, pair_kinds=m)
    for combo in range(2 ** k):
        task = ErrandsTask(combo, params)
        q = value_iteration(task.transition_model(), 0.95)
        for s in range(task.n_discrete_states - 1):
            kind = s % (k + m)
            need = 1 << kind if kind < k else 1 << kind - k | 1 << (kind - k + 1) % k
            best = int(np.argmax(q[s]))
            assert best == (1 + kind if combo & need == need else 0), (combo, s, q[s])


def test_declarations_with_pair_kinds():
    task = ErrandsTask(params=ErrandsParams(n_capabilities=4, pair_kinds=4, errands=3))
    assert task.action_names[5:] == ("ask_walk_fast_and_stairs", "ask_stairs_and_lift",
                                     "ask_lift_and_reach_high", "ask_reach_high_and_walk_fast")
    assert task.action_requirements[5:] == (("walk_fast", "stairs"), ("stairs", "lift"),
                                            ("lift", "reach_high"), ("reach_high", "walk_fast"))
    assert task.n_kinds == 8 and task.n_discrete_states == 3 * 8 + 1
    assert task.observation_space.nvec.tolist() == [4, 8]
    assert task.requirement_matrix[8].tolist() == [1, 0, 0, 1]
    feats = task.state_features()
    assert feats.shape == (25, 9) and feats[8 + 6, 1 + 6] == 1.0 and feats[8 + 6, 0] == 1 / 3
    assert task.discretize(np.array([1, 6])) == 14 and task.discretize(np.array([3, 0])) == 24


def test_the_model_with_pair_kinds_is_the_errand_rule():
    params = ErrandsParams(n_capabilities=4, errands=2, success_p=0.8, pair_kinds=3)
    task = ErrandsTask("stairs+lift+reach_high", params)  # pairs 1 (stairs, lift) and 2
    model, n, kinds = task.transition_model(), task.n_discrete_states, 7
    assert model.probs.shape == (n, 8, n)
    for s in range(n - 1):
        number, kind = divmod(s, kinds)
        for a in range(8):
            done = 1.0 if a == 0 else (0.8 if a - 1 == kind and kind in (1, 2, 3, 5, 6)
                                       else 0.0)
            assert model.probs[s, a, s] == pytest.approx(1.0 - done)
            if number == 0:
                np.testing.assert_allclose(model.probs[s, a, kinds:2 * kinds], done / kinds)
            assert model.probs[s, a].sum() == pytest.approx(1.0 if number == 0 else 1 - done)
            assert model.rewards[s, a] == pytest.approx(
                (-2.0 if a == 0 else -1.0) + (10.0 * done if number == 1 else 0.0))


def _fingerprint(k, combo, seed, **extra):
    task = ErrandsTask(combo, ErrandsParams(n_capabilities=k, errands=3, success_p=0.6,
                                            **extra))
    rng = np.random.default_rng(seed)
    out = [task.reset_index(seed=seed)]
    for _ in range(2000):
        s, r, te, tr = task.step_index(int(rng.integers(task.action_space.n)))
        out += [s, r, te, tr]
        if te or tr:
            out.append(task.reset_index())
    m = task.transition_model()
    h = hashlib.sha256(repr(out).encode())
    for array in (m.probs, m.rewards, task.state_features()):
        h.update(array.tobytes())
    return h.hexdigest()[:16]


@pytest.mark.parametrize("k, combo, seed, expected", [
    (1, 1, 0, "0403ee0c6564997d"), (3, 5, 1, "13fd789bb1534fd6"),
    (7, 77, 2, "f430a68ce4954989")])
def test_pair_kinds_0_is_the_task_before_pair_kinds(k, combo, seed, expected):
    """The fingerprints (2,000 seeded steps, the model, the features) are those of the
    module before pair_kinds existed."""
    assert _fingerprint(k, combo, seed) == expected
    assert _fingerprint(k, combo, seed, pair_kinds=0) == expected


@pytest.mark.parametrize("k, m, expected", [
    (4, 5, "task: pair_kinds must be an integer in 0..4 for n_capabilities = 4 "
           "(pair kind i needs capabilities i and (i + 1) % 4), got 5"),
    (4, -1, "pair_kinds must be an integer in 0..4"),
    (1, 1, "pair_kinds must be an integer in 0..0 for n_capabilities = 1 (a pair kind "
           "needs two capabilities), got 1"),
    (3, True, "task.pair_kinds: expected int, got bool")])
def test_bad_pair_kinds_are_refused_naming_the_valid_range(k, m, expected):
    with pytest.raises(ConfigError) as err:
        config_from_mapping({"task": {"name": "errands", "n_capabilities": k,
                                      "pair_kinds": m}})
    assert expected in str(err.value)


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
    env = gym.make("capframe/Errands-v0", n_capabilities=3, pair_kinds=2, capabilities=3)
    obs, info = env.reset(seed=0)
    assert env.unwrapped.action_names[-1] == "ask_stairs_and_lift"
    assert env.observation_space.contains(obs) and env.action_space.n == 6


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
