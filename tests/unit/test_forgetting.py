"""``JointCapabilityModel(..., forgetting=f)``: the discounted ("power prior") update

    log p <- (1 - f) log p + f log prior + L,   normalised,

on both implementations (the pure-Python path for ``2**k <= 64`` with finite inputs and the
numpy path otherwise). The references here are plain Python (``math``), written from the
formula above; they never call the library's normalisation.
"""

from __future__ import annotations

import math

import hypothesis.strategies as st
import numpy as np
import pytest
from hypothesis import given

import capframe
from capframe.capabilities import CapabilitySpace
from capframe.errors import EvidenceError
from capframe_plugins.models.joint import JointCapabilityModel, JointParams

from strategies import capability_spaces, evidence_sequences, joint_log_priors

NEG_INF = -math.inf
SPACE = CapabilitySpace(("fast", "open"))
SPACE3 = CapabilitySpace(("a", "b", "c"))
SPACE7 = CapabilitySpace(tuple("abcdefg"))  # 128 combinations: always the numpy path

forgetting_rates = st.floats(0.0, 0.99, allow_nan=False).filter(lambda f: f < 1.0)


# ---------------------------------------------------------------------------------------
# Plain-Python references
# ---------------------------------------------------------------------------------------


def ref_normalise(values: list[float]) -> list[float]:
    finite = [v for v in values if v != NEG_INF]
    m = max(finite)
    z = m + math.log(math.fsum(math.exp(v - m) for v in finite))
    return [v - z if v != NEG_INF else NEG_INF for v in values]


def ref_step(belief: list[float], prior: list[float], ll: list[float], f: float) -> list[float]:
    """One discounted update; a -inf in the belief or in L stays -inf."""
    new = []
    for b, p, v in zip(belief, prior, ll):
        if b == NEG_INF or v == NEG_INF:
            new.append(NEG_INF)
        else:
            new.append((1.0 - f) * b + f * p + v)
    return ref_normalise(new)


def ref_run(prior: list[float], lls, f: float) -> list[list[float]]:
    """The belief after each update, starting from the normalised prior."""
    prior = ref_normalise([float(x) for x in prior])
    belief = prior
    out = []
    for ll in lls:
        belief = ref_step(belief, prior, [float(x) for x in ll], f)
        out.append(belief)
    return out


def assert_log_close(actual, expected, atol=1e-9):
    actual = list(np.asarray(actual, dtype=float).tolist())
    assert len(actual) == len(expected)
    for i, (a, e) in enumerate(zip(actual, expected)):
        if e == NEG_INF:
            assert a == NEG_INF, f"entry {i}: expected -inf, got {a}"
        else:
            assert a != NEG_INF and math.isclose(a, e, rel_tol=1e-12, abs_tol=atol), \
                f"entry {i}: expected {e}, got {a}"


@pytest.fixture
def path_spy(monkeypatch):
    """Records, per update, whether the pure-Python fast path handled it."""
    calls: list[bool] = []
    original = JointCapabilityModel._update_small

    def spy(self, ll):
        used = original(self, ll)
        calls.append(used)
        return used

    monkeypatch.setattr(JointCapabilityModel, "_update_small", spy)
    return calls


# ---------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("f", [-0.1, -1e-12, 1.0, 1.5, math.nan, math.inf])
def test_invalid_forgetting_is_refused(f):
    with pytest.raises(ValueError, match="forgetting"):
        JointParams(forgetting=f)
    with pytest.raises(EvidenceError, match="forgetting"):
        JointCapabilityModel(SPACE, forgetting=f)


@pytest.mark.parametrize("f", [0.0, 1e-9, 0.5, 0.999])
def test_valid_forgetting_is_accepted(f):
    assert JointParams(forgetting=f).forgetting == f
    assert JointCapabilityModel(SPACE, forgetting=f).forgetting == f


def test_default_is_exact_bayes_and_the_factory_passes_forgetting_on():
    assert JointParams().forgetting == 0.0
    assert JointCapabilityModel(SPACE).forgetting == 0.0
    assert JointCapabilityModel(SPACE).change_rate == 0.0  # the class: exact Bayes
    assert JointParams().change_rate > 0  # the recommended estimator's config default
    spec = capframe.get_registry().get("capability-model", "joint")
    model = spec.factory(JointParams(forgetting=0.25, change_rate=0.0), SPACE)
    assert isinstance(model, JointCapabilityModel) and model.forgetting == 0.25
    # and it acts: one update from the uniform prior, then no evidence, by hand
    model.update(np.array([0.0, 1.0, 2.0, 3.0]))
    model.update(np.zeros(4))
    lp = [math.log(0.25)] * 4
    expected = ref_run(lp, [[0.0, 1.0, 2.0, 3.0], [0.0] * 4], 0.25)[-1]
    assert_log_close(model.log_probabilities, expected)


# ---------------------------------------------------------------------------------------
# forgetting = 0 is exact Bayes
# ---------------------------------------------------------------------------------------

LLS = [[0.0, 1.5, -2.0, 0.7], [3.0, -1.0, 0.5, 0.25], [-0.5, 2.0, 1.0, -3.0],
       [0.0, 0.0, 4.0, 1.0]]
PRIOR = [math.log(0.2 * 0.2), math.log(0.8 * 0.2), math.log(0.2 * 0.8), math.log(0.8 * 0.8)]


@pytest.mark.parametrize("as_list", [False, True], ids=["fast-path", "numpy-path"])
def test_zero_forgetting_is_bayes_with_products_of_probabilities(as_list, path_spy):
    model = JointCapabilityModel(SPACE, np.array(PRIOR), forgetting=0.0)
    for ll in LLS:
        model.update(list(ll) if as_list else np.array(ll))
    # Bayes with raw probabilities: P(i) prod_u exp(L_u[i]) / Z
    w = [math.exp(PRIOR[i]) * math.prod(math.exp(ll[i]) for ll in LLS) for i in range(4)]
    z = math.fsum(w)
    np.testing.assert_allclose(model.probabilities, [x / z for x in w], rtol=1e-12)
    assert path_spy == ([] if as_list else [True] * len(LLS))


# ---------------------------------------------------------------------------------------
# f > 0: the formula, by hand
# ---------------------------------------------------------------------------------------


def test_one_update_with_forgetting_by_hand():
    """From the prior, the first update is plain Bayes ((1-f) lp + f lp = lp); the second
    discounts the first one's evidence by (1 - f)."""
    f = 0.3
    model = JointCapabilityModel(SPACE, np.array(PRIOR), forgetting=f)
    model.update(np.array(LLS[0]))
    w = [math.exp(PRIOR[i] + LLS[0][i]) for i in range(4)]
    post1 = [math.log(x / math.fsum(w)) for x in w]
    assert_log_close(model.log_probabilities, post1, atol=1e-12)
    model.update(np.array(LLS[1]))
    # log p2 = 0.7 log p1 + 0.3 log prior + L2, normalised
    raw = [0.7 * post1[i] + 0.3 * PRIOR[i] + LLS[1][i] for i in range(4)]
    w2 = [math.exp(r) for r in raw]
    assert_log_close(model.log_probabilities, [math.log(x / math.fsum(w2)) for x in w2],
                     atol=1e-12)
    # the same posterior is *not* what exact Bayes gives: the option has an effect
    bayes = JointCapabilityModel(SPACE, np.array(PRIOR))
    bayes.update(np.array(LLS[0]))
    bayes.update(np.array(LLS[1]))
    assert np.abs(bayes.log_probabilities - model.log_probabilities).max() > 0.05


@pytest.mark.parametrize("f", [0.05, 0.3, 0.9])
@pytest.mark.parametrize("as_list", [False, True], ids=["fast-path", "numpy-path"])
def test_several_updates_with_forgetting_equal_the_formula(f, as_list, path_spy):
    model = JointCapabilityModel(SPACE, np.array(PRIOR), forgetting=f)
    expected = ref_run(PRIOR, LLS, f)
    for ll, exp in zip(LLS, expected):
        model.update(list(ll) if as_list else np.array(ll))
        assert_log_close(model.log_probabilities, exp, atol=1e-12)
        assert math.isclose(math.fsum(model.probabilities.tolist()), 1.0, abs_tol=1e-12)
        marg = [math.fsum(math.exp(exp[i]) for i in range(4) if i >> j & 1) for j in range(2)]
        np.testing.assert_allclose(model.marginals, marg, rtol=1e-12)
    assert path_spy == ([] if as_list else [True] * len(LLS))


def test_numpy_path_for_a_large_space_equals_the_formula(path_spy):
    rng = np.random.default_rng(7)
    n = SPACE7.n_combinations
    prior = SPACE7.independent_log_prior(0.7)
    lls = [rng.normal(scale=3.0, size=n) for _ in range(6)]
    model = JointCapabilityModel(SPACE7, prior, forgetting=0.2)
    for ll, exp in zip(lls, ref_run(prior.tolist(), [x.tolist() for x in lls], 0.2)):
        model.update(ll)
        assert_log_close(model.log_probabilities, exp)
    assert path_spy == []  # 2**7 > 64: never the pure-Python path


def test_forgetting_uses_the_prior_given_to_reset():
    f = 0.4
    model = JointCapabilityModel(SPACE, np.array(PRIOR), forgetting=f)
    model.update(np.array(LLS[0]))
    new_prior = [math.log(0.1), math.log(0.2), math.log(0.3), math.log(0.4)]
    model.reset(np.array(new_prior))
    assert_log_close(model.log_probabilities, new_prior, atol=1e-12)
    for ll, exp in zip(LLS, ref_run(new_prior, LLS, f)):
        model.update(np.array(ll))
        assert_log_close(model.log_probabilities, exp, atol=1e-12)


# ---------------------------------------------------------------------------------------
# The two implementations agree
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("f", [0.0, 0.2, 0.75])
def test_fast_and_numpy_paths_agree_entry_by_entry(f, path_spy):
    rng = np.random.default_rng(11)
    n = SPACE3.n_combinations
    prior = SPACE3.independent_log_prior((0.8, 0.3, 0.6))
    fast = JointCapabilityModel(SPACE3, prior, forgetting=f)
    slow = JointCapabilityModel(SPACE3, prior, forgetting=f)
    for _ in range(8):
        ll = rng.normal(scale=4.0, size=n)
        fast.update(ll)            # an ndarray of finite values: the pure-Python path
        slow.update(ll.tolist())   # a list: the numpy path
        np.testing.assert_allclose(fast.log_probabilities, slow.log_probabilities,
                                   rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(fast.marginals, slow.marginals, rtol=1e-12, atol=1e-15)
    assert path_spy == [True] * 8


@pytest.mark.parametrize("f", [0.0, 0.2, 0.75])
def test_an_irrelevant_ruled_out_entry_only_renormalises(f, path_spy):
    """Ruling out combination ``j`` in the first update sends every later update down the
    numpy path; over the other combinations the belief is the finite run's belief
    renormalised (a common shift of the log belief is removed by every normalisation)."""
    rng = np.random.default_rng(5)
    n = SPACE3.n_combinations
    prior = SPACE3.independent_log_prior(0.6)
    lls = [rng.normal(scale=3.0, size=n) for _ in range(6)]
    j = 5
    finite = JointCapabilityModel(SPACE3, prior, forgetting=f)
    ruled = JointCapabilityModel(SPACE3, prior, forgetting=f)
    for u, ll in enumerate(lls):
        finite.update(ll)
        ll2 = ll.copy()
        if u == 0:
            ll2[j] = -np.inf
        ruled.update(ll2)
        a = finite.log_probabilities.tolist()
        keep = [a[i] for i in range(n) if i != j]
        m = max(keep)
        z = m + math.log(math.fsum(math.exp(v - m) for v in keep))
        expected = [NEG_INF if i == j else a[i] - z for i in range(n)]
        assert_log_close(ruled.log_probabilities, expected, atol=1e-11)
    # the finite model took the fast path every time; the other one never did (its first
    # update has a -inf, and later ones find a ruled-out entry in the belief)
    assert path_spy == [True, False] * len(lls)


@given(capability_spaces(max_k=7), st.data(), forgetting_rates)
def test_property_both_paths_equal_the_formula(space, data, f):
    n = space.n_combinations
    lls = data.draw(evidence_sequences(n, max_size=6), label="lls")
    keep = int(np.flatnonzero(np.isfinite(np.stack(lls)).all(axis=0))[0])
    prior = data.draw(joint_log_priors(n).filter(lambda p: p[keep] != -np.inf), label="prior")
    expected = ref_run(prior.tolist(), [ll.tolist() for ll in lls], f)
    as_array = JointCapabilityModel(space, prior, forgetting=f)
    as_list = JointCapabilityModel(space, prior, forgetting=f)
    for ll, exp in zip(lls, expected):
        as_array.update(ll)
        as_list.update(ll.tolist())
        assert_log_close(as_array.log_probabilities, exp, atol=1e-8)
        assert_log_close(as_list.log_probabilities, exp, atol=1e-8)
        assert math.isclose(math.fsum(as_array.probabilities.tolist()), 1.0, abs_tol=1e-12)


@given(capability_spaces(max_k=6), st.data(), forgetting_rates)
def test_property_finite_paths_agree(space, data, f):
    """Finite prior and evidence: the array input takes the fast path, the list the numpy
    one; they agree to rounding."""
    n = space.n_combinations
    lls = data.draw(evidence_sequences(n, max_size=6, neg_inf=False), label="lls")
    prior = data.draw(joint_log_priors(n).filter(lambda p: np.isfinite(p).all()), label="prior")
    fast = JointCapabilityModel(space, prior, forgetting=f)
    slow = JointCapabilityModel(space, prior, forgetting=f)
    for ll in lls:
        fast.update(ll)
        slow.update(ll.tolist())
    np.testing.assert_allclose(fast.log_probabilities, slow.log_probabilities,
                               rtol=1e-10, atol=1e-9)


# ---------------------------------------------------------------------------------------
# No evidence: back to the prior
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("f", [0.1, 0.5])
@pytest.mark.parametrize("as_list", [False, True], ids=["fast-path", "numpy-path"])
def test_no_evidence_converges_to_the_prior(f, as_list):
    model = JointCapabilityModel(SPACE, np.array(PRIOR), forgetting=f)
    model.update(np.array([0.0, 12.0, -8.0, 20.0]))  # a confident posterior
    prior = ref_normalise(PRIOR)
    far = max(abs(a - b) for a, b in zip(model.log_probabilities.tolist(), prior))
    assert far > 5.0
    prev = model.log_probabilities.tolist()
    for _ in range(400):
        model.update([0.0] * 4 if as_list else np.zeros(4))
        cur = model.log_probabilities.tolist()
        # log odds against the prior shrink by exactly (1 - f) per update (by hand:
        # d' = (1-f) d - z, and the constant z cancels in differences)
        for i in range(1, 4):
            d_prev = (prev[i] - prior[i]) - (prev[0] - prior[0])
            d_cur = (cur[i] - prior[i]) - (cur[0] - prior[0])
            assert math.isclose(d_cur, (1.0 - f) * d_prev, rel_tol=1e-9, abs_tol=1e-12)
        prev = cur
    assert_log_close(model.log_probabilities, prior, atol=1e-12)
    np.testing.assert_allclose(model.marginals, [0.8, 0.8], rtol=1e-12)


def test_no_evidence_changes_nothing_without_forgetting():
    model = JointCapabilityModel(SPACE, np.array(PRIOR))
    model.update(np.array([0.0, 12.0, -8.0, 20.0]))
    before = model.log_probabilities.tolist()
    for _ in range(50):
        model.update(np.zeros(4))
    np.testing.assert_allclose(model.log_probabilities, before, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------------------
# Ruled out stays ruled out
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("f", [0.2, 0.9])
def test_ruled_out_by_evidence_stays_ruled_out_and_the_rest_returns_to_the_prior(f):
    model = JointCapabilityModel(SPACE, np.array(PRIOR), forgetting=f)
    model.update(np.array([0.0, -np.inf, 1.0, 2.0]))   # "fast" alone ruled out
    model.update(np.array([3.0, 1.0, -1.0, 0.5]))      # finite: must not revive it
    for _ in range(300):
        model.update(np.zeros(4))
        assert model.log_probabilities[1] == -np.inf
        assert model.probabilities[1] == 0.0
    # the survivors' prior, renormalised: weights 0.04, 0.16, 0.64 over 0.84
    expected = [math.log(0.04 / 0.84), NEG_INF, math.log(0.16 / 0.84), math.log(0.64 / 0.84)]
    assert_log_close(model.log_probabilities, expected, atol=1e-12)


@pytest.mark.parametrize("f", [0.0, 0.3])
def test_ruled_out_by_the_prior_stays_ruled_out(f):
    prior = [math.log(0.5), NEG_INF, math.log(0.25), math.log(0.25)]
    lls = [[1.0, 50.0, 0.0, -1.0], [0.0, 0.0, 2.0, 0.0], [-2.0, 9.0, 0.0, 1.0]]
    model = JointCapabilityModel(SPACE, np.array(prior), forgetting=f)
    for ll, exp in zip(lls, ref_run(prior, lls, f)):
        model.update(np.array(ll))
        assert model.log_probabilities[1] == -np.inf
        assert_log_close(model.log_probabilities, exp, atol=1e-12)


def test_evidence_ruling_out_every_survivor_is_refused_and_keeps_the_belief():
    model = JointCapabilityModel(SPACE, np.array(PRIOR), forgetting=0.5)
    model.update(np.array([0.0, -np.inf, -np.inf, 1.0]))
    before = model.log_probabilities.tolist()
    with pytest.raises(EvidenceError):
        model.update(np.array([-np.inf, 0.0, 0.0, -np.inf]))  # 0 and 3 survived
    assert model.log_probabilities.tolist() == before


# ---------------------------------------------------------------------------------------
# Normalisation with a huge log belief (a bug found while testing the two paths, fixed)
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("as_list", [False, True], ids=["fast-path", "numpy-path"])
@pytest.mark.parametrize("big", [1e17, 1e300])
def test_two_huge_batches_for_different_combinations_stay_normalised(as_list, big):
    model = JointCapabilityModel(SPACE)
    for ll in ([0.0, 0.0, 0.0, big], [0.0, 0.0, big, 0.0]):
        model.update(list(ll) if as_list else np.array(ll))
    # by hand: after the two batches, "open" and "fast+open" are tied, every other
    # combination is ~exp(-big) less likely
    np.testing.assert_allclose(model.probabilities, [0.0, 0.0, 0.5, 0.5], atol=1e-12)
    assert math.isclose(math.fsum(model.probabilities.tolist()), 1.0, abs_tol=1e-12)
    assert (model.marginals <= 1.0 + 1e-12).all()
