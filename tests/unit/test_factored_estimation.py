"""Estimation at large k: outcome factors over C(a), the factored session, the designed
bank, and what a config at large k is refused for."""

import random

import numpy as np
import pytest

import capframe
from capframe.bank import PolicyBank, designed_combinations
from capframe.config import config_from_mapping
from capframe.errors import CheckpointError, ConfigError
from capframe.factors import check_factors, expand
from capframe.interfaces import EvidenceSource
from capframe.session import Session
from capframe_plugins.evidence.outcome import OutcomeEvidence
from capframe_plugins.models.factored import FactoredCapabilityModel
from capframe_plugins.models.joint import JointCapabilityModel
from capframe_plugins.tasks.errands import ErrandsParams


def errands(k, c=None):
    spec = capframe.get_registry().get("task", "errands")
    return spec.factory(ErrandsParams(n_capabilities=k), capabilities=c)


class Expanded(EvidenceSource):
    """The factored outcome source's factors, expanded: what the exact joint gets."""

    name = "expanded"
    reads = frozenset({"outcomes", "exploratory"})

    def __init__(self, inner):
        self.inner = inner

    def log_likelihood(self, batch):
        return expand(self.inner.log_likelihood_factors(batch),
                      self.inner.context.capability_space.k)


def drive(task, sessions, steps, seed):
    rng = random.Random(seed)
    s = task.reset_index(seed=seed)
    for _ in range(steps):
        a = rng.randrange(task.action_space.n)
        s2, r, te, tr = task.step_index(a)
        for ses in sessions:
            ses.observe(s, a, True, next_observation=s2, reward=float(r),
                        terminated=bool(te), truncated=bool(tr))
        s = task.reset_index() if te or tr else s2


def test_outcome_factors_have_the_scope_of_each_action_and_the_factored_model_is_exact():
    k = 5
    task = errands(k, 0b10110)
    space = task.capability_space
    fm = FactoredCapabilityModel(space, 0.8, change_rate=1e-3)
    factored = Session.from_task(task, fm, [OutcomeEvidence()], batch_length=5,
                                 simulator=lambda c: errands(k, c))
    source = factored.sources[0]
    scopes = {tuple(np.flatnonzero(r).tolist()) for r in task.requirement_matrix}
    assert source._scopes is not None and set(source._scopes) == scopes
    # the joint, fed the same factors expanded, through a second (unshared) source
    twin = OutcomeEvidence()
    joint = Session(space, task.requirement_matrix,
                    JointCapabilityModel(space, space.independent_log_prior(0.8),
                                         change_rate=1e-3),
                    [Expanded(twin)], batch_length=5)
    twin.bind(factored.sources[0].context)
    drive(task, [factored, joint], 400, seed=3)
    assert factored.n_updates == joint.n_updates > 50
    assert np.allclose(factored.marginals, joint.marginals, atol=1e-9)
    assert fm.exact and fm.blocks == {}  # errands: every action needs one capability
    assert ((factored.marginals > 0.5) == [bool(0b10110 >> j & 1) for j in range(k)]).all()


def test_factored_outcome_agrees_with_the_per_combination_source():
    k = 3
    task = errands(k, 0b101)
    space = task.capability_space
    sim = lambda c: errands(k, c)  # noqa: E731
    f = Session.from_task(task, FactoredCapabilityModel(space, 0.8), [OutcomeEvidence()],
                          simulator=sim, batch_length=5)
    j = Session.from_task(task, JointCapabilityModel(space, space.independent_log_prior(0.8)),
                          [OutcomeEvidence()], simulator=sim, batch_length=5)
    drive(task, [f, j], 150, seed=0)
    # the same predictives but for the pooled prior over 2**|C(a)| rather than 2**k persons
    assert np.abs(np.log(f.marginals) - np.log(j.marginals)).max() < 0.1 * k * 150


def test_a_task_without_factored_outcomes_gets_one_exact_block_equal_to_the_joint():
    spec = capframe.get_registry().get("task", "navigation")
    task = spec.factory(spec.params(), capabilities=0b01)
    assert not task.has_factored_outcomes
    space = task.capability_space
    sim = lambda c: spec.factory(spec.params(), capabilities=c)  # noqa: E731
    fm = FactoredCapabilityModel(space, 0.8)
    f = Session.from_task(task, fm, [OutcomeEvidence()], simulator=sim, batch_length=10)
    j = Session.from_task(task, JointCapabilityModel(space, space.independent_log_prior(0.8)),
                          [OutcomeEvidence()], simulator=sim, batch_length=10)
    assert f.sources[0]._scopes == [tuple(range(space.k))] * task.action_space.n
    drive(task, [f, j], 300, seed=2)
    assert j.n_updates > 10 and np.allclose(f.marginals, j.marginals, atol=1e-9)
    assert fm.exact and len(fm.blocks) == 1


def test_a_factored_session_at_k_24_refuses_a_dense_source():
    task = errands(24)
    space = task.capability_space

    class Dense(EvidenceSource):
        name = "dense"

        def log_likelihood(self, batch):
            return np.zeros(space.n_combinations)

    with pytest.raises(ConfigError, match="score all 2\\*\\*24 combinations"):
        Session.from_task(task, FactoredCapabilityModel(space, 0.8), [Dense()])


def test_designed_combinations_cover_every_requirement_pattern():
    req = errands(4).requirement_matrix
    full = 0b1111
    assert designed_combinations(req) == sorted({0, full} | {full & ~(1 << j)
                                                             for j in range(4)})
    pair = np.zeros((3, 4), dtype=bool)
    pair[1, [0, 2]] = True
    got = designed_combinations(pair)
    for pattern in range(4):  # every pattern of capabilities 0 and 2 is some person's
        assert any((c & 1) == (pattern & 1) and (c >> 2 & 1) == (pattern >> 1)
                   for c in got)


def test_a_designed_bank_advises_with_the_nearest_policy_and_round_trips(tmp_path):
    from capframe_plugins.learners.tabular_q import TabularQ, TabularQParams

    task = errands(3)
    space = task.capability_space
    combos = designed_combinations(task.requirement_matrix)
    assert combos == [0, 0b011, 0b101, 0b110, 0b111]

    def learner():
        return TabularQ(task.n_discrete_states, task.action_space.n, TabularQParams())

    policies = [learner() for _ in combos]
    for i, p in enumerate(policies):
        p.table[:] = i
    bank = PolicyBank(space, task.action_names, policies, learner(), {}, None, combos)
    assert bank.policy_of(0b111) is policies[combos.index(0b111)]
    # 0b001 is one capability from 'none', from 0b011 and from 0b101: ties go to the one
    # with fewer capabilities
    assert bank.policy_of(0b001) is policies[combos.index(0)]
    assert bank.policy_of(0b100) is policies[combos.index(0)]
    for what in ("tabular", "visits"):
        with pytest.raises(ValueError, match="designed"):
            getattr(bank, what)
    path = bank.save(tmp_path / "bank.npz")
    back = PolicyBank.load(path, space, task.action_names, learner, combinations=combos)
    assert back.combinations == combos
    assert all(np.array_equal(a.table, b.table) for a, b in zip(back.policies, policies))
    with pytest.raises(CheckpointError):
        PolicyBank.load(path, space, task.action_names, learner, combinations=combos[:-1])


def config(k, **over):
    data = {"experiment": {"trials": 1, "episodes": 5, "agents": ["rlc"], "persons": 4},
            "task": {"name": "errands", "n_capabilities": k},
            "capability_model": {"name": "factored"},
            "evidence": [{"name": "outcome"}]}
    for key, value in over.items():
        data[key] = value
    return data


def test_a_large_k_config_is_refused_for_what_it_cannot_hold():
    with pytest.raises(ConfigError) as exc:
        config_from_mapping(config(24, capability_model={"name": "joint"}))
    text = str(exc.value)
    assert "2**24 = 16,777,216" in text and "GiB" in text and "factored" in text
    with pytest.raises(ConfigError, match="every combination's pre-trained policy"):
        config_from_mapping(config(24, evidence=[{"name": "outcome"}, {"name": "policy"}]))
    with pytest.raises(ConfigError, match="every one of 2\\*\\*24 persons"):
        config_from_mapping(config(24, experiment={"trials": 1, "agents": ["rlc"]}))
    with pytest.raises(ConfigError, match="only 8 distinct persons"):
        config_from_mapping(config(3, experiment={"persons": 9}))
    with pytest.raises(ConfigError, match="2\\*\\*24 policies"):
        config_from_mapping(config(24, pretrain={"combinations": "all"}))
    assert config_from_mapping(config(24)).capability_model.name == "factored"


def test_sampled_persons_are_distinct_seeded_and_cover_both_values():
    from capframe.seeding import sampled_persons

    got = sampled_persons(24, 16, seed=0)
    assert got == sampled_persons(24, 16, seed=0) != sampled_persons(24, 16, seed=1)
    assert len(set(got)) == 16 and all(0 <= c < 1 << 24 for c in got)
    bits = np.array([[c >> j & 1 for j in range(24)] for c in got])
    assert 0.3 < bits.mean() < 0.7
    assert sampled_persons(3, 8, seed=0) == tuple(range(8))


def test_add_factors_checks_and_keeps_the_belief_and_contributions_are_recorded():
    from capframe.errors import EvidenceError

    k = 4
    task = errands(k, 0b0101)
    space = task.capability_space
    session = Session.from_task(task, FactoredCapabilityModel(space, 0.8),
                                [OutcomeEvidence()], batch_length=5,
                                simulator=lambda c: errands(k, c), record_contributions=True)
    before = session.marginals
    for bad, match in (([((0, 0), np.zeros(4))], "increasing"),
                       ([((1,), np.array([0.0, np.inf]))], "NaN or \\+inf"),
                       ([((9,), np.zeros(2))], "0..3")):
        with pytest.raises(EvidenceError, match=match):
            session.add_factors(bad, "detector")
        assert np.array_equal(session.marginals, before)
    session.add_factors([((2,), np.array([0.0, -3.0]))], "detector")
    assert session.marginals[2] < before[2] and session.n_updates == 1
    drive(task, [session], 60, seed=1)
    rows = session.contributions
    assert rows and all(r["source"] == "outcome" for r in rows)
    # one source: its term alone is the whole update
    assert all(np.allclose(r["alone"], r["after"], atol=1e-12) for r in rows)


def test_a_learner_with_its_own_bank_is_checked_by_that_bank_not_as_a_designed_one():
    data = {"experiment": {"trials": 1, "episodes": 5, "agents": ["rlc"], "persons": 4},
            "learner": {"name": "dqn-conditioned"},
            "pretrain": {"episodes": 10, "random_episodes": 100},
            "evidence": [{"name": "outcome"}, {"name": "policy"}]}
    # k = 8: a designed tabular bank could not serve the policy source; dqn-conditioned can
    cfg = config_from_mapping({**data, "task": {"name": "errands", "n_capabilities": 8}})
    assert cfg.learner.name == "dqn-conditioned"
    with pytest.raises(ConfigError, match="answers every combination at once only up to"):
        config_from_mapping({**data, "task": {"name": "errands", "n_capabilities": 13}})


def test_what_a_designed_bank_or_a_large_k_cannot_give_outcome_evidence_is_refused():
    # counts from a designed bank cover its persons only: per combination they would leave
    # every other person at the shared pool, so a task without factored outcomes is refused
    data = config(8, capability_model={"name": "joint"}, pretrain={"combinations": "designed"})
    data["evidence"] = [{"name": "outcome", "model": "counts", "tables": "combination"}]
    with pytest.raises(ConfigError, match="cover only its persons"):
        config_from_mapping(data)
    data["evidence"] = [{"name": "outcome", "model": "counts"}]  # auto: per pattern of C(a)
    assert config_from_mapping(data).evidence[0].params.tables == "auto"
    data = config(24)
    data["evidence"] = [{"name": "outcome", "tables": "combination"}]
    with pytest.raises(ConfigError, match="2\\*\\*24 columns"):
        config_from_mapping(data)
    with pytest.raises(ConfigError, match="persons and combinations both given"):
        config_from_mapping(config(4, experiment={"persons": 2, "combinations": ["none"]}))
    with pytest.raises(ConfigError, match="at most 100,000 sampled persons"):
        config_from_mapping(config(24, experiment={"persons": 10**6}))


def test_a_designed_bank_with_counts_uses_pattern_tables_and_gets_persons_it_never_saw_right(
        tmp_path):
    from capframe.config import config_from_mapping as load
    from capframe.experiment import run_experiment

    data = config(4, capability_model={"name": "joint"},
                  pretrain={"combinations": "designed", "episodes": 300})
    # all 16 persons; the bank holds 6 of them. With a table per combination (measured:
    # 0.8125 of the runs all right, the persons outside the bank wrong) instead of per
    # pattern of C(a), this fails
    data["experiment"] = {"trials": 1, "episodes": 150, "agents": ["rlc-kexp"]}
    data["evidence"] = [{"name": "outcome", "model": "counts"}]
    summary = run_experiment(load(data), tmp_path / "run", workers=1, plots=False)
    est = summary["agents"]["rlc-kexp"]["estimates"]
    assert est["runs_all_right_at_end"] == 1.0


def test_factor_scopes_accept_numpy_integers_and_constants_are_dropped():
    from capframe.errors import EvidenceError

    got = check_factors([(tuple(np.flatnonzero([0, 1, 1])), np.zeros(4)),
                         ((), np.array([3.0]))], 3, "src")
    assert got[0][0] == (1, 2) and type(got[0][0][0]) is int and len(got) == 1
    with pytest.raises(EvidenceError, match="empty scope and -inf"):
        check_factors([((), np.array([-np.inf]))], 3, "src")


def test_the_lock_step_engine_is_refused_a_designed_bank():
    from capframe.lockstep.run import engine_problems

    data = {"task": {"name": "navigation"}, "experiment": {"engine": "lockstep"},
            "pretrain": {"combinations": "designed"}, "evidence": [{"name": "outcome"}]}
    cfg = config_from_mapping(data)
    task = cfg.task.spec.factory(cfg.task.params)
    assert any("designed bank" in p for p in engine_problems(cfg, task))
    cfg = config_from_mapping({**data, "pretrain": {"combinations": "all"}})
    assert not any("designed bank" in p for p in engine_problems(cfg, task))
