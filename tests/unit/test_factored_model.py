"""The factored capability model against the exact joint and brute-force Bayes."""

import numpy as np
import pytest

import capframe
from capframe.capabilities import CapabilitySpace
from capframe.errors import EvidenceError
from capframe.factors import check_factors, expand, projection
from capframe.testing import check_capability_model
from capframe_plugins.models.factored import FactoredCapabilityModel, FactoredParams
from capframe_plugins.models.joint import JointCapabilityModel


def space(k):
    return CapabilitySpace(tuple(f"c{j}" for j in range(k)))


def random_factors(rng, k, n, max_scope):
    out = []
    for _ in range(n):
        size = int(rng.integers(1, max_scope + 1))
        scope = tuple(sorted(rng.choice(k, size=size, replace=False).tolist()))
        out.append((scope, rng.normal(scale=2.0, size=1 << size)))
    return out


def test_projection_maps_patterns_to_their_restriction():
    # scope (1, 3, 4): index bit 0 is capability 1, bit 1 capability 3, bit 2 capability 4
    proj = projection((1, 3, 4), (1, 4))
    for i in range(8):
        c1, c4 = i & 1, i >> 2 & 1
        assert proj[i] == c1 | c4 << 1


def test_expand_is_the_sum_of_the_factors_over_the_combinations():
    f = [((0,), np.array([0.0, 2.0])), ((1, 2), np.array([1.0, 0.0, 0.0, -3.0]))]
    dense = expand(f, 3)
    for c in range(8):
        b = [c >> j & 1 for j in range(3)]
        want = 2.0 * b[0] + {(0, 0): 1.0, (1, 0): 0.0, (0, 1): 0.0, (1, 1): -3.0}[(b[1], b[2])]
        assert dense[c] == want


@pytest.mark.parametrize("change_rate,forgetting", [(0.0, 0.0), (1e-2, 0.0), (0.0, 0.1),
                                                    (1e-3, 0.05)])
def test_equals_the_exact_joint_while_the_blocks_hold_every_factor(change_rate, forgetting):
    rng = np.random.default_rng(1)
    k = 6
    s = space(k)
    joint = JointCapabilityModel(s, s.independent_log_prior(0.8), forgetting=forgetting,
                                 change_rate=change_rate)
    fact = FactoredCapabilityModel(s, 0.8, forgetting=forgetting, change_rate=change_rate,
                                   max_block=6)
    for _ in range(30):
        batch = random_factors(rng, k, 3, 2)
        joint.update(expand(batch, k))
        fact.update_factors(batch)
        assert np.allclose(fact.marginals, joint.marginals, atol=1e-9)
    assert fact.exact and fact.projections == 0
    assert np.allclose(fact.probabilities, joint.probabilities, atol=1e-9)


def test_projects_beyond_max_block_and_stays_close():
    rng = np.random.default_rng(2)
    k = 8
    s = space(k)
    joint = JointCapabilityModel(s, s.independent_log_prior(0.8))
    fact = FactoredCapabilityModel(s, 0.8, max_block=2)
    for _ in range(20):
        batch = random_factors(rng, k, 2, 2)
        batch = [(sc, 0.3 * t) for sc, t in batch]
        joint.update(expand(batch, k))
        fact.update_factors(batch)
    assert fact.projections > 0 and not fact.exact
    assert np.isclose(fact.probabilities.sum(), 1.0)
    gap = np.abs(fact.marginals - joint.marginals).max()
    assert 0.0 < gap < 0.2


def test_single_capability_factors_keep_every_capability_on_its_own_at_k_24():
    k = 24
    fact = FactoredCapabilityModel(space(k), 0.8, change_rate=1e-4)
    for j in range(k):
        fact.update_factors([((j,), np.array([0.0, -1.0 if j % 2 else 1.0]))])
    assert fact.blocks == {} and fact.exact
    m = fact.marginals
    assert (m[1::2] < 0.8).all() and (m[0::2] > 0.8).all()
    with pytest.raises(EvidenceError, match="does not list its 2\\*\\*24"):
        fact.log_probabilities


def test_bad_evidence_leaves_the_belief_unchanged():
    fact = FactoredCapabilityModel(space(4), 0.8, max_block=4, change_rate=1e-3)
    fact.update_factors([((0, 1), np.array([0.0, 1.0, 2.0, 3.0]))])
    before = (fact.marginals, dict(fact.blocks), fact.lo.copy())
    with pytest.raises(EvidenceError, match="rules out every combination"):
        fact.update_factors([((2,), np.array([0.0, 1.0])),
                             ((0, 1), np.full(4, -np.inf))])
    assert np.array_equal(fact.marginals, before[0])
    assert fact.blocks.keys() == before[1].keys() and np.array_equal(fact.lo, before[2])


def test_dense_evidence_and_a_coupled_prior():
    s = space(3)
    fact = FactoredCapabilityModel(s, 0.8)
    with pytest.raises(EvidenceError, match="shape"):
        fact.update(np.zeros(4))
    coupled = np.log(np.array([0.5, 0.1, 0.1, 0.1, 0.05, 0.05, 0.05, 0.05]))
    with pytest.raises(EvidenceError, match="independent across"):
        fact.reset(coupled)
    with pytest.raises(ValueError, match="max_block"):
        FactoredParams(max_block=40)


def test_check_factors_names_what_is_wrong():
    with pytest.raises(EvidenceError, match="increasing capability indices"):
        check_factors([((1, 0), np.zeros(4))], 3, "src")
    with pytest.raises(EvidenceError, match="needs 4 real numbers"):
        check_factors([((0, 1), np.zeros(3))], 3, "src")
    with pytest.raises(EvidenceError, match="NaN"):
        check_factors([((0,), np.array([0.0, np.nan]))], 3, "src")
    with pytest.raises(EvidenceError, match="list of"):
        check_factors(np.zeros(8), 3, "src")


def test_the_model_kit_passes():
    spec = capframe.get_registry().get("capability-model", "factored")
    assert check_capability_model(spec)
