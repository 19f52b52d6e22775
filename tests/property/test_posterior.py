"""Properties of the exact posterior (JointCapabilityModel) and of the Session around it.

The reference computations here (``brute_force_posterior``, ``_ref_*``) are written in plain
Python from Bayes' rule and do not call the library's own normalisation.
"""

from __future__ import annotations

import math

import hypothesis.strategies as st
import numpy as np
import pytest
from hypothesis import given, note, settings
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from capframe.capabilities import CapabilitySpace
from capframe.errors import EvidenceError
from capframe.interfaces import EvidenceSource
from capframe.session import Session
from capframe_plugins.models.joint import JointCapabilityModel

from strategies import (
    capability_spaces,
    independent_priors,
    log_likelihoods,
    spaces_with_evidence,
)

# ---------------------------------------------------------------------------------------
# Independent reference implementations
# ---------------------------------------------------------------------------------------


def brute_force_posterior(k: int, p: tuple[float, ...], lls) -> list[float]:
    """Bayes with products of probabilities: P(i | e) = P(i) prod_u exp(L_u[i]) / Z, with the
    prior P(i) = prod_j (p_j if capability j is in combination i else 1 - p_j)."""
    weights = []
    for i in range(2**k):
        prior = math.prod(p[j] if (i >> j) & 1 else 1.0 - p[j] for j in range(k))
        likelihood = math.prod(math.exp(float(L[i])) for L in lls)  # exp(-inf) == 0
        weights.append(prior * likelihood)
    z = math.fsum(weights)
    return [w / z for w in weights]


def brute_force_marginals(k: int, post: list[float]) -> list[float]:
    return [math.fsum(q for i, q in enumerate(post) if (i >> j) & 1) for j in range(k)]


def _ref_log_prior(k: int, p: float) -> list[float]:
    return [sum(math.log(p) if (i >> j) & 1 else math.log(1.0 - p) for j in range(k))
            for i in range(2**k)]


def _ref_normalise(log_values: list[float]) -> list[float]:
    finite = [v for v in log_values if v != -math.inf]
    m = max(finite)
    z = m + math.log(math.fsum(math.exp(v - m) for v in finite))
    return [v - z if v != -math.inf else -math.inf for v in log_values]


def _model(space: CapabilitySpace, p: float | tuple = 0.8) -> JointCapabilityModel:
    return JointCapabilityModel(space, space.independent_log_prior(p))


def _session(space: CapabilitySpace, sources=(), p: float = 0.8, **kw) -> Session:
    req = np.eye(space.k, dtype=bool)  # action j requires capability j
    return Session(space, req, _model(space, p), sources, **kw)


def _bad(ll: np.ndarray, positions: list[int], value: float) -> np.ndarray:
    out = ll.copy()
    for i in positions:
        out[i % len(out)] = value
    return out


# ---------------------------------------------------------------------------------------
# Normalisation
# ---------------------------------------------------------------------------------------


@given(spaces_with_evidence(), st.data())
def test_posterior_sums_to_one_and_ruled_out_stays_zero(space_lls, data):
    space, lls = space_lls
    common = int(np.flatnonzero(np.isfinite(np.stack(lls)).all(axis=0))[0])
    prior = data.draw(log_likelihoods(space.n_combinations, keep=common), label="log prior")
    model = JointCapabilityModel(space, prior)
    ruled_out = np.isneginf(prior)
    for ll in lls:
        model.update(ll)
        ruled_out |= np.isneginf(ll)
        probs = model.probabilities
        assert math.isclose(math.fsum(probs.tolist()), 1.0, rel_tol=0, abs_tol=1e-12)
        assert (probs[ruled_out] == 0.0).all()
        assert (probs[~ruled_out] > 0.0).any()
        m = model.marginals
        assert ((m >= -1e-12) & (m <= 1 + 1e-12)).all()
        np.testing.assert_allclose(m, probs @ space.bits, rtol=1e-12, atol=1e-15)


@given(spaces_with_evidence(), st.floats(-1e6, 1e6, allow_nan=False))
def test_adding_a_constant_to_a_log_likelihood_changes_nothing(space_lls, c):
    space, lls = space_lls
    plain, shifted = _model(space), _model(space)
    s_plain, s_shifted = _session(space), _session(space)
    for ll in lls:
        plain.update(ll)
        shifted.update(ll + c)
        s_plain.add_evidence(ll)
        s_shifted.add_evidence(ll + c)
    np.testing.assert_allclose(shifted.probabilities, plain.probabilities, rtol=1e-7, atol=1e-12)
    np.testing.assert_array_equal(np.isneginf(shifted.log_probabilities),
                                  np.isneginf(plain.log_probabilities))
    np.testing.assert_allclose(s_shifted.marginals, s_plain.marginals, rtol=1e-7, atol=1e-12)


@pytest.mark.parametrize("c", [1e17, 1e300, -1e300])
def test_huge_common_offset_keeps_posterior_normalised(c):
    space = CapabilitySpace(("fast", "open"))
    ll = np.array([0.0, 1.0, 2.0, 3.0])
    plain, shifted = _model(space), _model(space)
    plain.update(ll)
    shifted.update(ll + c)  # the same evidence, but float64 cannot hold 1e17 + 1 exactly
    assert not np.isnan(shifted.probabilities).any()
    assert math.isclose(shifted.probabilities.sum(), 1.0, abs_tol=1e-9)
    assert np.all((shifted.marginals >= 0) & (shifted.marginals <= 1 + 1e-12))
    # where the offset keeps the differences representable, the posterior is the plain one
    moderate = _model(space)
    moderate.update(ll + 1e12)
    np.testing.assert_allclose(moderate.probabilities, plain.probabilities, rtol=1e-3)


# ---------------------------------------------------------------------------------------
# Order of batches
# ---------------------------------------------------------------------------------------


@given(spaces_with_evidence(min_size=2, max_size=6), st.data())
def test_batches_in_any_order_give_the_same_posterior(space_lls, data):
    space, lls = space_lls
    order = data.draw(st.permutations(range(len(lls))))
    a, b = _model(space), _model(space)
    sa, sb = _session(space), _session(space)
    for ll in lls:
        a.update(ll)
        sa.add_evidence(ll)
    for i in order:
        b.update(lls[i])
        sb.add_evidence(lls[i])
    np.testing.assert_allclose(b.probabilities, a.probabilities, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(sb.probabilities, sa.probabilities, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(sb.marginals, sa.marginals, rtol=1e-9, atol=1e-15)
    assert sa.n_updates == sb.n_updates == len(lls)


class TableSource(EvidenceSource):
    """L[i] = sum over the batch of table[i][action]; records every batch it scores."""

    name = "table"

    def __init__(self, table):
        self.table = np.asarray(table, dtype=np.float64)  # (2**k, n_actions)
        self.batches = []

    def log_likelihood(self, batch):
        self.batches.append(batch)
        return self.table[:, batch.actions].sum(axis=1)


@given(capability_spaces(max_k=3), st.data())
def test_session_batches_through_a_source_commute(space, data):
    n_actions = 4
    table = data.draw(st.lists(st.lists(st.floats(-6, 0), min_size=n_actions,
                                        max_size=n_actions),
                               min_size=space.n_combinations, max_size=space.n_combinations))
    batches = data.draw(st.lists(st.lists(st.integers(0, n_actions - 1), min_size=3,
                                          max_size=3), min_size=2, max_size=5))
    order = data.draw(st.permutations(range(len(batches))))
    req = np.zeros((n_actions, space.k), dtype=bool)
    results = []
    for seq in (batches, [batches[i] for i in order]):
        s = Session(space, req, _model(space), [TableSource(table)], batch_length=3)
        for b in seq:
            for a in b:
                s.observe(0, a, exploratory=False)
        assert s.n_updates == len(batches)
        results.append(s.probabilities)
    np.testing.assert_allclose(results[1], results[0], rtol=1e-9, atol=1e-15)


# ---------------------------------------------------------------------------------------
# Against a brute-force Bayes computation
# ---------------------------------------------------------------------------------------


@given(spaces_with_evidence(min_k=1, max_k=3), st.data())
def test_equals_brute_force_bayes(space_lls, data):
    space, lls = space_lls
    p = data.draw(independent_priors(space.k))
    note(f"p={p}")
    model = JointCapabilityModel(space, space.independent_log_prior(p))
    session = Session(space, np.zeros((1, space.k), dtype=bool),
                      JointCapabilityModel(space, space.independent_log_prior(p)))
    for ll in lls:
        model.update(ll)
        session.add_evidence(ll)
    expected = brute_force_posterior(space.k, p, lls)
    np.testing.assert_allclose(model.probabilities, expected, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(session.probabilities, expected, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(model.marginals, brute_force_marginals(space.k, expected),
                               rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(session.marginals, brute_force_marginals(space.k, expected),
                               rtol=1e-9, atol=1e-15)


def test_brute_force_example_by_hand():
    """One case worked on paper: k = 2, p0 = 0.8, L = log([0.5, 0.1, 0.2, 0.4])."""
    space = CapabilitySpace(("fast", "open"))
    model = _model(space, 0.8)
    model.update(np.log([0.5, 0.1, 0.2, 0.4]))
    # prior 0.04 0.16 0.16 0.64 -> products 0.02 0.016 0.032 0.256, sum 0.324
    expected = [0.02 / 0.324, 0.016 / 0.324, 0.032 / 0.324, 0.256 / 0.324]
    np.testing.assert_allclose(model.probabilities, expected, rtol=1e-12)
    np.testing.assert_allclose(model.marginals, [0.272 / 0.324, 0.288 / 0.324], rtol=1e-12)


# ---------------------------------------------------------------------------------------
# Extreme and invalid evidence
# ---------------------------------------------------------------------------------------


@given(spaces_with_evidence(extreme=True), st.data())
def test_extreme_finite_values_and_neg_inf_give_no_nan(space_lls, data):
    space, lls = space_lls
    model = _model(space)
    session = _session(space)
    for ll in lls:
        model.update(ll)
        session.add_evidence(ll)
        for arr in (model.log_probabilities, model.probabilities, model.marginals,
                    session.probabilities, session.marginals):
            assert not np.isnan(arr).any()
        assert not (model.log_probabilities == np.inf).any()
        assert np.isfinite(model.log_probabilities).any()
    assert session.n_updates == len(lls)


def test_extreme_example_is_normalised():
    space = CapabilitySpace(("fast", "open"))
    model = _model(space)
    model.update(np.array([1e300, -1e300, -np.inf, 0.0]))
    np.testing.assert_array_equal(model.probabilities, [1.0, 0.0, 0.0, 0.0])
    model.update(np.array([-1e300, 1e300, 1e300, -np.inf]))
    assert not np.isnan(model.probabilities).any()
    assert not np.isnan(model.marginals).any()


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@given(spaces_with_evidence(), st.data())
def test_nan_or_pos_inf_raises_and_leaves_posterior_exactly_unchanged(space_lls, data):
    space, lls = space_lls
    *prefix, last = lls
    model = _model(space)
    s = _session(space)
    for ll in prefix:
        model.update(ll)
        s.add_evidence(ll)
    before_log, before_marg = model.log_probabilities, model.marginals
    s_log, s_marg = s.model.log_probabilities, s.marginals
    s_enabled, s_updates = list(s.enabled_actions), s.n_updates
    value = data.draw(st.sampled_from([math.nan, math.inf]))
    positions = data.draw(st.lists(st.integers(0, 63), min_size=1, max_size=3))
    bad = _bad(last, positions, value)
    with pytest.raises(EvidenceError, match="NaN or \\+inf"):
        model.update(bad)
    with pytest.raises(EvidenceError, match="NaN or \\+inf"):
        s.add_evidence(bad, source="lidar")
    np.testing.assert_array_equal(model.log_probabilities, before_log)
    np.testing.assert_array_equal(model.marginals, before_marg)
    np.testing.assert_array_equal(s.model.log_probabilities, s_log)
    np.testing.assert_array_equal(s.marginals, s_marg)
    assert s.enabled_actions == s_enabled and s.n_updates == s_updates


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_pos_inf_next_to_neg_inf_is_refused():
    space = CapabilitySpace(("a",))
    model = _model(space)
    before = model.log_probabilities
    with pytest.raises(EvidenceError):
        model.update(np.array([np.inf, -np.inf]))
    np.testing.assert_array_equal(model.log_probabilities, before)


def test_pos_inf_next_to_neg_inf_is_refused_under_warnings_as_errors():
    import warnings

    space = CapabilitySpace(("a",))
    model = _model(space)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(EvidenceError):
            model.update(np.array([np.inf, -np.inf]))


@given(spaces_with_evidence(), st.data())
def test_evidence_ruling_out_every_combination_raises_and_changes_nothing(space_lls, data):
    space, lls = space_lls
    model = _model(space)
    s = _session(space)
    for ll in lls:
        model.update(ll)
        s.add_evidence(ll)
    support = np.isfinite(model.log_probabilities)
    elsewhere = data.draw(log_likelihoods(space.n_combinations, neg_inf=False))
    killer = np.where(support, -np.inf, elsewhere)
    before, s_before, n = model.log_probabilities, s.model.log_probabilities, s.n_updates
    with pytest.raises(EvidenceError, match="rules out every combination"):
        model.update(killer)
    with pytest.raises(EvidenceError, match="rules out every combination"):
        s.add_evidence(killer, source="camera")
    np.testing.assert_array_equal(model.log_probabilities, before)
    np.testing.assert_array_equal(s.model.log_probabilities, s_before)
    assert s.n_updates == n


# ---------------------------------------------------------------------------------------
# Session as a state machine
# ---------------------------------------------------------------------------------------


class SessionMachine(RuleBasedStateMachine):
    """Interleaves observe(exploratory True/False) and add_evidence, against a reference
    posterior kept in plain Python."""

    @initialize(data=st.data())
    def setup(self, data):
        k = data.draw(st.integers(1, 4), label="k")
        self.space = CapabilitySpace([f"c{j}" for j in range(k)])
        n = self.space.n_combinations
        self.n_actions = data.draw(st.integers(1, 6), label="n_actions")
        self.req = np.array(data.draw(st.lists(
            st.lists(st.booleans(), min_size=k, max_size=k),
            min_size=self.n_actions, max_size=self.n_actions), label="requirements"),
            dtype=bool).reshape(self.n_actions, k)
        self.threshold = data.draw(st.sampled_from([0.0, 0.2, 0.5, 0.8, 1.0]), label="d")
        self.l = data.draw(st.integers(1, 5), label="l")
        p0 = data.draw(st.sampled_from([0.8, 0.5, 0.3]), label="p0")
        table = data.draw(st.lists(st.lists(st.floats(-4, 0), min_size=self.n_actions,
                                            max_size=self.n_actions),
                                   min_size=n, max_size=n), label="table")
        self.source = TableSource(table)
        self.session = Session(self.space, self.req, _model(self.space, p0), [self.source],
                               threshold=self.threshold, batch_length=self.l)
        self.ref = _ref_normalise(_ref_log_prior(k, p0))
        self.pending: list[int] = []
        self.non_exploratory = 0
        self.updates = 0

    def _ref_update(self, ll) -> None:
        self.ref = _ref_normalise([a + float(b) for a, b in zip(self.ref, ll)])
        self.updates += 1

    @rule(data=st.data(), state=st.integers(0, 9), exploratory=st.booleans())
    def observe(self, data, state, exploratory):
        action = data.draw(st.integers(0, self.n_actions - 1), label="action")
        n_batches = len(self.source.batches)
        updated = self.session.observe(state, action, exploratory=exploratory)
        if exploratory:
            assert updated is False
            assert len(self.source.batches) == n_batches
            return
        self.non_exploratory += 1
        self.pending.append(action)
        if len(self.pending) == self.l:
            assert updated is True
            assert len(self.source.batches) == n_batches + 1
            batch = self.source.batches[-1]
            assert batch.actions.tolist() == self.pending
            assert batch.step == self.non_exploratory - self.l
            self._ref_update([sum(self.source.table[i][a] for a in self.pending)
                              for i in range(self.space.n_combinations)])
            self.pending = []
        else:
            assert updated is False
            assert len(self.source.batches) == n_batches

    @rule(data=st.data())
    def add_evidence(self, data):
        ll = data.draw(log_likelihoods(self.space.n_combinations), label="L")
        possible = any(r != -math.inf and v != -math.inf for r, v in zip(self.ref, ll))
        before = self.session.model.log_probabilities
        if possible:
            self.session.add_evidence(ll)
            self._ref_update(ll)
        else:
            with pytest.raises(EvidenceError):
                self.session.add_evidence(ll)
            np.testing.assert_array_equal(self.session.model.log_probabilities, before)

    @rule(value=st.sampled_from([math.nan, math.inf]), pos=st.integers(0, 15))
    def add_bad_evidence(self, value, pos):
        ll = np.zeros(self.space.n_combinations)
        ll[pos % len(ll)] = value
        before = self.session.model.log_probabilities
        with pytest.raises(EvidenceError):
            self.session.add_evidence(ll, source="bad")
        np.testing.assert_array_equal(self.session.model.log_probabilities, before)

    @invariant()
    def counts(self):
        assert self.session.n_evidence == self.non_exploratory
        assert self.session.n_updates == self.updates

    @invariant()
    def posterior_matches_reference(self):
        np.testing.assert_allclose(self.session.probabilities, np.exp(self.ref),
                                   rtol=1e-9, atol=1e-13)

    @invariant()
    def marginals_are_probabilities_times_bits(self):
        np.testing.assert_allclose(self.session.marginals,
                                   self.session.probabilities @ self.space.bits,
                                   rtol=1e-12, atol=1e-15)

    @invariant()
    def mask_follows_marginals(self):
        m = self.session.marginals.tolist()
        expected = [a for a in range(self.n_actions)
                    if all(m[j] >= self.threshold for j in range(self.space.k) if self.req[a, j])]
        assert list(self.session.enabled_actions) == expected
        assert np.flatnonzero(self.session.enabled_mask).tolist() == expected
        assert self.session.estimate == sum(1 << j for j in range(self.space.k)
                                            if m[j] >= self.threshold)


# Fewer steps per run than hypothesis' default 50: each step also checks four invariants.
SessionMachine.TestCase.settings = settings(settings.default, stateful_step_count=25)
TestSessionMachine = pytest.mark.filterwarnings(
    "ignore:invalid value encountered:RuntimeWarning")(SessionMachine.TestCase)
