"""Session: the online estimator of paper Alg. 1."""

from __future__ import annotations

import math

import numpy as np
import pytest

from capframe.capabilities import CapabilitySpace
from capframe.errors import ConfigError, EvidenceError
from capframe.interfaces import EvidenceSource
from capframe.session import Session
from capframe_plugins.models.joint import JointCapabilityModel

SPACE = CapabilitySpace(("fast", "open"))
# actions: 0 slow (needs nothing), 1 fast move (fast), 2 open door (open), 3 both
REQ = SPACE.requirement_matrix([(), ("fast",), ("open",), ("fast", "open")])
PRIOR = [0.04, 0.16, 0.16, 0.64]


class Fixed(EvidenceSource):
    """Returns the same vector for every batch and records the batches."""

    def __init__(self, ll, name="fixed"):
        self.ll = np.asarray(ll, dtype=np.float64)
        self.name = name
        self.batches = []

    def log_likelihood(self, batch):
        self.batches.append(batch)
        return self.ll


class PerAction(EvidenceSource):
    """L[i] = sum over the batch of table[i][a] (depends on the batch's content)."""

    name = "per-action"

    def __init__(self, table):
        self.table = np.asarray(table, dtype=np.float64)
        self.batches = []

    def log_likelihood(self, batch):
        self.batches.append(batch)
        return self.table[:, batch.actions].sum(axis=1)


def _session(sources=(), **kw) -> Session:
    model = JointCapabilityModel(SPACE, SPACE.independent_log_prior(0.8))
    return Session(SPACE, REQ, model, sources, **kw)


def _posterior(*lls):
    w = [PRIOR[i] * math.prod(math.exp(ll[i]) for ll in lls) for i in range(4)]
    z = sum(w)
    return [x / z for x in w]


def test_starts_at_the_prior_with_everything_enabled():
    s = _session()
    np.testing.assert_allclose(s.probabilities, PRIOR, rtol=1e-12)
    np.testing.assert_allclose(s.marginals, [0.8, 0.8], rtol=1e-12)
    assert s.marginal_dict() == pytest.approx({"fast": 0.8, "open": 0.8})
    assert s.enabled_actions == [0, 1, 2, 3]
    assert s.estimate == 3
    assert s.n_evidence == 0 and s.n_updates == 0


def test_exploratory_pairs_are_ignored():
    src = Fixed([0.0, -5.0, 0.0, -5.0])
    s = _session([src], batch_length=10)
    for t in range(35):
        assert s.observe(t, t % 4, exploratory=True) is False
    assert s.n_evidence == 0 and s.n_updates == 0 and src.batches == []
    np.testing.assert_allclose(s.probabilities, PRIOR, rtol=1e-12)
    s.flush()  # nothing pending: no update
    assert s.n_updates == 0 and src.batches == []


def test_update_every_l_non_exploratory_pairs_and_only_those_pairs_are_scored():
    src = Fixed([0.0, -1.0, 0.0, -1.0])
    s = _session([src], batch_length=10)
    kept_obs, kept_actions, results = [], [], []
    for t in range(40):
        exploratory = t % 3 == 0
        a = (t * 7) % 4
        r = s.observe(100 + t, a, exploratory=exploratory)
        results.append((exploratory, r))
        if not exploratory:
            kept_obs.append(100 + t)
            kept_actions.append(a)
    # 26 non-exploratory pairs -> updates at the 10th and 20th
    assert s.n_evidence == 26 and s.n_updates == 2 and len(src.batches) == 2
    true_at = [i for i, (_, r) in enumerate(results) if r]
    non_expl_index = np.cumsum([not e for e, _ in results])
    assert [int(non_expl_index[i]) for i in true_at] == [10, 20]
    assert all(not e for e, r in results if r)
    b0, b1 = src.batches
    assert list(b0.observations) == kept_obs[:10] and b0.actions.tolist() == kept_actions[:10]
    assert list(b1.observations) == kept_obs[10:20] and b1.actions.tolist() == kept_actions[10:20]
    assert (b0.step, b1.step) == (0, 10)
    assert len(b0) == 10 and b0.enabled.shape == (10, 4)


def test_posterior_replaces_the_prior_after_each_batch():
    table = [[0.0, -0.5, -1.0, 0.0], [-1.0, 0.0, -2.0, -0.5],
             [0.0, -1.5, 0.0, -1.0], [-0.2, 0.0, 0.0, -3.0]]
    src = PerAction(table)
    s = _session([src], batch_length=3)
    for a in (0, 1, 2):
        s.observe(0, a, exploratory=False)
    l1 = [sum(table[i][a] for a in (0, 1, 2)) for i in range(4)]
    np.testing.assert_allclose(s.probabilities, _posterior(l1), rtol=1e-12)
    for a in (3, 3, 0):
        s.observe(0, a, exploratory=False)
    l2 = [sum(table[i][a] for a in (3, 3, 0)) for i in range(4)]
    # prior x L1 x L2, not prior x L2
    np.testing.assert_allclose(s.probabilities, _posterior(l1, l2), rtol=1e-12)
    assert not np.allclose(s.probabilities, _posterior(l2), rtol=1e-6)


def test_absent_capability_masks_the_actions_that_require_it():
    no_fast = Fixed(np.log([0.5, 0.01, 0.5, 0.01]))
    s = _session([no_fast], batch_length=2)
    assert s.enabled_actions == [0, 1, 2, 3]
    s.observe(0, 0, exploratory=False)
    assert s.enabled_actions == [0, 1, 2, 3]  # no update yet
    assert s.observe(0, 0, exploratory=False) is True
    m = s.marginals
    assert m[0] < 0.5 <= m[1]
    np.testing.assert_allclose(m, np.array(_posterior(no_fast.ll)) @ SPACE.bits, rtol=1e-12)
    assert s.enabled_actions == [0, 2]
    np.testing.assert_array_equal(s.enabled_mask, [True, False, True, False])
    assert s.estimate == SPACE.combination_index("open")


def test_estimate_and_mask_at_the_threshold_boundary():
    """P(c) == d counts as present (paper: P(c) >= d); one ulp above d does not."""
    m_fast, m_open = _session().marginals.tolist()  # the prior's marginals, ~0.8 each
    at = _session(threshold=m_fast)
    assert at.estimate & 1 and 1 in at.enabled_actions
    above = _session(threshold=float(np.nextafter(max(m_fast, m_open), 1.0)))
    assert above.estimate == 0 and above.enabled_actions == [0]
    s2 = _session(threshold=0.9)
    assert s2.estimate == 0 and s2.enabled_actions == [0]  # 0.8 < 0.9
    s3 = _session(threshold=0.0)
    assert s3.estimate == 3 and s3.enabled_actions == [0, 1, 2, 3]


def test_flush_scores_a_partial_batch():
    src = Fixed([0.0, -1.0, -2.0, -3.0])
    s = _session([src], batch_length=10)
    for a in (0, 1, 2):
        s.observe(5, a, exploratory=False)
    assert s.n_updates == 0
    s.flush()
    assert s.n_updates == 1 and len(src.batches) == 1
    assert src.batches[0].actions.tolist() == [0, 1, 2] and src.batches[0].step == 0
    np.testing.assert_allclose(s.probabilities, _posterior(src.ll), rtol=1e-12)
    s.flush()  # nothing pending now
    assert s.n_updates == 1 and len(src.batches) == 1
    for t in range(10):
        r = s.observe(5, 0, exploratory=False)
        assert r is (t == 9)
    assert src.batches[1].step == 3 and len(src.batches[1]) == 10


def test_enabled_at_choice_time_reaches_the_batch():
    src = Fixed([0.0] * 4)
    s = _session([src], batch_length=3)
    s.observe(0, 0, exploratory=False)                                  # current mask
    s.observe(1, 2, exploratory=False, enabled=[0, 2])                  # indices
    s.observe(2, 1, exploratory=False, enabled=np.array([1, 1, 0, 0], bool))  # bool mask
    np.testing.assert_array_equal(src.batches[0].enabled,
                                  [[1, 1, 1, 1], [1, 0, 1, 0], [1, 1, 0, 0]])


def test_sources_add_up_and_contributions_are_recorded():
    a = Fixed([0.0, -1.0, 0.0, -1.0], name="a")
    b = Fixed([0.0, 0.0, -2.0, -2.0], name="b")
    s = _session([a, b], batch_length=1, record_contributions=True)
    s.observe(0, 0, exploratory=False)
    np.testing.assert_allclose(s.probabilities, _posterior(a.ll + b.ll), rtol=1e-12)
    assert [c["source"] for c in s.contributions] == ["a", "b"]
    np.testing.assert_array_equal(s.contributions[1]["L"], b.ll)


def test_add_evidence_is_immediate_and_independent_of_the_batch():
    src = Fixed([0.0] * 4)
    s = _session([src], batch_length=3)
    s.observe(0, 0, exploratory=False)
    s.add_evidence(np.log([1.0, 1.0, 0.1, 0.1]), source="camera")
    assert s.n_updates == 1 and src.batches == []
    np.testing.assert_allclose(s.probabilities, _posterior(np.log([1.0, 1.0, 0.1, 0.1])),
                               rtol=1e-12)
    s.observe(0, 0, exploratory=False)
    assert s.observe(0, 0, exploratory=False) is True  # the pending pair still counts
    assert len(src.batches[0]) == 3


def test_evidence_error_names_the_source_and_the_step():
    bad = Fixed([0.0, np.nan, 0.0, 0.0], name="detector")
    s = _session([bad], batch_length=10)
    before = s.model.log_probabilities
    for _ in range(9):
        s.observe(0, 0, exploratory=False)
    with pytest.raises(EvidenceError) as exc:
        s.observe(0, 0, exploratory=False)
    msg = str(exc.value)
    assert "'detector'" in msg and "step 10" in msg and "NaN" in msg
    np.testing.assert_array_equal(s.model.log_probabilities, before)
    assert s.n_updates == 0 and s.enabled_actions == [0, 1, 2, 3]


def test_evidence_error_for_a_source_ruling_out_everything_names_it():
    s = _session([Fixed([-np.inf] * 4, name="vision")], batch_length=2)
    s.observe(0, 0, exploratory=False)
    before = s.model.log_probabilities
    with pytest.raises(EvidenceError) as exc:
        s.observe(0, 0, exploratory=False)
    assert "'vision'" in str(exc.value) and "step 2" in str(exc.value)
    assert "rules out every combination" in str(exc.value)
    np.testing.assert_array_equal(s.model.log_probabilities, before)


def test_wrong_shape_names_the_source():
    s = _session()
    with pytest.raises(EvidenceError) as exc:
        s.add_evidence(np.zeros(3), source="camera")
    assert "'camera'" in str(exc.value) and "(4,)" in str(exc.value)
    assert s.n_updates == 0


@pytest.mark.parametrize("kw", [{"threshold": 1.5}, {"threshold": -0.1}, {"batch_length": 0},
                                {"batch_length": 2.5}])
def test_bad_settings_are_config_errors(kw):
    with pytest.raises(ConfigError):
        _session(**kw)


def test_requirements_shape_is_checked():
    model = JointCapabilityModel(SPACE)
    with pytest.raises(ConfigError, match="requirements"):
        Session(SPACE, np.zeros((4, 3), dtype=bool), model)


def test_sources_are_bound_to_the_context():
    from capframe.interfaces import EvidenceContext

    src = Fixed([0.0] * 4)
    ctx = EvidenceContext(capability_space=SPACE, n_actions=4)
    _session([src], context=ctx)
    assert src.context is ctx
