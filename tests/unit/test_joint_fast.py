"""The preallocated numpy path of the joint model (k > 6) against independent references.

References: ``_reference`` is the straightforward log-space algorithm (the implementation
before the fast path: fancy-indexed change step, ``exp(log) @ bits`` marginals), and
``_brute_force`` is Bayes with Python floats (``math.fsum``), no numpy normalisation.

Tolerance (stated, and what the fast path meets): probabilities and marginals within
``1e-12`` absolute; finite log probabilities within ``1e-9`` absolute where the probability
exceeds ``1e-200``; exactly the same ``-inf`` entries (ruled-out combinations).
"""

from __future__ import annotations

import math
import warnings

import hypothesis.strategies as st
import numpy as np
import pytest
from hypothesis import given, settings

from capframe.capabilities import CapabilitySpace
from capframe.errors import EvidenceError
from capframe_plugins.models.joint import JointCapabilityModel

PROB_ATOL, LOG_ATOL = 1e-12, 1e-9


def _space(k: int) -> CapabilitySpace:
    return CapabilitySpace(tuple(f"c{j}" for j in range(k)))


def _lse(x: np.ndarray) -> float:
    m = x.max()
    return float(m + np.log(np.exp(x - m).sum())) if np.isfinite(m) else float(m)


class _Reference:
    """Log-space Bayes with forgetting and the change step, written plainly."""

    def __init__(self, space, log_prior, forgetting=0.0, change_rate=0.0):
        self.k, self.n = space.k, space.n_combinations
        self.bits = space.bits
        self.prior = log_prior - _lse(log_prior)
        self.log = self.prior.copy()
        self.f, self.h = forgetting, change_rate
        self.pi = np.exp(self.prior) @ self.bits

    def update(self, ll):
        ll = np.asarray(ll, dtype=float)
        finite = np.isfinite(ll)
        ll = ll - ll[finite].max()
        base = self.log
        if self.h > 0:
            idx = np.arange(self.n)
            p = np.exp(base - base.max())
            for j in range(self.k):
                on = (idx >> j & 1).astype(bool)
                rest = p + p[idx ^ (1 << j)]
                p = (1 - self.h) * p + self.h * np.where(on, self.pi[j], 1 - self.pi[j]) * rest
            p[np.isneginf(self.prior)] = 0.0
            with np.errstate(divide="ignore"):
                base = np.log(p)
        if self.f > 0:
            base = (1 - self.f) * base + self.f * self.prior
        new = base + ll
        self.log = new - _lse(new)

    @property
    def marginals(self):
        return np.exp(self.log) @ self.bits


def _brute_force(k: int, log_prior, lls) -> list[float]:
    """Exact Bayes (no forgetting, no change) with Python floats, shifted per entry."""
    totals = [float(log_prior[i]) + math.fsum(float(L[i]) for L in lls) if all(
        L[i] != -math.inf for L in lls) and log_prior[i] != -math.inf else -math.inf
        for i in range(2**k)]
    m = max(totals)
    w = [math.exp(t - m) for t in totals]
    z = math.fsum(w)
    return [x / z for x in w]


def _agree(model, ref_log, ref_marg, where=""):
    got_log = model.log_probabilities
    assert np.array_equal(np.isneginf(got_log), np.isneginf(ref_log)), f"-inf pattern {where}"
    probs = np.exp(ref_log)
    assert np.abs(model.probabilities - probs).max() <= PROB_ATOL, f"probabilities {where}"
    assert np.abs(model.marginals - ref_marg).max() <= PROB_ATOL, f"marginals {where}"
    keep = probs > 1e-200
    assert np.abs(got_log[keep] - ref_log[keep]).max(initial=0.0) <= LOG_ATOL, f"log {where}"


def _evidence(rng, n, scale, p_ruled, offset, keep=None):
    ll = rng.normal(size=n) * scale + offset
    ll[rng.random(n) < p_ruled] = -np.inf
    # never all ruled out; with ``keep``, one combination allowed by every step (else a
    # sequence of updates can rule out all the belief allows, which the model refuses)
    ll[rng.integers(n) if keep is None else keep] = offset
    return ll


@settings(max_examples=40, deadline=None)
@given(k=st.integers(7, 12), seed=st.integers(0, 2**32 - 1),
       forgetting=st.sampled_from([0.0, 0.05, 0.3]),
       change_rate=st.sampled_from([0.0, 1e-4, 0.01, 0.2]),
       scale=st.sampled_from([0.1, 3.0, 40.0, 1e3]),
       p_ruled=st.sampled_from([0.0, 0.1, 0.5]),
       offset=st.sampled_from([0.0, 700.0, -1e3, 1e17, -1e17, 1e300]),
       prior_ruled=st.booleans(), steps=st.integers(1, 12))
def test_fast_path_equals_the_reference(k, seed, forgetting, change_rate, scale, p_ruled,
                                        offset, prior_ruled, steps):
    rng = np.random.default_rng(seed)
    space = _space(k)
    prior = space.independent_log_prior(rng.uniform(0.1, 0.9, size=k))
    keep = int(rng.integers(space.n_combinations))
    if prior_ruled:
        prior[rng.random(space.n_combinations) < 0.2] = -np.inf
        prior[keep] = 0.0
    model = JointCapabilityModel(space, prior, forgetting=forgetting, change_rate=change_rate)
    ref = _Reference(space, prior, forgetting, change_rate)
    assert model._dense is not None  # the fast path is what this test checks
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the fast path warns about nothing
        for t in range(steps):
            ll = _evidence(rng, space.n_combinations, scale, p_ruled, offset if t % 2 else 0,
                           keep)
            model.update(ll)
            ref.update(ll)
            _agree(model, ref.log, ref.marginals, f"after update {t}")


@settings(max_examples=25, deadline=None)
@given(k=st.integers(7, 10), seed=st.integers(0, 2**32 - 1),
       scale=st.sampled_from([0.5, 5.0, 100.0]), steps=st.integers(1, 6))
def test_fast_path_equals_brute_force_bayes(k, seed, scale, steps):
    rng = np.random.default_rng(seed)
    space = _space(k)
    prior = space.independent_log_prior(rng.uniform(0.1, 0.9, size=k))
    model = JointCapabilityModel(space, prior)
    lls = [_evidence(rng, space.n_combinations, scale, 0.1, 0.0) for _ in range(steps)]
    for ll in lls:
        model.update(ll)
    post = np.array(_brute_force(k, prior, lls))
    assert np.abs(model.probabilities - post).max() <= PROB_ATOL
    assert np.abs(model.marginals - post @ space.bits).max() <= PROB_ATOL


@pytest.mark.parametrize("k", [13, 14])
@pytest.mark.parametrize("forgetting,change_rate", [(0.0, 0.0), (0.0, 0.01), (0.1, 0.2)])
def test_large_k_paths_equal_the_reference(k, forgetting, change_rate):
    """k > 12: the change step in 4-bit rotations, marginals from the split bit sums."""
    rng = np.random.default_rng(k)
    space = _space(k)
    prior = space.independent_log_prior(rng.uniform(0.1, 0.9, size=k))
    prior[rng.random(space.n_combinations) < 0.05] = -np.inf
    model = JointCapabilityModel(space, prior, forgetting=forgetting, change_rate=change_rate)
    ref = _Reference(space, prior, forgetting, change_rate)
    for t in range(6):
        ll = _evidence(rng, space.n_combinations, 5.0, 0.1, 1e17 if t == 3 else 0.0)
        model.update(ll)
        ref.update(ll)
        _agree(model, ref.log, ref.marginals, f"after update {t}")


def test_the_comparison_can_fail():
    """A model with another change rate is caught: the check above is not vacuous."""
    rng = np.random.default_rng(0)
    space = _space(8)
    prior = space.independent_log_prior(0.7)
    model = JointCapabilityModel(space, prior, change_rate=0.02)
    ref = _Reference(space, prior, 0.0, 0.01)
    for _ in range(3):
        ll = rng.normal(size=256) * 3
        model.update(ll)
        ref.update(ll)
    with pytest.raises(AssertionError):
        _agree(model, ref.log, ref.marginals)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_bad_evidence_is_refused_and_changes_nothing(bad):
    space = _space(9)
    model = JointCapabilityModel(space, space.independent_log_prior(0.3), change_rate=0.01)
    model.update(np.random.default_rng(1).normal(size=512))
    before = (model.log_probabilities, model.probabilities, model.marginals)
    ll = np.zeros(512)
    ll[[3, 7]] = [-np.inf, bad]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(EvidenceError, match="NaN or \\+inf"):
            model.update(ll)
        with pytest.raises(EvidenceError, match="rules out every combination"):
            model.update(np.full(512, -np.inf))
    for a, b in zip(before, (model.log_probabilities, model.probabilities, model.marginals)):
        assert np.array_equal(a, b)


def test_reset_and_a_long_run_stay_normalised():
    """Thousands of updates (the stored log-sum renormalised on the way), then reset."""
    space = _space(10)
    prior = space.independent_log_prior(0.6)
    model = JointCapabilityModel(space, prior, change_rate=1e-4)
    rng = np.random.default_rng(2)
    for _ in range(3000):
        model.update(rng.normal(size=1024) * 20 - 30)
    assert math.isclose(model.probabilities.sum(), 1.0, abs_tol=1e-12)
    assert math.isclose(_lse(model.log_probabilities), 0.0, abs_tol=1e-9)
    model.reset()
    np.testing.assert_allclose(model.log_probabilities, prior - _lse(prior), atol=1e-12)
    with pytest.raises(EvidenceError, match="shape"):
        model.update(np.zeros(7))
