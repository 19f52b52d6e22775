"""The joint model's numpy paths for ``k > 6`` (:mod:`capframe_plugins.models.joint_dense`:
the log representation, the linear one for ``change_rate > 0`` without forgetting, the
4-bit change step and the sliced bit sums of ``k >= 15``) against exact Bayes with
forgetting and the change step written plainly here. Every test runs twice: on the numpy
path, and with numba's one-call kernels (:mod:`capframe_plugins.models.joint_compiled`, up
to ``COMPILED_K``) where numba is installed.

The reference works on probabilities over the combinations, one capability at a time,
shifting by the maximum in log space the way the model's documentation states the update:
``log p <- log(change(p)) ``, then ``(1 - f) log p + f log prior + L``, normalised.
Tolerances: probabilities and marginals ``1e-12`` absolute; log probabilities ``1e-9``
where the probability exceeds ``1e-200``; the same ``-inf`` entries.
"""

from __future__ import annotations

import math
import warnings

import hypothesis.strategies as st
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from capframe.capabilities import CapabilitySpace
from capframe.errors import EvidenceError
from capframe_plugins.models.joint import JointCapabilityModel

PROB_ATOL, LOG_ATOL = 1e-12, 1e-9


@pytest.fixture(autouse=True, params=["numpy", "compiled"])
def path(request, monkeypatch):
    """Which implementation the dense models built in the test use."""
    from capframe_plugins.models import joint_dense

    if request.param == "compiled" and joint_dense._kernels() is None:
        pytest.skip("numba is not installed")
    if request.param == "numpy":
        monkeypatch.setattr(joint_dense, "COMPILED_K", 0)
    return request.param


def _space(k: int) -> CapabilitySpace:
    return CapabilitySpace(tuple(f"c{j}" for j in range(k)))


def _normalised_log(x: np.ndarray) -> np.ndarray:
    m = x[np.isfinite(x)].max()
    return x - (m + math.log(math.fsum(np.exp(x[np.isfinite(x)] - m).tolist())))


class PlainBayes:
    """Exact Bayes, forgetting and the change step, one capability at a time."""

    def __init__(self, k: int, log_prior, forgetting: float = 0.0, change_rate: float = 0.0):
        self.k, self.n = k, 1 << k
        self.prior = _normalised_log(np.asarray(log_prior, dtype=float))
        self.log = self.prior.copy()
        self.f, self.h = forgetting, change_rate
        idx = np.arange(self.n)
        self.on = [(idx >> j & 1) == 1 for j in range(k)]
        self.flip = [idx ^ (1 << j) for j in range(k)]
        p = np.exp(self.prior)
        self.pi = [math.fsum(p[on].tolist()) for on in self.on]

    def change(self, log: np.ndarray) -> np.ndarray:
        """With probability h each capability is drawn afresh from its prior marginal."""
        p = np.exp(log - log.max())
        for j in range(self.k):
            stay = (1.0 - self.h) * p
            redraw = self.h * np.where(self.on[j], self.pi[j], 1.0 - self.pi[j])
            p = stay + redraw * (p + p[self.flip[j]])
        p[np.isneginf(self.prior)] = 0.0  # ruled out by the prior: stays ruled out
        with np.errstate(divide="ignore"):
            return np.log(p)

    def update(self, ll) -> None:
        ll = np.asarray(ll, dtype=float)
        base = self.change(self.log) if self.h > 0 else self.log
        if self.f > 0:
            base = np.where(np.isneginf(base), -np.inf,
                            (1 - self.f) * np.where(np.isneginf(base), 0.0, base)
                            + self.f * np.where(np.isneginf(self.prior), 0.0, self.prior))
        new = base + (ll - ll[np.isfinite(ll)].max())
        self.log = _normalised_log(new)

    def marginals(self) -> np.ndarray:
        p = np.exp(self.log)
        return np.array([math.fsum(p[on].tolist()) for on in self.on])


def _agree(model, ref: PlainBayes, where: str = "") -> None:
    got = model.log_probabilities
    want = ref.log
    assert np.array_equal(np.isneginf(got), np.isneginf(want)), f"-inf entries {where}"
    probs = np.exp(want)
    assert np.abs(model.probabilities - probs).max() <= PROB_ATOL, f"probabilities {where}"
    assert np.abs(model.marginals - ref.marginals()).max() <= PROB_ATOL, f"marginals {where}"
    keep = probs > 1e-200
    assert np.abs(got[keep] - want[keep]).max(initial=0.0) <= LOG_ATOL, f"log {where}"


def _run(k, forgetting, change_rate, seed, steps, scale=3.0, ruled=0.0, offsets=(0.0,)):
    rng = np.random.default_rng(seed)
    space = _space(k)
    prior = space.independent_log_prior(rng.uniform(0.15, 0.85, size=k))
    keep = int(rng.integers(space.n_combinations))
    if ruled:
        prior[rng.random(space.n_combinations) < ruled] = -np.inf
        prior[keep] = 0.0
    model = JointCapabilityModel(space, prior, forgetting=forgetting, change_rate=change_rate)
    ref = PlainBayes(k, prior, forgetting, change_rate)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for t in range(steps):
            ll = rng.normal(size=space.n_combinations) * scale + offsets[t % len(offsets)]
            if ruled:
                ll[rng.random(space.n_combinations) < ruled] = -np.inf
                ll[keep] = offsets[t % len(offsets)]
            model.update(ll)
            ref.update(ll)
            _agree(model, ref, f"k={k} after update {t}")
    return model


def test_the_plain_reference_is_bayes_with_python_floats():
    """The reference itself, for k = 3 and no change, is brute-force Bayes."""
    rng = np.random.default_rng(3)
    prior = _space(3).independent_log_prior([0.2, 0.6, 0.9])
    lls = [rng.normal(size=8) * 2 for _ in range(3)]
    ref = PlainBayes(3, prior)
    for ll in lls:
        ref.update(ll)
    w = [math.exp(prior[i] + math.fsum(float(ll[i]) for ll in lls)) for i in range(8)]
    np.testing.assert_allclose(np.exp(ref.log), [x / math.fsum(w) for x in w], rtol=1e-12)


@pytest.mark.parametrize("k", [7, 8, 9, 10, 11, 12, 13])
@pytest.mark.parametrize("forgetting,change_rate", [(0.0, 0.0), (0.0, 1e-4), (0.0, 0.05),
                                                    (0.2, 0.0), (0.1, 1e-4)])
def test_random_evidence_sequences_equal_plain_bayes(k, forgetting, change_rate):
    model = _run(k, forgetting, change_rate, seed=k, steps=8)
    # the representation the configuration takes: linear only with a change and no fading
    assert model._dense.linear == (change_rate > 0 and forgetting == 0)


@pytest.mark.parametrize("k", [15, 16])
@pytest.mark.parametrize("change_rate", [0.0, 1e-4])
def test_the_sliced_bit_sums_and_change_step_of_large_k(k, change_rate):
    _run(k, 0.0, change_rate, seed=k, steps=3)


@pytest.mark.parametrize("change_rate", [0.0, 1e-4, 0.3])
def test_ruled_out_combinations_and_huge_offsets(change_rate):
    """-inf in the prior and the evidence, offsets far beyond exp's range: the careful
    paths, in each representation."""
    for k in (7, 9, 12):
        _run(k, 0.0, change_rate, seed=100 + k, steps=8, ruled=0.2,
             offsets=(0.0, 1e17, -1e3, 700.0, 1e300))


def test_a_tiny_change_rate_takes_the_log_representation():
    """Where the change step mixes less than 1e-150 into a combination, the linear state
    could drop what the log one keeps: the log representation is used, still exact."""
    model = _run(8, 0.0, 1e-30, seed=5, steps=6, scale=200.0)
    assert not model._dense.linear


@pytest.mark.parametrize("big", [601.0, 5e3, 1e17])
def test_one_entry_beyond_the_lift_in_the_linear_path(big):
    """One entry above 600 is clipped in the linear path's copy; the sum gives it away and
    the careful path computes the exact update."""
    rng = np.random.default_rng(int(big) % 97)
    space = _space(8)
    prior = space.independent_log_prior(0.6)
    model = JointCapabilityModel(space, prior, change_rate=1e-4)
    ref = PlainBayes(8, prior, 0.0, 1e-4)
    assert model._dense.linear
    for t in range(5):
        ll = rng.normal(size=256)
        ll[rng.integers(256)] = big if t % 2 else 0.0
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            model.update(ll)
        ref.update(ll)
        _agree(model, ref, f"after update {t}")


@pytest.mark.parametrize("ruled_prior", [False, True])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_and_inf_are_refused_anywhere_and_change_nothing(ruled_prior, bad):
    space = _space(8)
    prior = space.independent_log_prior(0.4)
    if ruled_prior:
        prior[[5, 9]] = -np.inf
    model = JointCapabilityModel(space, prior, change_rate=1e-4)
    model.update(np.random.default_rng(0).normal(size=256))
    before = (model.log_probabilities, model.probabilities, model.marginals)
    for where in (5, 100):  # 5: ruled out by the prior when ruled_prior
        ll = np.zeros(256)
        ll[where] = bad
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            with pytest.raises(EvidenceError, match="NaN or \\+inf"):
                model.update(ll)
    for a, b in zip(before, (model.log_probabilities, model.probabilities, model.marginals)):
        assert np.array_equal(a, b)


def test_reset_restarts_the_linear_state_and_the_stationary_marginals():
    space = _space(9)
    prior = space.independent_log_prior(np.linspace(0.2, 0.8, 9))
    model = JointCapabilityModel(space, prior, change_rate=1e-3)
    rng = np.random.default_rng(9)
    for _ in range(20):
        model.update(rng.normal(size=512) * 4 - 10)
    new_prior = space.independent_log_prior(0.3)
    model.reset(new_prior)
    np.testing.assert_allclose(model.log_probabilities, _normalised_log(new_prior), atol=1e-12)
    np.testing.assert_allclose(model._stationary, [0.3] * 9, atol=1e-12)
    ref = PlainBayes(9, new_prior, 0.0, 1e-3)
    for t in range(6):
        ll = rng.normal(size=512) * 4
        model.update(ll)
        ref.update(ll)
        _agree(model, ref, f"after reset, update {t}")


def test_long_runs_rescale_and_stay_exact():
    """Evidence that shrinks the sum every step: the scale is renormalised on the way."""
    space = _space(8)
    prior = space.independent_log_prior(0.7)
    for h in (0.0, 1e-4):
        model = JointCapabilityModel(space, prior, change_rate=h)
        ref = PlainBayes(8, prior, 0.0, h)
        rng = np.random.default_rng(1)
        for _ in range(400):
            ll = rng.normal(size=256) * 0.5 - 3.0
            model.update(ll)
            ref.update(ll)
        _agree(model, ref, f"h={h}")


@settings(max_examples=30, deadline=None,  # the fixture only picks the implementation
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(k=st.integers(7, 12), seed=st.integers(0, 2**32 - 1),
       forgetting=st.sampled_from([0.0, 0.0, 0.1]),
       change_rate=st.sampled_from([0.0, 1e-4, 1e-2, 0.25]),
       scale=st.sampled_from([0.3, 3.0, 60.0]), ruled=st.sampled_from([0.0, 0.1]),
       steps=st.integers(1, 10))
def test_property_any_configuration_equals_plain_bayes(k, seed, forgetting, change_rate,
                                                       scale, ruled, steps):
    _run(k, forgetting, change_rate, seed, steps, scale=scale, ruled=ruled,
         offsets=(0.0, -40.0, 650.0))


def test_the_comparison_can_fail():
    """A model with another change rate is caught: the checks above are not vacuous."""
    space = _space(8)
    prior = space.independent_log_prior(0.7)
    model = JointCapabilityModel(space, prior, change_rate=0.02)
    ref = PlainBayes(8, prior, 0.0, 0.01)
    rng = np.random.default_rng(0)
    for _ in range(3):
        ll = rng.normal(size=256) * 3
        model.update(ll)
        ref.update(ll)
    with pytest.raises(AssertionError):
        _agree(model, ref)


@pytest.mark.parametrize("k,change_rate", [(8, 0.0), (8, 1e-4), (12, 1e-4), (15, 0.0)])
def test_a_pickled_or_copied_model_goes_on_like_the_original(k, change_rate):
    """Every buffer the state refers to survives pickling and ``deepcopy`` (no views that
    would come back as separate arrays)."""
    import copy
    import pickle

    space = _space(k)
    rng = np.random.default_rng(k)
    model = JointCapabilityModel(space, space.independent_log_prior(0.6),
                                 change_rate=change_rate)
    model.update(rng.normal(size=space.n_combinations))
    twins = [pickle.loads(pickle.dumps(model)), copy.deepcopy(model)]
    for _ in range(3):
        ll = rng.normal(size=space.n_combinations) * 3
        for m in (model, *twins):
            m.update(ll)
    for twin in twins:
        assert np.array_equal(twin.marginals, model.marginals)
        assert np.array_equal(twin.log_probabilities, model.log_probabilities)


@pytest.mark.parametrize("k", [7, 8, 9])
def test_each_path_is_the_one_asked_for(k, path):
    """The fixture's choice is real: the compiled kernels run up to ``COMPILED_K`` exactly
    when asked for (so the tests above cover both implementations)."""
    model = JointCapabilityModel(_space(k), change_rate=1e-4)
    assert (model._dense.kernels is not None) == (path == "compiled")
