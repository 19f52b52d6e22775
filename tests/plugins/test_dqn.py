"""The torch DQN learners: learning a trivial task, determinism, checkpoints, masks, the
capability-conditioned bank, and ensembles (``learner.ensemble``: several DQNs per policy
acting on their mean). The hand-written gradient against autograd: test_dqn_network.py."""

from __future__ import annotations

import functools
import json
import random
from pathlib import Path

import attrs
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from capframe_plugins.learners.dqn import (
    DQN,
    ConditionedBank,
    ConditionedView,
    DQNEnsemble,
    DQNParams,
    condition_codes,
    conditioned_master,
    member_seeds,
)
from capframe_plugins.tasks.navigation import NavigationTask

from capframe.agent import PretrainParams, greedy_return, pretrain_policy
from capframe.checkpoint import load_arrays, save_arrays
from capframe.errors import CheckpointError, ConfigError
from capframe.plugins import get_registry
from capframe.testing import ChainTask, check_learner

LEFT, RIGHT = 0, 1
GAMMA = 0.9
# states 0..4 in a row; start at 0; reward 1 on reaching 4 (terminal), else 0
Chain = functools.partial(ChainTask, n=5, max_steps=20)
# small and quick: CI runs these on a loaded 2-core machine
SMALL = DQNParams(gamma=GAMMA, hidden=(32,), learning_starts=64, train_freq=2,
                  target_update=100, lr=3e-3, batch_size=32, buffer_size=5000)
ENS = attrs.evolve(SMALL, ensemble=3)
REG = get_registry()
ROOT = Path(__file__).resolve().parents[2]


def make(task=None, params=SMALL) -> DQN:
    return REG.get("learner", "dqn").factory(params, task=task or Chain())


def trained(seed_params=SMALL, episodes=200, seed=0) -> DQN:
    task = Chain()
    task.reset_index(seed=seed)
    lr = make(task, seed_params)
    pretrain_policy(task, lr, PretrainParams(epsilon_start=1.0, epsilon_end=0.3), episodes,
                    random.Random(seed))
    return lr


@pytest.fixture(scope="module")
def chain_learner():
    return trained()


def test_dqn_solves_the_chain_with_the_optimal_values(chain_learner):
    lr = chain_learner
    assert [lr.greedy_action(s) for s in range(4)] == [RIGHT] * 4
    assert greedy_return(Chain(), lr, 5, seed=1) == 1.0
    # Q*(s, right) = gamma^(3 - s): 0.729, 0.81, 0.9, 1.0 (the terminal row is never a target)
    q = lr.batch_action_values(range(4))
    np.testing.assert_allclose(q[:, RIGHT], [GAMMA ** (3 - s) for s in range(4)], atol=0.08)
    assert lr.steps > 0 and sum(lr.visits) == lr.steps


def test_one_seed_gives_identical_parameters_and_actions_another_does_not(chain_learner):
    again = trained()
    a, b = chain_learner.state_dict(), again.state_dict()
    assert a.keys() == b.keys()
    assert all(np.array_equal(a[k], b[k]) for k in a)
    states = range(5)
    assert [chain_learner.greedy_action(s) for s in states] == \
        [again.greedy_action(s) for s in states]
    # another seed: other initial weights
    assert not np.array_equal(make(params=attrs.evolve(SMALL, seed=1)).state_dict()[
        "layer0.weight"], make().state_dict()["layer0.weight"])


@pytest.mark.parametrize("suffix", [".safetensors", ".npz"])
def test_save_load_after_perturbing_restores_parameters_and_actions(chain_learner, tmp_path,
                                                                    suffix):
    lr = chain_learner.copy()
    rng = np.random.default_rng(3)
    perturbed = {k: (v + rng.normal(size=v.shape)).astype(v.dtype) if v.dtype.kind == "f"
                 else v for k, v in lr.state_dict().items()}
    lr.load_state_dict(perturbed)
    path = tmp_path / f"dqn{suffix}"
    lr.save(path)
    assert (tmp_path / f"dqn{suffix}.json").is_file()
    fresh = make()
    fresh.load(path)
    got = fresh.state_dict()
    assert all(np.array_equal(got[k], perturbed[k]) for k in perturbed)
    states = range(5)
    assert [fresh.greedy_action(s) for s in states] == [lr.greedy_action(s) for s in states]
    np.testing.assert_array_equal(fresh.batch_action_values(states),
                                  lr.batch_action_values(states))
    # the perturbation really changed something
    assert not np.array_equal(perturbed["layer0.weight"],
                              chain_learner.state_dict()["layer0.weight"])


def test_loading_into_another_task_or_shape_fails_with_saved_and_expected(chain_learner,
                                                                         tmp_path):
    path = tmp_path / "dqn.safetensors"
    chain_learner.save(path)
    longer = make(ChainTask(n=7))
    with pytest.raises(CheckpointError, match=r"n_states: saved 5, expected 7"):
        longer.load(path)
    wider = make(params=attrs.evolve(SMALL, hidden=(16,)))
    with pytest.raises(CheckpointError, match=r"hidden"):
        wider.load(path)
    with pytest.raises(CheckpointError, match=r"shape: saved \(5, 32\), expected \(5, 16\)"):
        wider.load_state_dict(chain_learner.state_dict())
    nav = make(NavigationTask())
    with pytest.raises(CheckpointError, match="task: saved 'ChainTask', expected "
                                              "'NavigationTask'"):
        nav.load(path)
    before = wider.state_dict()
    bad = chain_learner.state_dict()
    bad["layer0.bias"] = np.full_like(bad["layer0.bias"], np.nan)
    with pytest.raises(CheckpointError, match="non-finite"):
        chain_learner.copy().load_state_dict(bad)
    assert all(np.array_equal(before[k], v) for k, v in wider.state_dict().items())


def _with_output_bias(lr: DQN, bias) -> DQN:
    """Zero the last layer's weights and set its bias: Q(s, .) = bias in every state, for
    the online and the target network."""
    state = lr.state_dict()
    last = max(int(k.split(".")[0][5:]) for k in state if k.startswith("layer"))
    for prefix in ("", "target."):
        state[f"{prefix}layer{last}.weight"][:] = 0.0
        state[f"{prefix}layer{last}.bias"][:] = bias
    lr.load_state_dict(state)
    return lr


def test_a_masked_action_of_highest_value_is_never_selected():
    lr = _with_output_bias(make(params=attrs.evolve(SMALL, hidden=(8,))), [1.0, 2.0])
    for s in range(5):
        assert lr.greedy_action(s) == RIGHT  # the best action when enabled
        assert lr.greedy_action(s, [LEFT]) == LEFT
    nav = _with_output_bias(make(NavigationTask(), attrs.evolve(SMALL, hidden=(8,))),
                            [0, 0, 0, 0, 0, 0, 0, 0, 100.0])
    walk = list(range(8))
    assert all(nav.greedy_action(s, walk) != 8 for s in range(504))
    assert all(nav.greedy_action(s) == 8 for s in range(0, 504, 50))


def test_a_masked_action_of_highest_value_is_never_bootstrapped_from():
    # Q_target(s', .) = (0, 10) everywhere; transitions (0, left, r=0, s'=1) whose next mask
    # allows only `left`: the target must be gamma * 0, never gamma * 10
    p = attrs.evolve(SMALL, hidden=(8,), learning_starts=10 ** 9, target_update=10 ** 9)
    lr = _with_output_bias(make(params=p), [0.0, 10.0])
    for _ in range(40):
        lr.update(0, LEFT, 0.0, 1, False, False, next_enabled=[LEFT])
    _, _, s2, m, r, disc = lr._batch()
    assert torch.equal(lr._targets(s2, m, r, disc), torch.zeros(p.batch_size))
    # the same transitions without the mask bootstrap from the masked action's 10
    free = _with_output_bias(make(params=p), [0.0, 10.0])
    for _ in range(40):
        free.update(0, LEFT, 0.0, 1, False, False)
    _s, _a, s2, m, r, disc = free._batch()
    np.testing.assert_allclose(free._targets(s2, m, r, disc).numpy(), GAMMA * 10.0, rtol=1e-6)
    # terminated: no bootstrap at all
    done = _with_output_bias(make(params=p), [0.0, 10.0])
    for _ in range(40):
        done.update(0, LEFT, 1.0, 1, True, False)
    _, _, s2, m, r, disc = done._batch()
    assert torch.equal(done._targets(s2, m, r, disc), torch.ones(p.batch_size))


def test_learning_with_a_mask_converges_to_the_masked_target():
    # Q(0, left) <- 1 + gamma * max_{a' in {left}} Q_target(1, a'); Q_target(1, right) = 50
    p = attrs.evolve(SMALL, hidden=(8,), learning_starts=1, train_freq=1,
                     target_update=10 ** 9, lr=0.01)
    lr = _with_output_bias(make(params=p), [0.0, 50.0])
    target_left = lr.action_values(1)[LEFT]
    for _ in range(1500):
        lr.update(0, LEFT, 1.0, 1, False, False, next_enabled=[LEFT])
    assert lr.action_values(0)[LEFT] == pytest.approx(1.0 + GAMMA * target_left, abs=0.1)


def test_empty_next_mask_is_refused():
    with pytest.raises(ValueError, match="next_enabled is empty"):
        make().update(0, 0, 0.0, 1, False, False, next_enabled=[])


def test_params_validation_messages():
    p = DQNParams()
    assert (p.gamma, p.hidden, p.batch_size, p.train_freq, p.device) == \
        (0.95, (64, 64), 32, 4, "cpu")
    with pytest.raises(ValueError, match="hidden must be a non-empty list"):
        DQNParams(hidden=())
    with pytest.raises(ValueError, match="hidden"):
        DQNParams(hidden=(64, 0))
    with pytest.raises(ValueError, match=r"device must be one of \['cpu', 'cuda', 'auto'\]"):
        DQNParams(device="tpu")
    with pytest.raises(ValueError, match="gamma"):
        DQNParams(gamma=1.5)
    with pytest.raises(ConfigError, match="learner.batch_size: batch_size must be >= 1"):
        REG.get("learner", "dqn").parse_params({"batch_size": 0}, "learner")
    with pytest.raises(ConfigError, match="did you mean 'hidden'"):
        REG.get("learner", "dqn").parse_params({"hiden": [3]}, "learner")


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present")
def test_cuda_without_a_device_is_a_clear_error_and_auto_falls_back_to_cpu():
    with pytest.raises(ConfigError, match="no CUDA device"):
        make(params=attrs.evolve(SMALL, device="cuda"))
    assert make(params=attrs.evolve(SMALL, device="auto")).device.type == "cpu"


def test_navigation_state_features_decode_the_state_index():
    task = NavigationTask()
    f = task.state_features()
    assert f.shape == (504, 7 + 6 + 3 + 2) and f.dtype == np.float32
    rng = np.random.default_rng(0)
    obs, info = task.reset(seed=0)
    for _ in range(300):
        row = f[info["state_index"]]
        x, y, dist, d1, d2 = obs
        assert np.flatnonzero(row[:7]).tolist() == [int(x)]
        assert np.flatnonzero(row[7:13]).tolist() == [int(y)]
        assert np.flatnonzero(row[13:16]).tolist() == [min(max(int(dist + 0.5), 0), 2)]
        assert row[16:].tolist() == [d1, d2]
        obs, _, te, tr, info = task.step(int(rng.integers(9)))
        if te or tr:
            obs, info = task.reset()
    assert len({r.tobytes() for r in f}) == 504  # no two states share an input


def test_a_task_without_features_gets_a_one_hot_input():
    lr = make(Chain())
    assert lr.features is None and lr.in_dim == 5  # the first layer is an embedding
    nav = make(NavigationTask(), attrs.evolve(SMALL, features="one-hot"))
    assert nav.in_dim == 504


# -- the capability-conditioned network -------------------------------------------------


def test_condition_codes():
    codes = condition_codes(2)
    assert codes.tolist() == [[-1, -1], [1, -1], [-1, 1], [1, 1], [0, 0]]


@pytest.fixture(scope="module")
def conditioned_bank():
    from capframe.config import load_config
    from capframe.experiment import pretrain

    cfg = load_config(ROOT / "configs" / "navigation-dqn-paper.toml", overrides={
        "learner.name": "dqn-conditioned", "learner.hidden": [16],
        "learner.learning_starts": 100, "pretrain.episodes": 5})
    return cfg, pretrain(cfg, workers=1)


def test_the_conditioned_bank_answers_every_combination_from_one_network(conditioned_bank):
    _, bank = conditioned_bank
    assert isinstance(bank, ConditionedBank) and bank.tabular is None
    assert bank.master.n_states == 5 * 504 and bank.master.steps == \
        bank.meta["pretrain_env_steps"] > 0
    states = [0, 17, 250, 503]
    v = bank.values(states)
    assert v.shape == (4, len(states), 9)
    for c, pol in enumerate(bank.policies):
        np.testing.assert_array_equal(v[c], pol.batch_action_values(states))
        assert bank.greedy_action(c, 17) == pol.greedy_action(17)
    # the views feed the network the combination's code
    master_rows = bank.master.batch_action_values([3 * 504 + 17, 4 * 504 + 17])
    np.testing.assert_array_equal(master_rows[0], bank.policies[3].action_values(17))
    np.testing.assert_array_equal(master_rows[1], bank.random_policy.action_values(17))
    assert not np.array_equal(v[0], v[3])  # the code changes the values
    assert set(bank.meta["greedy_returns"]) == {"none", "fast", "open", "fast+open", "random"}


def test_a_loaded_network_learns_after_loaded_learning_starts_a_fresh_one_after_learning_starts():
    # SMALL: learning_starts 64, train_freq 2; a loaded or copied network (the online copy of a
    # pre-trained policy) waits only loaded_learning_starts transitions
    p = attrs.evolve(SMALL, loaded_learning_starts=8)
    fresh = make(params=p)
    for lr in (fresh.copy(), _loaded(fresh, p)):
        before = lr.state_dict()["layer0.weight"].copy()
        for _ in range(7):
            lr.update(0, LEFT, 1.0, 1, False, False)
        np.testing.assert_array_equal(lr.state_dict()["layer0.weight"], before)
        lr.update(0, LEFT, 1.0, 1, False, False)  # 8 transitions, an even step: trains
        assert not np.array_equal(lr.state_dict()["layer0.weight"], before)
    before = fresh.state_dict()["layer0.weight"].copy()
    for _ in range(63):
        fresh.update(0, LEFT, 1.0, 1, False, False)
    np.testing.assert_array_equal(fresh.state_dict()["layer0.weight"], before)
    fresh.update(0, LEFT, 1.0, 1, False, False)
    assert not np.array_equal(fresh.state_dict()["layer0.weight"], before)


def _loaded(source: DQN, params) -> DQN:
    lr = make(params=params)
    lr.load_state_dict(source.state_dict())
    return lr


def test_online_learning_starts_from_an_independent_copy(conditioned_bank):
    _, bank = conditioned_bank
    learner = bank.initial_policy("random")
    before, steps = bank.values([0]), learner.steps
    for _ in range(200):
        learner.update(0, 1, 5.0, 1, False, False)
    assert learner.steps == steps + 200 and steps == bank.master.steps
    np.testing.assert_array_equal(bank.values([0]), before)
    assert not np.array_equal(learner.action_values(0), bank.random_policy.action_values(0))


def test_the_banks_policies_are_read_only_views_of_the_one_network(conditioned_bank,
                                                                   tmp_path):
    _, bank = conditioned_bank
    view = bank.policies[2]
    assert isinstance(view, ConditionedView) and view.master is bank.master
    assert view.n_states == 504 and view.meta["slot"] == 2 and view.steps == bank.master.steps
    assert view.visits == bank.master.visits[2 * 504:3 * 504]
    with pytest.raises(TypeError, match="read-only view.*copy"):
        view.update(0, 1, 5.0, 1, False, False)
    with pytest.raises(TypeError, match="read-only view"):
        view.load_state_dict(view.state_dict())
    # its copy is an ordinary DQN over the base index with the same values and manifest
    own = view.copy()
    assert type(own) is DQN and own.n_states == 504 and own.meta == view.meta
    np.testing.assert_array_equal(own.batch_action_values(range(504)),
                                  view.batch_action_values(range(504)))
    # a saved view loads into a plain DQN of the same manifest
    view.save(tmp_path / "view.npz")
    fresh = own.copy()
    fresh.load_state_dict(_with_output_bias(own.copy(), 0.0).state_dict())
    fresh.load(tmp_path / "view.npz")
    np.testing.assert_array_equal(fresh.batch_action_values(range(504)),
                                  view.batch_action_values(range(504)))
    # the conditioned learner on its own is the unknown person's view, copied
    alone = REG.get("learner", "dqn-conditioned").factory(SMALL, task=NavigationTask())
    assert type(alone) is DQN and alone.meta["slot"] == 4 and alone.meta["conditioned"]


def test_the_conditioned_bank_round_trip_and_refusals(conditioned_bank, tmp_path):
    from capframe.experiment import load_bank

    cfg, bank = conditioned_bank
    path = tmp_path / "bank.safetensors"
    bank.save(path)
    back = load_bank(cfg, path)
    assert isinstance(back, ConditionedBank)
    np.testing.assert_array_equal(back.values(range(504)), bank.values(range(504)))
    # the counts of what the simulated persons did travel with the one network
    assert back.outcomes is not None and back.outcomes.counts == bank.outcomes.counts
    assert {k[0] for k in bank.outcomes.counts} == set(range(4))  # every person seen
    other = attrs.evolve(cfg, learner=attrs.evolve(
        cfg.learner, params=attrs.evolve(cfg.learner.params, hidden=(8,))))
    with pytest.raises(CheckpointError, match="learner_params: saved"):
        load_bank(other, path)
    arrays, meta = load_arrays(path)
    save_arrays(tmp_path / "plain.safetensors", arrays, {k: v for k, v in meta.items()
                                                         if k != "bank"})
    with pytest.raises(CheckpointError, match="bank: saved None, expected 'conditioned'"):
        load_bank(cfg, tmp_path / "plain.safetensors")


def test_conditioned_master_needs_features_for_a_large_task():
    class Big(ChainTask):
        pass

    with pytest.raises(ConfigError, match="needs state features"):
        conditioned_master(SMALL, Big(n=5000))


def test_safetensors_files_are_checked_like_npz(tmp_path):
    path = tmp_path / "x.safetensors"
    save_arrays(path, {"a": np.arange(6.0).reshape(2, 3)}, {"task": "t"})
    arrays, meta = load_arrays(path, expected_meta={"task": "t"})
    assert arrays["a"].tolist() == [[0, 1, 2], [3, 4, 5]] and meta == {"task": "t"}
    data = bytearray(path.read_bytes())
    data[-1] ^= 1
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_arrays(path)


@pytest.mark.parametrize("config", ["navigation-dqn-paper.toml", "navigation-dqn.toml"])
def test_the_navigation_experiment_runs_with_dqn_by_changing_the_learner_name(tmp_path, config):
    from capframe.config import load_config
    from capframe.experiment import run_experiment

    for name in ("dqn", "dqn-conditioned"):
        cfg = load_config(ROOT / "configs" / config, overrides={
            "learner.name": name, "learner.hidden": [16], "learner.learning_starts": 50,
            "pretrain.episodes": 3, "experiment.trials": 1, "experiment.episodes": 3,
            "experiment.combinations": ["none", "fast+open"]})
        out = tmp_path / name
        summary = run_experiment(cfg, out, workers=1, plots=False, log=lambda *a: None)
        assert set(summary["agents"]) == {"rl", "rlc", "rlc-kexp"}
        assert all(s["runs"] == 2 for s in summary["agents"].values())
        assert (out / "returns.csv").is_file() and (out / "estimates.csv").is_file()
        manifest = json.loads((out / "manifest.json").read_text())
        assert manifest["resolved"]["learner"]["hidden"] == [16]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["dqn", "dqn-conditioned"])
def test_navigation_dqn_config_orders_returns_like_the_paper_and_finds_absent_capabilities(
        tmp_path, name):
    """configs/navigation-dqn-paper.toml (docs/results/dqn.md): paper Fig. 2b's early ordering
    RLC k-exp > RLC > RL, every absent capability ends below d in every run, and rlc keeps
    present ``fast`` in at least 9 of 10 runs, as tabular Q-learning does."""
    from capframe.config import load_config
    from capframe.experiment import run_experiment

    cfg = load_config(ROOT / "configs" / "navigation-dqn-paper.toml",
                      overrides={"learner.name": name})
    summary = run_experiment(cfg, tmp_path / name, workers=2, plots=False,
                             log=lambda *a: None)
    early = {a: summary["agents"][a]["early_mean"][0] for a in ("rl", "rlc", "rlc-kexp")}
    assert early["rlc-kexp"] > early["rlc"] > early["rl"], early
    for agent in ("rlc", "rlc-kexp"):
        right = summary["agents"][agent]["estimates"]["final_correct_by_capability"]
        assert right["fast=0"] == right["open=0"] == 1.0, right
    rlc = summary["agents"]["rlc"]["estimates"]["final_correct_by_capability"]
    assert rlc["fast=1"] >= 0.9, rlc


def test_safetensors_keeps_zero_d_arrays_and_refuses_unsavable_dtypes(tmp_path):
    pytest.importorskip("safetensors")
    path = tmp_path / "x.safetensors"
    save_arrays(path, {"step": np.array(7, dtype=np.int64), "w": np.ones((2, 2))}, {})
    arrays, _ = load_arrays(path)
    assert arrays["step"].shape == () and int(arrays["step"]) == 7
    with pytest.raises(CheckpointError, match="cannot save as safetensors"):
        save_arrays(tmp_path / "y.safetensors", {"s": np.array(["a", "b"])}, {})


# -- ensembles (learner.ensemble) ----------------------------------------------------------


@pytest.fixture(scope="module")
def ens():
    return trained(ENS)


def test_ensemble_one_is_a_plain_dqn_and_more_is_an_ensemble_of_distinct_members():
    assert type(make(params=attrs.evolve(ENS, ensemble=1))) is DQN
    e = make(params=ENS)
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
    again = trained(ENS)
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
    fresh = make(params=ENS)
    fresh.load(path)
    got = fresh.state_dict()
    assert all(np.array_equal(got[k], perturbed[k]) for k in perturbed)
    np.testing.assert_array_equal(fresh.batch_action_values(range(5)),
                                  e.batch_action_values(range(5)))
    with pytest.raises(CheckpointError, match=r"saved members .*member2.*expected"):
        make(params=attrs.evolve(ENS, ensemble=2)).load_state_dict(perturbed)
    with pytest.raises(CheckpointError, match="ensemble"):  # the manifest differs too
        make(params=attrs.evolve(ENS, ensemble=2)).load(path)


def test_the_learner_kit_passes_for_an_ensemble():
    spec = attrs.evolve(REG.get("learner", "dqn"),
                        params=functools.partial(DQNParams, ensemble=2, hidden=(32,)))
    done = check_learner(spec)
    assert "solves a trivial chain task" in done and "deterministic under a seed" in done


def test_conditioned_refuses_an_ensemble_and_bad_sizes_are_refused():
    from capframe_plugins.tasks.navigation import NavigationTask

    with pytest.raises(ConfigError, match="dqn-conditioned is one network"):
        REG.get("learner", "dqn-conditioned").factory(ENS, task=NavigationTask())
    with pytest.raises(ValueError, match="ensemble"):
        DQNParams(ensemble=0)


def test_a_bank_of_ensembles_answers_with_the_means(tmp_path):
    from capframe.config import load_config
    from capframe.experiment import load_bank, pretrain

    cfg = load_config(ROOT / "configs" / "navigation-dqn-paper.toml", overrides={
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


@pytest.mark.parametrize("edit", ["empty steps", "negative steps", "float steps",
                                  "int weights", "complex weights", "string weights",
                                  "nan weights", "float visits"])
def test_a_mistyped_dqn_state_is_refused_by_name(edit):
    """A DQN checkpoint's arrays are checked against what they will be used as (issue:
    an empty ``steps`` gave an IndexError; other dtypes were converted silently)."""
    lr = make()
    state = lr.state_dict()
    name = lr.net.names[0]
    if edit == "empty steps":
        state["steps"] = np.array([], dtype=np.int64)
    elif edit == "negative steps":
        state["steps"] = np.array([-3], dtype=np.int64)
    elif edit == "float steps":
        state["steps"] = np.array([3.5])
    elif edit == "int weights":
        state[name] = state[name].astype(np.int8)
    elif edit == "complex weights":
        state[name] = state[name].astype(np.complex64)
    elif edit == "string weights":
        state[name] = state[name].astype("U5")
    elif edit == "nan weights":
        state[name] = state[name].copy()
        state[name].flat[0] = np.nan
    else:
        state["visits"] = state["visits"].astype(np.float64)
    with pytest.raises(CheckpointError, match=r"dqn state"):
        make().load_state_dict(state)
    make().load_state_dict(lr.state_dict())  # the untouched state loads


@pytest.mark.parametrize("fraction", [0.0, 0.2, 0.5, 1.0])
def test_unknown_fraction_is_the_share_of_pre_training_episodes_without_the_person(fraction):
    """``dqn-conditioned``: an episode trains the unknown slot (the random-capability
    policy) with probability ``unknown_fraction``, else the slot of the episode's person."""
    from capframe_plugins.learners.dqn.bank import _ConditionedTask

    task = NavigationTask()  # a fresh random person every episode
    adapter = _ConditionedTask(task, fraction, random.Random(7))
    n, episodes, unknown = task.n_discrete_states, 2000, 0
    for ep in range(episodes):
        s = adapter.reset_index(seed=ep if ep == 0 else None)
        slot = s // n
        if slot == adapter.unknown:
            unknown += 1
        else:
            assert slot == task.combination  # the person's own slot
        s2, *_ = adapter.step_index(0)
        assert s2 // n == slot  # every step of the episode in the same slot
    sd = (fraction * (1 - fraction) / episodes) ** 0.5
    assert abs(unknown / episodes - fraction) <= 4 * sd + 1e-12
