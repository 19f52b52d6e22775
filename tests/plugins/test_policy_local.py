"""The policy source's ``combinations = "local"`` (plugins/evidence/policy_local.py): k
one-capability factors around a reference combination, equal to the dense source's
log-ratios where both can be computed; its refusals; a small end-to-end run."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from capframe import Session
from capframe.bank import PolicyBank
from capframe.capabilities import CapabilitySpace
from capframe.config import config_from_mapping
from capframe.errors import ConfigError, EvidenceError
from capframe.factors import gives_factors
from capframe.interfaces import EvidenceBatch, EvidenceContext
from capframe_plugins.evidence.policy import PolicyEvidence, PolicyEvidenceParams
from capframe_plugins.learners.tabular_q import TabularQ

K, N_STATES = 3, 7
SPACE = CapabilitySpace(("a", "b", "c"))
N_ACTIONS = K + 1  # action 0 needs nothing, action j + 1 needs capability j (errands-like)
REQ = np.vstack([np.zeros(K, dtype=bool), np.eye(K, dtype=bool)])


def _learner(rng) -> TabularQ:
    t = TabularQ(N_STATES, N_ACTIONS)
    t.q = rng.normal(0.0, 2.0, (N_STATES, N_ACTIONS)).tolist()
    return t


@pytest.fixture(scope="module")
def world():
    """A complete random bank, an initial policy, and 12 random batches with masks."""
    rng = np.random.default_rng(7)
    bank = PolicyBank(SPACE, [f"a{i}" for i in range(N_ACTIONS)],
                      [_learner(rng) for _ in range(2 ** K)], _learner(rng))
    init = _learner(rng)
    batches = []
    for _ in range(12):
        masks = rng.random((5, N_ACTIONS)) < 0.7
        masks[:, 0] = True
        acts = [int(rng.choice(np.flatnonzero(m))) for m in masks]
        batches.append((rng.integers(0, N_STATES, 5).tolist(), acts, masks))
    return bank, init, batches


def _source(bank, init, **params) -> PolicyEvidence:
    src = PolicyEvidence(PolicyEvidenceParams(**params))
    src.bind(EvidenceContext(capability_space=SPACE, n_actions=N_ACTIONS, bank=bank,
                             requirements=REQ, initial_policy=init))
    return src


def _marginals_of(c: int) -> np.ndarray:
    """Marginals whose estimate (above 0.5) is combination ``c``."""
    return np.array([0.8 if c >> j & 1 else 0.3 for j in range(K)])


CASES = list(itertools.product(["every", "once", "learned"],
                               ["paper", "renormalised", "masked-combination"],
                               ["boltzmann", "epsilon-greedy"]))


@pytest.mark.parametrize("repeats,variant,likelihood", CASES)
def test_the_factors_are_the_dense_log_ratios_around_the_estimate(world, repeats, variant,
                                                                  likelihood):
    bank, init, batches = world
    params = dict(repeats=repeats, variant=variant, likelihood=likelihood, temperature=1.7,
                  mixture=0.1)
    for ref in range(2 ** K):
        dense = _source(bank, init, **params)
        local = _source(bank, init, combinations="local", around="map", **params)
        nonzero = 0
        for states, acts, masks in batches:
            batch = EvidenceBatch.of(states, acts, masks, marginals=_marginals_of(ref))
            want = dense.log_likelihood(batch)
            got = local.log_likelihood_factors(batch)
            if not np.any(want):  # no pair counted (repeats once / learned)
                assert got == []
                continue
            tables = dict(got)
            for j in range(K):
                flip = ref ^ (1 << j)
                table = tables.get((j,), np.zeros(2))  # a flip that changes nothing: none
                assert table[ref >> j & 1] == 0.0  # the reference's own side
                np.testing.assert_allclose(table[flip >> j & 1], want[flip] - want[ref],
                                           rtol=1e-12, atol=1e-12)
                nonzero += (j,) in tables
        assert nonzero > 0


def test_with_a_dense_model_the_source_gives_the_expanded_factors(world):
    """Its vector: L(ref) + sum_j [L(ref with c_j) - L(ref)], exact at the reference's
    neighbours, additive beyond (the pseudo-likelihood)."""
    bank, init, batches = world
    dense, local = _source(bank, init), _source(bank, init, combinations="local",
                                                around="map")
    states, acts, masks = batches[0]
    ref = 0b101
    batch = EvidenceBatch.of(states, acts, masks, marginals=_marginals_of(ref))
    full, vec = dense.log_likelihood(batch), local.log_likelihood(batch)
    assert vec.shape == (2 ** K,)
    for c in range(2 ** K):
        diff = ref ^ c
        want = sum(full[ref ^ (1 << j)] - full[ref] for j in range(K) if diff >> j & 1)
        np.testing.assert_allclose(vec[c], want, atol=1e-12)


def test_around_all_present_scores_the_flips_of_everyone(world):
    bank, init, batches = world
    states, acts, masks = batches[1]
    batch = EvidenceBatch.of(states, acts, masks)  # no marginals needed
    full = _source(bank, init).log_likelihood(batch)
    got = _source(bank, init, combinations="local", around="all-present"
                  ).log_likelihood_factors(batch)
    top = 2 ** K - 1
    assert len(got) == K
    for j, (_, table) in enumerate(got):
        np.testing.assert_allclose(table, [full[top ^ (1 << j)] - full[top], 0.0], atol=1e-12)


def test_around_the_estimate_needs_the_marginals(world):
    bank, init, batches = world
    states, acts, masks = batches[0]
    src = _source(bank, init, combinations="local")  # auto: a complete bank, the estimate
    with pytest.raises(EvidenceError, match="marginals"):
        src.log_likelihood_factors(EvidenceBatch.of(states, acts, masks))


def test_a_session_scores_against_the_belief_before_the_update(world):
    """The session puts its marginals in the batch; the model then takes k factors."""
    from capframe_plugins.models.factored import FactoredCapabilityModel

    bank, init, batches = world
    model = FactoredCapabilityModel(SPACE, prior=[0.8, 0.3, 0.8])
    seen = []
    src = _source(bank, init, combinations="local")
    original = src.log_likelihood_factors

    def spy(batch):
        seen.append(batch.marginals.copy())
        return original(batch)

    src.log_likelihood_factors = spy
    session = Session(SPACE, REQ, model, [src], batch_length=5,
                      context=src.context)
    assert gives_factors(src) and session.factored
    before = session.marginals
    states, acts, masks = batches[0]
    for s, a, m in zip(states, acts, masks):
        session.observe(s, a, False, enabled=m)
    np.testing.assert_array_equal(seen[0], before)
    assert not np.allclose(session.marginals, before)


def test_the_options_are_checked():
    assert PolicyEvidenceParams().needs_every_policy
    assert not PolicyEvidenceParams().gives_factors
    local = PolicyEvidenceParams(combinations="local")
    assert local.gives_factors and not local.needs_every_policy
    with pytest.raises(ValueError, match="around"):
        PolicyEvidenceParams(around="map")
    with pytest.raises(ValueError, match="min_state_visits"):
        PolicyEvidenceParams(combinations="local", min_state_visits=3)
    with pytest.raises(ValueError):
        PolicyEvidenceParams(combinations="some")
    assert not gives_factors(PolicyEvidence())  # the dense default: refused beyond k = 20
    assert gives_factors(PolicyEvidence(local))


def _errands(k, evidence, model="factored", **experiment):
    return config_from_mapping({
        "seed": 1, "task": {"name": "errands", "n_capabilities": k},
        "pretrain": {"episodes": 30, "combinations": "designed"},
        "capability_model": {"name": model}, "evidence": evidence,
        "experiment": {"persons": 2, "trials": 1, "episodes": 20, **experiment}})


POLICY = {"name": "policy", "repeats": "learned", "variant": "masked-combination",
          "temperature": 3.0, "weight": 0.05}


def test_a_designed_bank_refuses_every_policy_and_takes_local():
    with pytest.raises(ConfigError, match="combinations = \"local\""):
        _errands(8, [{"name": "outcome"}, POLICY])
    _errands(8, [{"name": "outcome"}, dict(POLICY, combinations="local")])
    _errands(24, [{"name": "outcome"}, dict(POLICY, combinations="local")])  # past k = 20
    with pytest.raises(ConfigError, match="around"):
        _errands(8, [{"name": "outcome"}, dict(POLICY, around="map")])


def test_the_lock_step_engine_refuses_local_and_auto_runs_the_loop():
    from capframe.experiment import make_task
    from capframe.lockstep.run import choose_engine, engine_problems

    def cfg(engine, **policy):
        return config_from_mapping({
            "seed": 1, "task": {"name": "navigation"}, "pretrain": {"episodes": 30},
            "evidence": [{"name": "outcome"}, dict(POLICY, **policy)],
            "experiment": {"trials": 40, "episodes": 20, "engine": engine}})

    dense, local = cfg("auto"), cfg("auto", combinations="local")
    task = make_task(dense, capabilities=0)
    assert engine_problems(dense, task) == []  # the dense source is covered
    assert engine_problems(local, task) == [
        "evidence 'policy' with combinations = 'local': the lock-step engine scores every "
        "combination's policy"]
    said = []
    assert choose_engine(local, task, 480, said.append) == "loop"
    assert "combinations = 'local'" in said[0]
    with pytest.raises(ConfigError, match="local"):
        choose_engine(cfg("lockstep", combinations="local"), task, 480, said.append)


def _run(tmp_path, name, cfg, bank=None):
    import csv

    from capframe.experiment import run_experiment

    out = tmp_path / name
    run_experiment(cfg, out, workers=1, plots=False, log=lambda m: None, bank_path=bank)
    with (out / "contributions.csv").open() as f:
        return out, list(csv.DictReader(f))


def test_a_small_run_with_local_policy_evidence(tmp_path):
    """errands at k = 4, a designed bank, outcome + local policy evidence: the policy source
    moves the belief, and (one-capability factors) the exact joint on the same bank makes
    the same runs as the factored model."""
    evidence = [{"name": "outcome"}, dict(POLICY, combinations="local", weight=1.0)]
    extra = dict(agents=["rlc", "rlc-kexp"], record_contributions=True, episodes=40)
    fac, rows = _run(tmp_path, "factored", _errands(4, evidence, **extra))
    policy = [r for r in rows if r["source"] == "policy"]
    assert policy and any(abs(float(r["alone"]) - float(r["before"])) > 1e-6 for r in policy)
    joint, _ = _run(tmp_path, "joint", _errands(4, evidence, model="joint", **extra),
                    bank=fac / "bank.npz")
    assert (fac / "returns.csv").read_bytes() == (joint / "returns.csv").read_bytes()


def test_a_conditioned_bank_answers_a_few_combinations_in_one_pass():
    pytest.importorskip("torch")
    from capframe.experiment import pretrain

    for k in (3, 8):  # a table of every code (k <= 6), slots beyond
        cfg = config_from_mapping({
            "seed": 3, "task": {"name": "errands", "n_capabilities": k},
            "learner": {"name": "dqn-conditioned", "hidden": [16], "learning_starts": 40},
            "pretrain": {"episodes": 1, "random_episodes": 30},
            "evidence": [{"name": "outcome"}, dict(POLICY, combinations="local")],
            "experiment": {"persons": 2}})
        bank = pretrain(cfg, workers=1)
        assert bank.slotted == (k > 6)
        combos, obs = [0, 5, 2 ** k - 1, 5], [0, 3, 3, 7, 1]
        got = bank.values_of(combos, obs)
        want = np.stack([bank.policy_of(c).batch_action_values(obs) for c in combos])
        assert got.shape == (4, 5, k + 1)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(got, bank.values(obs)[combos], rtol=1e-5, atol=1e-6)
        assert not np.allclose(got[0], got[2])
        per_pair = np.array([[3, 0, 5, 3, 2 ** k - 1], [0, 0, 1, 1, 2]])  # one per observation
        np.testing.assert_allclose(
            bank.values_of(per_pair, obs),
            [[bank.policy_of(c).batch_action_values([o])[0] for c, o in zip(row, obs)]
             for row in per_pair], rtol=1e-5, atol=1e-6)


def test_a_designed_bank_answers_with_its_nearest_policies():
    from capframe.bank import designed_combinations
    from capframe_plugins.tasks.errands import ErrandsParams, ErrandsTask

    rng = np.random.default_rng(2)
    task = ErrandsTask(params=ErrandsParams(n_capabilities=5))
    n, a = task.n_discrete_states, task.action_space.n
    designed = designed_combinations(task.requirement_matrix)

    def table():
        t = TabularQ(n, a)
        t.q = rng.normal(size=(n, a)).tolist()
        return t

    bank = PolicyBank(task.capability_space, task.action_names, [table() for _ in designed],
                      table(), combinations=designed)
    obs = [0, 4, 9, 4]
    combos = np.array([31, 30, 0b00110, 0b10101])  # held, held, nearest, nearest
    want = np.stack([bank.policy_of(c).batch_action_values(obs) for c in combos])
    np.testing.assert_array_equal(bank.values_of(combos, obs), want)
    per_pair = np.array([[31, 0, 30, 0b00110]])
    np.testing.assert_array_equal(bank.values_of(per_pair, obs)[0],
                                  [want[0, 0], bank.policies[designed.index(0)].table[4],
                                   want[1, 2], want[2, 3]])
