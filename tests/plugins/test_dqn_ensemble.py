"""``learner.ensemble``: several DQNs per policy, trained on the same transitions, acting on
and answering the bank with their mean (docs/results/dqn.md, "Replicates")."""

from __future__ import annotations

import functools
import random
from pathlib import Path

import attrs
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from capframe_plugins.learners.dqn import DQN, DQNEnsemble, DQNParams, member_seeds

from capframe.agent import PretrainParams, greedy_return, pretrain_policy
from capframe.errors import CheckpointError, ConfigError
from capframe.plugins import get_registry
from capframe.testing import ChainTask, check_learner

LEFT, RIGHT = 0, 1
GAMMA = 0.9
Chain = functools.partial(ChainTask, n=5, max_steps=20)
SMALL = DQNParams(gamma=GAMMA, hidden=(32,), learning_starts=64, train_freq=2,
                  target_update=100, lr=3e-3, batch_size=32, buffer_size=5000, ensemble=3)
REG = get_registry()
ROOT = Path(__file__).resolve().parents[2]


def make(params=SMALL, task=None):
    return REG.get("learner", "dqn").factory(params, task=task or Chain())


def trained(params=SMALL, episodes=200, seed=0):
    task = Chain()
    task.reset_index(seed=seed)
    lr = make(params, task)
    pretrain_policy(task, lr, PretrainParams(epsilon_start=1.0, epsilon_end=0.3), episodes,
                    random.Random(seed))
    return lr


@pytest.fixture(scope="module")
def ens():
    return trained()


def test_ensemble_one_is_a_plain_dqn_and_more_is_an_ensemble_of_distinct_members():
    assert type(make(attrs.evolve(SMALL, ensemble=1))) is DQN
    e = make()
    assert isinstance(e, DQNEnsemble) and len(e.members) == 3
    seeds = [m.params.seed for m in e.members]
    assert len(set(seeds)) == 3 and seeds == member_seeds(0, 3)
    # members start from different weights; another seed's members are all different again
    w = [m.state_dict()["layer0.weight"] for m in e.members]
    assert not np.array_equal(w[0], w[1]) and not np.array_equal(w[1], w[2])
    assert not set(member_seeds(1, 3)) & set(seeds)


def test_the_ensemble_solves_the_chain_and_acts_on_the_members_mean(ens):
    assert [ens.greedy_action(s) for s in range(4)] == [RIGHT] * 4
    assert greedy_return(Chain(), ens, 5, seed=1) == 1.0
    q = ens.batch_action_values(range(5))
    members = np.stack([m.batch_action_values(range(5)) for m in ens.members])
    np.testing.assert_allclose(q, members.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(q[:4, RIGHT], [GAMMA ** (3 - s) for s in range(4)],
                               atol=0.08)
    for s in range(5):
        np.testing.assert_allclose(ens.action_values(s), q[s], rtol=1e-6)
    # every member saw every transition, and each learned from its own minibatches
    assert {m.steps for m in ens.members} == {ens.steps} and ens.steps > 0
    assert ens.visits == ens.members[0].visits and sum(ens.visits) == ens.steps
    assert not np.array_equal(members[0], members[1])


def test_greedy_choice_is_the_argmax_of_the_mean_among_enabled_actions(ens):
    e = ens.copy()
    # member 0 prefers LEFT strongly, the others RIGHT slightly: the mean prefers LEFT
    for i, bias in enumerate([(5.0, 0.0), (0.0, 1.0), (0.0, 1.0)]):
        sd = e.members[i].state_dict()
        last = max(k for k in sd if k.startswith("layer") and k.endswith(".bias"))
        sd[last] = sd[last] + np.array(bias, dtype=np.float32)
        e.members[i].load_state_dict(sd)
    e.load_state_dict(e.state_dict())  # refresh the cached means
    for s in range(4):
        q = e.action_values(s)
        assert e.greedy_action(s) == int(np.argmax(q))
        assert e.greedy_action(s, [RIGHT]) == RIGHT


def test_one_seed_is_reproducible(ens):
    again = trained()
    a, b = ens.state_dict(), again.state_dict()
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_save_load_round_trip_and_refusals(ens, tmp_path):
    e = ens.copy()
    rng = np.random.default_rng(3)
    perturbed = {k: (v + rng.normal(size=v.shape)).astype(v.dtype) if v.dtype.kind == "f"
                 else v for k, v in e.state_dict().items()}
    e.load_state_dict(perturbed)
    path = tmp_path / "ens.safetensors"
    e.save(path)
    fresh = make()
    fresh.load(path)
    got = fresh.state_dict()
    assert all(np.array_equal(got[k], perturbed[k]) for k in perturbed)
    np.testing.assert_array_equal(fresh.batch_action_values(range(5)),
                                  e.batch_action_values(range(5)))
    with pytest.raises(CheckpointError, match=r"saved members .*member2.*expected"):
        make(attrs.evolve(SMALL, ensemble=2)).load_state_dict(perturbed)
    with pytest.raises(CheckpointError, match="ensemble"):  # the manifest differs too
        make(attrs.evolve(SMALL, ensemble=2)).load(path)


def test_the_learner_kit_passes_for_an_ensemble():
    spec = attrs.evolve(REG.get("learner", "dqn"),
                        params=functools.partial(DQNParams, ensemble=2, hidden=(32,)))
    done = check_learner(spec)
    assert "solves a trivial chain task" in done and "deterministic under a seed" in done


def test_conditioned_refuses_an_ensemble_and_bad_sizes_are_refused():
    from capframe_plugins.tasks.navigation import NavigationTask

    with pytest.raises(ConfigError, match="dqn-conditioned is one network"):
        REG.get("learner", "dqn-conditioned").factory(SMALL, task=NavigationTask())
    with pytest.raises(ValueError, match="ensemble"):
        DQNParams(ensemble=0)


def test_a_bank_of_ensembles_answers_with_the_means(tmp_path):
    from capframe.config import load_config
    from capframe.experiment import load_bank, pretrain

    cfg = load_config(ROOT / "configs" / "navigation-dqn.toml", overrides={
        "learner.ensemble": 2, "learner.hidden": [16], "learner.learning_starts": 50,
        "pretrain.episodes": 4, "experiment.trials": 1, "experiment.episodes": 3})
    bank = pretrain(cfg, workers=1)
    bank.save(tmp_path / "bank.npz")
    loaded = load_bank(cfg, tmp_path / "bank.npz")
    states = list(range(0, 504, 7))
    v = loaded.values(states)
    for c, policy in enumerate(loaded.policies):
        assert isinstance(policy, DQNEnsemble)
        means = np.mean([m.batch_action_values(states) for m in policy.members], axis=0)
        np.testing.assert_allclose(v[c], means, rtol=1e-12)
    np.testing.assert_array_equal(v, bank.values(states))
    online = loaded.initial_policy("random")
    assert isinstance(online, DQNEnsemble) and online is not loaded.random_policy
