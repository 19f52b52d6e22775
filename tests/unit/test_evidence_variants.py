"""Policy evidence options: ``variant`` (paper / renormalised / masked-combination),
``tolerance`` (epsilon-greedy near-ties) and ``min_state_visits``; and
:meth:`EvidenceBatch.of`'s shape checks.

Every expected value is computed in plain Python from a hand-made bank of four tabular
policies over the capabilities ``("fast", "open")`` (combination bits: fast = 1, open = 2).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from capframe.bank import PolicyBank
from capframe.capabilities import CapabilitySpace
from capframe.errors import ConfigError
from capframe.interfaces import EvidenceBatch, EvidenceContext
from capframe_plugins.evidence.policy import (
    VARIANTS,
    PolicyEvidence,
    PolicyEvidenceParams,
    policy_log_probs,
)
from capframe_plugins.learners.tabular_q import TabularQ
from strategies import NoTableQ as _NoTable
from capframe_plugins.models.joint import JointCapabilityModel

LIKELIHOODS = ["boltzmann", "epsilon-greedy"]
SPACE = CapabilitySpace(("fast", "open"))
ACTIONS = ("slow", "fast", "open_door")
FAST, OPEN = 1, 2  # combination bits
# C(a): slow needs nothing, fast needs "fast", open_door needs "open"
REQ = np.array([[False, False], [True, False], [False, True]])
ALL = [True, True, True]
NO_OPEN = [True, True, False]   # open_door masked
NO_FAST = [True, False, True]   # fast masked
ONLY_SLOW = [True, False, False]

# Q*(s, a | c): 3 states x 3 actions per combination; in each state some combination
# prefers each action, so masks change the predictions.
Q = {
    0: [[1.0, -2.0, -1.0], [0.5, -1.0, -3.0], [0.0, -1.0, -2.0]],       # none
    1: [[0.0, 2.0, -1.0], [-0.5, 1.5, -2.0], [0.25, 1.0, -1.0]],       # fast
    2: [[0.0, -2.0, 2.5], [0.25, -1.0, 1.0], [1.0, -1.0, 0.5]],        # open
    3: [[0.0, 1.0, 2.0], [0.0, 2.0, 1.0], [0.5, 1.5, 1.25]],           # fast+open
}


# ---------------------------------------------------------------------------------------
# Plain-Python references
# ---------------------------------------------------------------------------------------


def ref_probs(q, enabled=None, likelihood="boltzmann", temperature=1.0, epsilon=0.05,
              tolerance=0.0):
    """pi*(. | s) renormalised over the enabled actions (all when None); 0 elsewhere."""
    idx = [a for a in range(len(q)) if enabled is None or enabled[a]]
    n = len(idx)
    if likelihood == "boltzmann":
        m = max(q[a] for a in idx)
        w = {a: math.exp((q[a] - m) / temperature) for a in idx}
        z = math.fsum(w.values())
        core = {a: w[a] / z for a in idx}
    else:
        best = max(q[a] for a in idx)
        winners = [a for a in idx if q[a] >= best - tolerance]
        core = {a: (1.0 / len(winners) if a in winners else 0.0) for a in idx}
    return [(1 - epsilon) * core[a] + epsilon / n if a in core else 0.0 for a in range(len(q))]


def available(enabled) -> int:
    """Bits of the capabilities all of whose actions are enabled, by hand for REQ."""
    bits = 0
    if enabled[1]:
        bits |= FAST
    if enabled[2]:
        bits |= OPEN
    return bits


def by_hand(states, actions, masks, variant, weight=1.0, **kw):
    out = []
    for c in range(4):
        total = 0.0
        for s, a, m in zip(states, actions, masks):
            if variant == "paper":
                p = ref_probs(Q[c][s], None, **kw)
            elif variant == "renormalised":
                p = ref_probs(Q[c][s], m, **kw)
            else:
                p = ref_probs(Q[c & available(m)][s], m, **kw)
            total += math.log(p[a])
        out.append(weight * total)
    return out


# ---------------------------------------------------------------------------------------
# The bank
# ---------------------------------------------------------------------------------------




def _bank(cls=TabularQ, visits=None) -> PolicyBank:
    policies = []
    for c in range(4):
        t = cls(3, 3)
        t.q = [row[:] for row in Q[c]]
        if visits is not None:
            t.visits = list(visits[c])
        policies.append(t)
    rp = TabularQ(3, 3)
    rp.q = [row[:] for row in Q[3]]
    return PolicyBank(SPACE, ACTIONS, policies, rp)


def _source(bank, requirements=REQ, **params) -> PolicyEvidence:
    src = PolicyEvidence(PolicyEvidenceParams(**params))
    src.bind(EvidenceContext(capability_space=SPACE, n_actions=3, bank=bank,
                             requirements=requirements))
    return src


def _batch(states, actions, masks) -> EvidenceBatch:
    return EvidenceBatch.of(observations=states, actions=actions, enabled=np.array(masks))


BANKS = pytest.mark.parametrize("bank_cls", [TabularQ, _NoTable], ids=["tabular", "generic"])


def test_bank_paths_are_what_the_tests_assume():
    assert _bank().tabular is not None
    assert _bank(_NoTable).tabular is None
    assert ref_probs(Q[1][0])[1] > 0.5  # "fast" prefers the fast action in state 0


# ---------------------------------------------------------------------------------------
# variant
# ---------------------------------------------------------------------------------------


def test_unknown_variant_is_refused_with_the_valid_names():
    with pytest.raises(ValueError) as exc:
        PolicyEvidenceParams(variant="masked")
    msg = str(exc.value)
    assert "'masked'" in msg
    for name in ("paper", "renormalised", "masked-combination"):
        assert repr(name) in msg
    assert VARIANTS == ("paper", "renormalised", "masked-combination")
    assert PolicyEvidenceParams().variant == "paper"


@BANKS
@pytest.mark.parametrize("likelihood", LIKELIHOODS)
def test_all_variants_agree_when_nothing_is_masked(bank_cls, likelihood):
    states, actions = [0, 1, 2, 1, 0, 2], [0, 1, 2, 0, 2, 1]
    masks = [ALL] * len(states)
    kw = dict(likelihood=likelihood, temperature=0.5, epsilon=0.1)
    expected = by_hand(states, actions, masks, "paper", **kw)
    for variant in VARIANTS:
        got = _source(_bank(bank_cls), variant=variant, **kw).log_likelihood(
            _batch(states, actions, masks))
        np.testing.assert_allclose(got, expected, rtol=1e-12)
    # the evidence is not trivially flat
    assert max(expected) - min(expected) > 1.0


@BANKS
@pytest.mark.parametrize("likelihood", LIKELIHOODS)
def test_masked_combination_gives_no_evidence_about_a_masked_capability(bank_cls, likelihood):
    states, actions = [0, 1, 2, 0, 2], [1, 1, 1, 0, 1]  # all enabled under NO_OPEN
    masks = [NO_OPEN] * len(states)
    src = _source(_bank(bank_cls), variant="masked-combination", likelihood=likelihood)
    got = src.log_likelihood(_batch(states, actions, masks))
    # c and c & ~open predict the same: exactly equal
    assert got[OPEN] == got[0]
    assert got[FAST | OPEN] == got[FAST]
    # the value: log pi*(a | s, c & {fast}) renormalised over {slow, fast}, by hand
    for c in range(4):
        expected = sum(math.log(ref_probs(Q[c & FAST][s], NO_OPEN, likelihood)[a])
                       for s, a in zip(states, actions))
        assert math.isclose(got[c], expected, rel_tol=1e-12)
    # while "fast" does get evidence (the learner mostly took the fast action)
    assert got[FAST] > got[0] + 0.5
    # the other variants score "open" with its own policy
    for variant in ("paper", "renormalised"):
        other = _source(_bank(bank_cls), variant=variant, likelihood=likelihood)
        ll = other.log_likelihood(_batch(states, actions, masks))
        if variant == "paper" or likelihood == "boltzmann":
            assert abs(ll[OPEN] - ll[0]) > 1e-3
        np.testing.assert_allclose(ll, by_hand(states, actions, masks, variant,
                                               likelihood=likelihood), rtol=1e-12)


@BANKS
def test_masked_combination_with_fast_masked_and_with_everything_masked(bank_cls):
    src = _source(_bank(bank_cls), variant="masked-combination")
    states, actions = [0, 1, 2], [2, 0, 2]
    got = src.log_likelihood(_batch(states, actions, [NO_FAST] * 3))
    assert got[FAST] == got[0] and got[FAST | OPEN] == got[OPEN]
    np.testing.assert_allclose(got, by_hand(states, actions, [NO_FAST] * 3,
                                            "masked-combination"), rtol=1e-12)
    # only "slow" enabled: every hypothesis predicts the only action with probability 1
    flat = src.log_likelihood(_batch(states, [0, 0, 0], [ONLY_SLOW] * 3))
    np.testing.assert_allclose(flat, [0.0] * 4, atol=1e-15)


@BANKS
@pytest.mark.parametrize("likelihood", LIKELIHOODS)
def test_masked_combination_with_mixed_masks_by_hand(bank_cls, likelihood):
    states = [0, 1, 2, 1, 0, 2]
    actions = [1, 2, 0, 1, 0, 2]
    masks = [NO_OPEN, NO_FAST, ONLY_SLOW, ALL, NO_OPEN, NO_FAST]
    src = _source(_bank(bank_cls), variant="masked-combination", likelihood=likelihood)
    got = src.log_likelihood(_batch(states, actions, masks))
    np.testing.assert_allclose(got, by_hand(states, actions, masks, "masked-combination",
                                            likelihood=likelihood), rtol=1e-12)
    # and the cache of per-mask tables does not leak between calls: a second, different
    # batch on the same source is still right
    got2 = src.log_likelihood(_batch(states[:3], actions[:3], masks[:3]))
    np.testing.assert_allclose(got2, by_hand(states[:3], actions[:3], masks[:3],
                                             "masked-combination",
                                             likelihood=likelihood), rtol=1e-12)


def test_an_action_needing_two_capabilities_masks_only_what_no_enabled_action_needs():
    """A fourth action needs fast and open. With open missing (open_door and it masked) the
    fast action still shows ``fast``: only open is masked, and ``c`` is scored as ``c & fast``.
    A capability is masked when some action needs it and no enabled action does, so with
    only the fourth action masked nothing is (``c`` scored as itself)."""
    req = np.vstack([REQ, [[True, True]]])
    q4 = {c: [row + [0.5 * c] for row in Q[c]] for c in range(4)}
    policies = []
    for c in range(4):
        t = TabularQ(3, 4)
        t.q = [row[:] for row in q4[c]]
        policies.append(t)
    bank = PolicyBank(SPACE, ACTIONS + ("both",), policies, policies[3].copy())
    src = PolicyEvidence(PolicyEvidenceParams(variant="masked-combination"))
    src.bind(EvidenceContext(capability_space=SPACE, n_actions=4, bank=bank,
                             requirements=req))
    states, actions = [0, 1, 2], [1, 0, 1]
    for mask, keep in (([True, True, False, False], FAST), ([True, False, True, False], OPEN),
                       ([True, True, True, False], FAST | OPEN), ([True, False, False, False], 0)):
        got = src.log_likelihood(EvidenceBatch.of(states, [a if mask[a] else 0 for a in actions],
                                                  np.array([mask] * 3)))
        expected = [sum(math.log(ref_probs(q4[c & keep][s], mask)[a if mask[a] else 0])
                        for s, a in zip(states, actions)) for c in range(4)]
        np.testing.assert_allclose(got, expected, rtol=1e-12)
        assert (len(set(np.round(got, 12))) > 1) == (keep != 0)


def test_masked_combination_leaves_the_masked_marginal_at_its_prior():
    """With an independent prior, L[c] = L[c & ~open] factorises the posterior: the
    marginal of the masked capability is exactly its prior marginal."""
    model = JointCapabilityModel(SPACE, SPACE.independent_log_prior((0.8, 0.3)))
    src = _source(_bank(), variant="masked-combination")
    model.update(src.log_likelihood(_batch([0, 1, 2, 0], [1, 1, 1, 0], [NO_OPEN] * 4)))
    m = model.marginals
    assert math.isclose(m[1], 0.3, rel_tol=1e-12)
    assert abs(m[0] - 0.8) > 0.01  # fast did move
    paper = JointCapabilityModel(SPACE, SPACE.independent_log_prior((0.8, 0.3)))
    paper.update(_source(_bank()).log_likelihood(
        _batch([0, 1, 2, 0], [1, 1, 1, 0], [NO_OPEN] * 4)))
    assert abs(paper.marginals[1] - 0.3) > 0.01  # the paper variant does move it


def test_masked_combination_needs_the_requirements():
    src = _source(_bank(), requirements=None, variant="masked-combination")
    with pytest.raises(ConfigError, match="requirements"):
        src.log_likelihood(_batch([0], [0], [NO_OPEN]))


@BANKS
@pytest.mark.parametrize("likelihood", LIKELIHOODS)
def test_renormalised_differs_from_paper_when_a_masked_action_was_preferred(bank_cls,
                                                                            likelihood):
    """Under "fast", state 0's preferred action is ``fast``; with it masked the learner
    took ``slow``. The paper variant penalises "fast" for that; the others do not."""
    bank = _bank(bank_cls)
    batch = _batch([0], [0], [NO_FAST])
    paper = _source(bank, likelihood=likelihood).log_likelihood(batch)
    renorm = _source(bank, variant="renormalised", likelihood=likelihood).log_likelihood(batch)
    masked = _source(bank, variant="masked-combination",
                     likelihood=likelihood).log_likelihood(batch)
    assert math.isclose(paper[FAST], math.log(ref_probs(Q[FAST][0], None, likelihood)[0]),
                        rel_tol=1e-12)
    assert math.isclose(renorm[FAST], math.log(ref_probs(Q[FAST][0], NO_FAST, likelihood)[0]),
                        rel_tol=1e-12)
    assert renorm[FAST] > paper[FAST] + 0.1
    # masked-combination: "fast" is scored as "none" (its action cannot be shown)
    assert masked[FAST] == masked[0]
    assert math.isclose(masked[FAST], math.log(ref_probs(Q[0][0], NO_FAST, likelihood)[0]),
                        rel_tol=1e-12)
    # the paper's likelihood ranks "none" above "fast" after this pair
    assert paper[0] > paper[FAST]


# ---------------------------------------------------------------------------------------
# tolerance
# ---------------------------------------------------------------------------------------


def test_tolerance_by_hand():
    q = np.array([1.0, 0.75, -1.0, 0.5])
    eps = 0.1

    def probs(tol, enabled=None):
        p = PolicyEvidenceParams(likelihood="epsilon-greedy", epsilon=eps, tolerance=tol)
        return np.exp(policy_log_probs(q, enabled, p))

    # tolerance 0: only the argmax is greedy
    np.testing.assert_allclose(probs(0.0), [0.9 + 0.025, 0.025, 0.025, 0.025], rtol=1e-12)
    np.testing.assert_allclose(probs(0.2), probs(0.0), rtol=1e-12)  # 0.75 is 0.25 behind
    # within tolerance (the boundary 1.0 - 0.25 = 0.75 included): a two-way tie
    np.testing.assert_allclose(probs(0.25), [0.45 + 0.025, 0.45 + 0.025, 0.025, 0.025],
                               rtol=1e-12)
    np.testing.assert_allclose(probs(0.5), [0.3 + 0.025, 0.3 + 0.025, 0.025, 0.3 + 0.025],
                               rtol=1e-12)
    np.testing.assert_allclose(probs(10.0), [0.25] * 4, rtol=1e-12)  # no evidence at all
    # with the best action masked, "best" is the best enabled one (0.75): 0.5 is within 0.25
    np.testing.assert_allclose(probs(0.25, np.array([False, True, True, True])),
                               [0.0, 0.45 + eps / 3, eps / 3, 0.45 + eps / 3], rtol=1e-12)


def test_tolerance_does_not_affect_boltzmann():
    q = np.array([1.0, 0.75, -1.0, 0.5])
    base = policy_log_probs(q, None, PolicyEvidenceParams())
    wide = policy_log_probs(q, None, PolicyEvidenceParams(tolerance=5.0))
    np.testing.assert_array_equal(base, wide)


@pytest.mark.parametrize("tol", [-0.1, -1e-9])
def test_negative_tolerance_is_refused(tol):
    with pytest.raises(ValueError, match="tolerance"):
        PolicyEvidenceParams(tolerance=tol)


@BANKS
@pytest.mark.parametrize("variant", VARIANTS)
def test_near_tied_actions_carry_no_evidence_with_tolerance(bank_cls, variant):
    """State 2 under "fast+open": fast = 1.5, open_door = 1.25. With tolerance 0.25 the two
    are equally likely under that hypothesis; with tolerance 0 only fast is greedy."""
    bank = _bank(bank_cls)
    both = 3

    def ll(action, tol):
        src = _source(bank, variant=variant, likelihood="epsilon-greedy", epsilon=0.1,
                      tolerance=tol)
        return src.log_likelihood(_batch([2], [action], [ALL]))

    wide_fast, wide_open = ll(1, 0.25), ll(2, 0.25)
    assert wide_fast[both] == wide_open[both]
    assert math.isclose(wide_fast[both], math.log(0.9 / 2 + 0.1 / 3), rel_tol=1e-12)
    narrow_fast, narrow_open = ll(1, 0.0), ll(2, 0.0)
    assert math.isclose(narrow_fast[both], math.log(0.9 + 0.1 / 3), rel_tol=1e-12)
    assert math.isclose(narrow_open[both], math.log(0.1 / 3), rel_tol=1e-12)
    # every combination, by hand
    for action in (1, 2):
        for tol in (0.0, 0.25, 0.75):
            np.testing.assert_allclose(
                ll(action, tol),
                by_hand([2], [action], [ALL], variant, likelihood="epsilon-greedy",
                        epsilon=0.1, tolerance=tol), rtol=1e-12)


# ---------------------------------------------------------------------------------------
# min_state_visits
# ---------------------------------------------------------------------------------------

# pre-training updates per (combination, state): the fewest per state are 10, 2 and 0
VISITS = {0: [10, 2, 7], 1: [12, 5, 7], 2: [10, 5, 0], 3: [11, 9, 8]}
STATES = [0, 1, 2, 0, 1, 0]
CHOSEN = [1, 0, 2, 2, 1, 0]
MASKS = [ALL, NO_OPEN, NO_FAST, NO_FAST, ALL, NO_OPEN]


def _rows(keep_states):
    rows = [i for i, s in enumerate(STATES) if s in keep_states]
    return [STATES[i] for i in rows], [CHOSEN[i] for i in rows], [MASKS[i] for i in rows]


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("likelihood", LIKELIHOODS)
def test_pairs_in_under_visited_states_are_ignored(variant, likelihood):
    bank = _bank(visits=VISITS)
    assert bank.visits.tolist() == [VISITS[c] for c in range(4)]
    src = _source(bank, variant=variant, likelihood=likelihood, min_state_visits=5)
    got = src.log_likelihood(_batch(STATES, CHOSEN, MASKS))
    # only state 0 (fewest visits 10 >= 5) is scored
    s0 = _rows({0})
    np.testing.assert_allclose(got, by_hand(*s0, variant, likelihood=likelihood), rtol=1e-12)
    # the batch without the under-visited pairs gives the same L
    np.testing.assert_allclose(got, src.log_likelihood(_batch(*s0)), rtol=1e-12)
    # and the filter matters: without it the value differs
    plain = _source(_bank(visits=VISITS), variant=variant, likelihood=likelihood)
    full = plain.log_likelihood(_batch(STATES, CHOSEN, MASKS))
    np.testing.assert_allclose(full, by_hand(STATES, CHOSEN, MASKS, variant,
                                             likelihood=likelihood), rtol=1e-12)
    assert np.abs(full - got).max() > 1e-3


@pytest.mark.parametrize("variant", VARIANTS)
def test_min_state_visits_boundary_counts_as_reliable(variant):
    # fewest visits in state 1 is exactly 2: reliable at 2, not at 3
    at = _source(_bank(visits=VISITS), variant=variant, min_state_visits=2)
    np.testing.assert_allclose(at.log_likelihood(_batch(STATES, CHOSEN, MASKS)),
                               by_hand(*_rows({0, 1}), variant), rtol=1e-12)
    above = _source(_bank(visits=VISITS), variant=variant, min_state_visits=3)
    np.testing.assert_allclose(above.log_likelihood(_batch(STATES, CHOSEN, MASKS)),
                               by_hand(*_rows({0}), variant), rtol=1e-12)
    # min_state_visits = 1 drops only state 2 (one policy never updated there)
    one = _source(_bank(visits=VISITS), variant=variant, min_state_visits=1)
    np.testing.assert_allclose(one.log_likelihood(_batch(STATES, CHOSEN, MASKS)),
                               by_hand(*_rows({0, 1}), variant), rtol=1e-12)


@pytest.mark.parametrize("variant", VARIANTS)
def test_a_batch_of_only_under_visited_pairs_is_no_evidence(variant):
    src = _source(_bank(visits=VISITS), variant=variant, min_state_visits=5)
    got = src.log_likelihood(_batch([1, 2, 2], [0, 2, 1], [ALL, NO_OPEN, ALL]))
    assert got.shape == (4,)
    np.testing.assert_array_equal(got, np.zeros(4))


def _bank_without_visits(cls=TabularQ) -> PolicyBank:
    bank = _bank(cls, visits=VISITS)
    del bank.policies[2].visits  # one policy that does not record visits
    assert bank.visits is None
    return bank


def test_min_state_visits_without_visit_counts_is_a_config_error():
    src = _source(_bank_without_visits(), min_state_visits=1)
    with pytest.raises(ConfigError, match="min_state_visits"):
        src.log_likelihood(_batch(STATES, CHOSEN, MASKS))
    # without the option the same bank is fine (and is scored by the paper's Eq. 4)
    ok = _source(_bank_without_visits())
    np.testing.assert_allclose(ok.log_likelihood(_batch(STATES, CHOSEN, MASKS)),
                               by_hand(STATES, CHOSEN, MASKS, "paper"), rtol=1e-12)


def test_min_state_visits_with_a_generic_bank_without_visit_counts_is_a_config_error():
    src = _source(_bank_without_visits(_NoTable), min_state_visits=1)
    with pytest.raises(ConfigError, match="min_state_visits"):
        src.log_likelihood(_batch(STATES, CHOSEN, MASKS))


@pytest.mark.parametrize("n", [-1, -5])
def test_negative_min_state_visits_is_refused(n):
    with pytest.raises(ValueError, match="min_state_visits"):
        PolicyEvidenceParams(min_state_visits=n)


# ---------------------------------------------------------------------------------------
# EvidenceBatch.of
# ---------------------------------------------------------------------------------------


def test_evidence_batch_of_converts():
    b = EvidenceBatch.of([3, 1], [2.0, 0.0], [[1, 0, 1], [0, 1, 1]], step=7, extras=["x", "y"])
    assert b.observations == (3, 1)
    assert b.actions.dtype == np.intp and b.actions.tolist() == [2, 0]
    assert b.enabled.dtype == bool
    assert b.enabled.tolist() == [[True, False, True], [False, True, True]]
    assert b.step == 7 and b.extras == ("x", "y") and len(b) == 2


@pytest.mark.parametrize("obs, actions, enabled, sizes", [
    ([0, 1, 2], [0, 1], [ALL, ALL], "got 3, (2,), (2, 3)"),        # observations
    ([0, 1], [0, 1, 2], [ALL, ALL], "got 2, (3,), (2, 3)"),        # actions
    ([0, 1], [0, 1], [ALL, ALL, ALL], "got 2, (2,), (3, 3)"),      # mask rows
    ([0, 1], [[0, 1]], [ALL, ALL], "got 2, (1, 2), (2, 3)"),       # 2-D actions
    ([0, 1], [0, 1], ALL[:2], "got 2, (2,), (2,)"),                 # 1-D mask
])
def test_evidence_batch_of_mismatched_shapes_name_the_sizes(obs, actions, enabled, sizes):
    """The message names the sizes: observations, then actions, then the mask."""
    with pytest.raises(ValueError) as exc:
        EvidenceBatch.of(obs, actions, enabled)
    assert sizes in str(exc.value)


def test_evidence_batch_of_accepts_consistent_shapes_with_empty_batches():
    b = EvidenceBatch.of([], [], np.zeros((0, 3), dtype=bool))
    assert len(b) == 0 and b.enabled.shape == (0, 3)
