"""Policy evidence (paper Eq. 4) and the likelihood models behind it."""

from __future__ import annotations

import math

import hypothesis.strategies as st
import numpy as np
import pytest
from hypothesis import given
from hypothesis.extra import numpy as hnp

from capframe.bank import PolicyBank
from capframe.capabilities import CapabilitySpace
from capframe.errors import ConfigError
from capframe.interfaces import EvidenceBatch, EvidenceContext
from capframe_plugins.evidence.policy import (
    PolicyEvidence,
    PolicyEvidenceParams,
    policy_log_probs,
)
from capframe_plugins.learners.tabular_q import TabularQ
from strategies import NoTableQ as _NoTable

LIKELIHOODS = ["boltzmann", "epsilon-greedy"]


# ---------------------------------------------------------------------------------------
# Hand-written reference likelihoods
# ---------------------------------------------------------------------------------------


def ref_probs(q, enabled, likelihood, temperature=1.0, epsilon=0.05):
    """pi*(. | s) over the enabled actions (all when ``enabled`` is None); 0 elsewhere."""
    n_all = len(q)
    idx = list(range(n_all)) if enabled is None else [a for a in range(n_all) if enabled[a]]
    n = len(idx)
    if likelihood == "boltzmann":
        m = max(q[a] for a in idx)
        w = {a: math.exp((q[a] - m) / temperature) for a in idx}
        z = sum(w.values())
        core = {a: w[a] / z for a in idx}
    else:
        best = max(q[a] for a in idx)
        winners = [a for a in idx if q[a] == best]
        core = {a: (1.0 / len(winners) if a in winners else 0.0) for a in idx}
    return [(1 - epsilon) * core[a] + epsilon / n if a in core else 0.0 for a in range(n_all)]


# ---------------------------------------------------------------------------------------
# policy_log_probs
# ---------------------------------------------------------------------------------------

q_rows = hnp.arrays(np.float64, st.integers(1, 9),
                    elements=st.floats(-100, 100, allow_nan=False))


@pytest.mark.parametrize("likelihood", LIKELIHOODS)
@given(q=q_rows, data=st.data(), epsilon=st.floats(0.001, 0.999),
       temperature=st.floats(0.05, 20))
def test_policy_probs_positive_and_normalised_over_enabled(likelihood, q, data, epsilon,
                                                           temperature):
    n = len(q)
    enabled = np.array(data.draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    enabled[data.draw(st.integers(0, n - 1))] = True
    p = PolicyEvidenceParams(likelihood=likelihood, epsilon=epsilon, temperature=temperature)
    for mask, n_set in ((None, n), (enabled, int(enabled.sum()))):
        logp = policy_log_probs(q, mask, p)
        probs = np.exp(logp)
        on = np.ones(n, bool) if mask is None else mask
        assert (probs[on] > 0).all()
        assert np.isneginf(logp[~on]).all()
        assert math.isclose(probs[on].sum(), 1.0, abs_tol=1e-12)
        # the epsilon floor: every enabled action has at least epsilon / |A|
        assert (probs[on] >= epsilon / n_set * (1 - 1e-12)).all()
        np.testing.assert_allclose(
            probs, ref_probs(q.tolist(), None if mask is None else mask.tolist(), likelihood,
                             temperature, epsilon), rtol=1e-9, atol=1e-300)


def test_boltzmann_values_by_hand():
    q = np.array([1.0, 0.0, 0.0, -1.0])
    p = PolicyEvidenceParams()  # boltzmann, T = 1, epsilon = 0.05
    e = [math.e, 1.0, 1.0, math.exp(-1)]
    z = sum(e)
    expected = [math.log(0.95 * x / z + 0.05 / 4) for x in e]
    np.testing.assert_allclose(policy_log_probs(q, None, p), expected, rtol=1e-12)


def test_boltzmann_temperature():
    q = np.array([2.0, 0.0])
    p = PolicyEvidenceParams(temperature=2.0, epsilon=0.1)
    # softmax(q / 2) = [e/(e+1), 1/(e+1)]
    expected = [0.9 * math.e / (math.e + 1) + 0.05, 0.9 / (math.e + 1) + 0.05]
    np.testing.assert_allclose(np.exp(policy_log_probs(q, None, p)), expected, rtol=1e-12)


def test_epsilon_greedy_floor_and_ties():
    p = PolicyEvidenceParams(likelihood="epsilon-greedy", epsilon=0.2)
    probs = np.exp(policy_log_probs(np.array([2.0, 2.0, 0.0, -5.0]), None, p))
    np.testing.assert_allclose(probs, [0.8 / 2 + 0.05, 0.8 / 2 + 0.05, 0.05, 0.05], rtol=1e-12)
    # the floor is exactly epsilon / |A| for non-greedy actions
    probs = np.exp(policy_log_probs(np.array([0.0, 1.0, 0.0, 0.0, 0.0]), None, p))
    np.testing.assert_allclose(probs, [0.04, 0.84, 0.04, 0.04, 0.04], rtol=1e-12)


@pytest.mark.parametrize("likelihood", LIKELIHOODS)
def test_mask_aware_renormalises_over_enabled(likelihood):
    q = np.array([0.0, 5.0, 1.0, 0.0])
    enabled = np.array([True, False, True, True])
    p = PolicyEvidenceParams(likelihood=likelihood, epsilon=0.05)
    probs = np.exp(policy_log_probs(q, enabled, p))
    assert probs[1] == 0.0
    expected = ref_probs(q.tolist(), enabled.tolist(), likelihood)
    np.testing.assert_allclose(probs, expected, rtol=1e-12)
    if likelihood == "boltzmann":
        z = 1 + math.e + 1
        np.testing.assert_allclose(probs[[0, 2, 3]],
                                   [0.95 / z + 0.05 / 3, 0.95 * math.e / z + 0.05 / 3,
                                    0.95 / z + 0.05 / 3], rtol=1e-12)
    else:  # action 2 is the best enabled one; the floor is epsilon / 3 enabled actions
        np.testing.assert_allclose(probs[[0, 2, 3]], [0.05 / 3, 0.95 + 0.05 / 3, 0.05 / 3],
                                   rtol=1e-12)


def test_policy_log_probs_broadcasts_over_batch_axes():
    q = np.arange(24, dtype=float).reshape(2, 3, 4) / 4
    enabled = np.array([[True, True, False, True]] * 3)
    p = PolicyEvidenceParams()
    out = policy_log_probs(q, enabled[None], p)
    assert out.shape == (2, 3, 4)
    for c in range(2):
        for s in range(3):
            np.testing.assert_allclose(np.exp(out[c, s]),
                                       ref_probs(q[c, s].tolist(), enabled[s].tolist(),
                                                 "boltzmann"), rtol=1e-12)


@pytest.mark.parametrize("kwargs", [
    {"likelihood": "softmax"}, {"epsilon": 0.0}, {"epsilon": 1.0}, {"temperature": 0.0},
    {"temperature": -1.0}, {"min_state_visits": -1},
])
def test_params_validation(kwargs):
    with pytest.raises(ValueError):
        PolicyEvidenceParams(**kwargs)


# ---------------------------------------------------------------------------------------
# Eq. 4 on a hand-made bank of 4 tabular policies
# ---------------------------------------------------------------------------------------

SPACE = CapabilitySpace(("fast", "open"))
ACTIONS = ("slow", "fast", "open_door")
# Q*(s, a | c) for 3 states and 3 actions, one table per combination.
Q = {
    0: [[1.0, -3.0, -2.0], [0.0, -1.0, -1.0], [0.5, 0.5, -4.0]],   # none
    1: [[0.0, 2.0, -2.0], [-1.0, 1.0, -1.0], [0.0, 3.0, -1.0]],    # fast
    2: [[0.0, -2.0, 1.5], [0.2, -1.0, 0.0], [0.0, -3.0, 2.0]],     # open
    3: [[0.0, 1.0, 2.0], [0.0, 2.0, 1.0], [1.0, 2.0, 0.0]],        # fast+open
}


def _tabular(q) -> TabularQ:
    t = TabularQ(3, 3)
    t.q = [row[:] for row in q]
    return t




def _bank(cls=TabularQ) -> PolicyBank:
    policies = []
    for c in range(4):
        t = cls(3, 3)
        t.q = [row[:] for row in Q[c]]
        policies.append(t)
    return PolicyBank(SPACE, ACTIONS, policies, _tabular(Q[3]))


def _source(bank, **params) -> PolicyEvidence:
    src = PolicyEvidence(PolicyEvidenceParams(**params))
    src.bind(EvidenceContext(capability_space=SPACE, n_actions=3, bank=bank))
    return src


STATES = [0, 1, 2, 1, 0]
CHOSEN = [0, 1, 2, 0, 2]


def _by_hand(likelihood, enabled_rows=None, weight=1.0, **kw):
    out = []
    for c in range(4):
        total = 0.0
        for t, (s, a) in enumerate(zip(STATES, CHOSEN)):
            en = None if enabled_rows is None else enabled_rows[t]
            total += math.log(ref_probs(Q[c][s], en, likelihood, **kw)[a])
        out.append(weight * total)
    return out


@pytest.mark.parametrize("bank_cls", [TabularQ, _NoTable], ids=["tabular", "generic"])
@pytest.mark.parametrize("likelihood", LIKELIHOODS)
def test_eq4_equals_sum_of_log_pi_by_hand(bank_cls, likelihood):
    bank = _bank(bank_cls)
    assert (bank.tabular is None) == (bank_cls is _NoTable)
    src = _source(bank, likelihood=likelihood, temperature=0.7, epsilon=0.1)
    batch = EvidenceBatch.of(observations=STATES, actions=CHOSEN,
                          enabled=np.ones((5, 3), dtype=bool))
    np.testing.assert_allclose(src.log_likelihood(batch),
                               _by_hand(likelihood, temperature=0.7, epsilon=0.1), rtol=1e-12)


def test_eq4_weight_tempers_the_log_likelihood_through_the_session():
    from capframe.session import Session
    from capframe_plugins.models.joint import JointCapabilityModel

    batch = EvidenceBatch.of(observations=STATES, actions=CHOSEN,
                          enabled=np.ones((5, 3), dtype=bool))
    bank = _bank()
    full = _source(bank).log_likelihood(batch)
    np.testing.assert_allclose(full, _by_hand("boltzmann"), rtol=1e-12)
    space = bank.space
    req = np.zeros((3, space.k), dtype=bool)
    sessions = []
    for w in (1.0, 0.5):
        s = Session(space, req, JointCapabilityModel(space, space.independent_log_prior(0.8)),
                    [_source(bank)], batch_length=len(STATES), weights=[w],
                    context=EvidenceContext(capability_space=space, n_actions=3, bank=bank,
                                            requirements=req))
        for state, a in zip(STATES, CHOSEN):
            s.observe(state, a, False)
        sessions.append(s)
    prior = space.independent_log_prior(0.8)
    for s, w in zip(sessions, (1.0, 0.5)):
        want = prior + w * full
        want = np.exp(want - want.max())
        np.testing.assert_allclose(s.probabilities, want / want.sum(), rtol=1e-10)


MIXED = [[True, True, True], [True, False, True], [True, True, False], [True, False, True],
         [True, False, False]]


@pytest.mark.parametrize("bank_cls", [TabularQ, _NoTable], ids=["tabular", "generic"])
@pytest.mark.parametrize("likelihood", LIKELIHOODS)
def test_eq4_mask_aware_with_mixed_masks_by_hand(bank_cls, likelihood):
    src = _source(_bank(bank_cls), likelihood=likelihood, variant="renormalised")
    actions = [0, 2, 1, 0, 0]  # each enabled in its own row
    batch = EvidenceBatch.of(observations=STATES, actions=actions, enabled=np.array(MIXED))
    expected = []
    for c in range(4):
        expected.append(sum(math.log(ref_probs(Q[c][s], MIXED[t], likelihood)[a])
                            for t, (s, a) in enumerate(zip(STATES, actions))))
    np.testing.assert_allclose(src.log_likelihood(batch), expected, rtol=1e-12)


@pytest.mark.parametrize("likelihood", LIKELIHOODS)
def test_eq4_mask_aware_with_one_shared_mask_by_hand(likelihood):
    mask = [True, False, True]
    src = _source(_bank(), likelihood=likelihood, variant="renormalised")
    actions = [0, 2, 2, 0, 0]
    enabled = np.broadcast_to(np.array(mask), (5, 3))  # stride-0 rows, as Session sends them
    batch = EvidenceBatch.of(observations=STATES, actions=actions, enabled=enabled)
    expected = [sum(math.log(ref_probs(Q[c][s], mask, likelihood)[a])
                    for s, a in zip(STATES, actions)) for c in range(4)]
    np.testing.assert_allclose(src.log_likelihood(batch), expected, rtol=1e-12)


@pytest.mark.parametrize("likelihood", LIKELIHOODS)
def test_paper_and_mask_aware_differ_when_a_masked_action_was_preferred(likelihood):
    """With ``fast`` masked, a fast person's policy would pick ``fast``; the learner had to
    pick ``slow``. The paper's likelihood penalises the fast hypothesis for that (the mask
    confirms itself); the mask-aware one does not."""
    bank = _bank()
    state, action = 1, 0          # Q[fast][1] prefers action 1 (fast), masked
    enabled = np.array([[True, False, True]])
    batch = EvidenceBatch.of(observations=[state], actions=[action], enabled=enabled)
    paper = _source(bank, likelihood=likelihood).log_likelihood(batch)
    aware = _source(bank, likelihood=likelihood, variant="renormalised").log_likelihood(batch)
    fast = 1
    assert aware[fast] > paper[fast] + 0.1
    np.testing.assert_allclose(paper[fast], math.log(ref_probs(Q[fast][state], None,
                                                               likelihood)[action]))
    np.testing.assert_allclose(aware[fast], math.log(ref_probs(Q[fast][state], [1, 0, 1],
                                                               likelihood)[action]))
    # the paper's likelihood ranks "none" above "fast" after this pair; mask-aware does not
    assert paper[0] > paper[fast]


def test_paper_and_mask_aware_agree_when_everything_is_enabled():
    batch = EvidenceBatch.of(observations=STATES, actions=CHOSEN,
                          enabled=np.ones((5, 3), dtype=bool))
    np.testing.assert_allclose(_source(_bank()).log_likelihood(batch),
                               _source(_bank(), variant="renormalised").log_likelihood(batch),
                               rtol=1e-12)


def test_bind_without_bank_is_a_config_error():
    with pytest.raises(ConfigError, match="policy bank"):
        PolicyEvidence().bind(EvidenceContext(capability_space=SPACE, n_actions=3))
