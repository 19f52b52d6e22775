"""CapabilitySpace: names, combination table, priors and masks from marginals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from capframe.capabilities import CapabilitySpace, enabled_from_marginals
from capframe.errors import ConfigError, EvidenceError


@pytest.fixture
def space() -> CapabilitySpace:
    return CapabilitySpace(("fast", "open"))


def test_combination_names_follow_bit_order(space):
    assert space.k == 2 and space.n_combinations == 4
    assert [space.combination_name(i) for i in range(4)] == ["none", "fast", "open", "fast+open"]
    assert space.combination_names == ("none", "fast", "open", "fast+open")


def test_bits_table(space):
    np.testing.assert_array_equal(space.bits, [[0, 0], [1, 0], [0, 1], [1, 1]])
    big = CapabilitySpace(("a", "b", "c"))
    assert big.bits.shape == (8, 3)
    for i in range(8):
        assert big.bits[i].tolist() == [float((i >> j) & 1) for j in range(3)]


def test_has(space):
    assert space.has(3, "fast") and space.has(3, "open")
    assert space.has(1, "fast") and not space.has(1, "open")
    assert not space.has(0, "fast")


@pytest.mark.parametrize("spec, index", [
    ("none", 0), ("fast", 1), ("open", 2), ("fast+open", 3), ("open+fast", 3),
    (0, 0), (3, 3), (np.int64(2), 2),
    (["open"], 2), (("fast", "open"), 3), ([], 0),
    ([True, False], 1), ((False, True), 2), ([True, True], 3), (np.array([False, False]), 0),
])
def test_combination_index_accepts_names_flags_and_indices(space, spec, index):
    assert space.combination_index(spec) == index


@pytest.mark.parametrize("k", [1, 2, 3, 6])
def test_name_index_round_trip(k):
    s = CapabilitySpace([f"c{j}" for j in range(k)])
    for i in range(s.n_combinations):
        assert s.combination_index(s.combination_name(i)) == i


@pytest.mark.parametrize("bad", ["slow", "fast+slow", "Fast"])
def test_unknown_capability_name_lists_valid_names(space, bad):
    with pytest.raises(ConfigError) as exc:
        space.combination_index(bad)
    msg = str(exc.value)
    assert "'fast'" in msg and "'open'" in msg
    assert repr(bad.split("+")[-1]) in msg
    assert "none" in msg


@pytest.mark.parametrize("spec", [4, -1, True, False, [True], [True, False, True]])
def test_bad_indices_and_flags_are_config_errors(space, spec):
    with pytest.raises(ConfigError):
        space.combination_index(spec)


def test_combination_name_out_of_range(space):
    with pytest.raises(ConfigError, match="0..3"):
        space.combination_name(4)


@pytest.mark.parametrize("names", [(), ("",), ("a+b",), ("none",), ("a", "a"), (3,)])
def test_invalid_capability_names_are_refused(names):
    with pytest.raises(ValueError):
        CapabilitySpace(names)


def test_too_many_capabilities_refused():
    with pytest.raises(ValueError, match="at most 62"):
        CapabilitySpace([f"c{j}" for j in range(63)])


def test_a_large_space_refuses_to_list_its_combinations():
    big = CapabilitySpace([f"c{j}" for j in range(24)])
    assert big.n_combinations == 1 << 24 and big.combination_name(5) == "c0+c2"
    for what in ("bits", "combination_names"):
        with pytest.raises(ConfigError, match="too many to list"):
            getattr(big, what)
    with pytest.raises(ConfigError, match="too many to list"):
        big.independent_log_prior(0.8)


def test_the_exact_joint_refuses_k_beyond_16():
    from capframe_plugins.models.joint import JointCapabilityModel, JointParams

    big = CapabilitySpace([f"c{j}" for j in range(17)])
    with pytest.raises(EvidenceError, match="stops at k = 16"):
        JointCapabilityModel(big)

    class Task30:
        capability_space = CapabilitySpace([f"c{j}" for j in range(30)])

    (problem,) = JointParams().config_problems(Task30())
    assert "2**30 = 1,073,741,824" in problem and "88.0 GiB" in problem
    assert "factored" in problem


def test_independent_log_prior_paper_value(space):
    np.testing.assert_allclose(np.exp(space.independent_log_prior(0.8)),
                               [0.04, 0.16, 0.16, 0.64], rtol=1e-12)


def test_independent_log_prior_per_capability(space):
    # fast present with 0.9, open with 0.3
    np.testing.assert_allclose(np.exp(space.independent_log_prior([0.9, 0.3])),
                               [0.1 * 0.7, 0.9 * 0.7, 0.1 * 0.3, 0.9 * 0.3], rtol=1e-12)


def test_independent_log_prior_k3_sums_to_one():
    s = CapabilitySpace(("a", "b", "c"))
    p = np.exp(s.independent_log_prior(0.8))
    assert math.isclose(p.sum(), 1.0, rel_tol=1e-12)
    assert math.isclose(p[7], 0.8**3, rel_tol=1e-12)
    assert math.isclose(p[0], 0.2**3, rel_tol=1e-12)


@pytest.mark.parametrize("p", [0.0, 1.0, -0.1, 1.5, float("nan"), [0.5, 1.0]])
def test_independent_log_prior_refuses_degenerate_probabilities(space, p):
    with pytest.raises(ConfigError, match="strictly between 0 and 1"):
        space.independent_log_prior(p)


def test_requirement_matrix(space):
    req = space.requirement_matrix([(), ("fast",), ("open",), ("fast", "open")])
    np.testing.assert_array_equal(req, [[False, False], [True, False], [False, True],
                                        [True, True]])
    assert req.dtype == bool


def test_requirement_matrix_unknown_capability(space):
    with pytest.raises(ConfigError) as exc:
        space.requirement_matrix([(), ("strong",)])
    assert "action 1" in str(exc.value) and "'strong'" in str(exc.value)
    assert "fast" in str(exc.value) and "open" in str(exc.value)


REQ = np.array([[False, False], [True, False], [False, True], [True, True]])


@pytest.mark.parametrize("marginals, enabled", [
    ([0.5, 0.5], [True, True, True, True]),      # boundary: P(c) == d is enabled
    ([0.49, 0.5], [True, False, True, False]),
    ([0.5, 0.4999999], [True, True, False, False]),
    ([0.0, 0.0], [True, False, False, False]),   # actions needing nothing stay enabled
    ([1.0, 0.9], [True, True, True, True]),
])
def test_enabled_from_marginals_threshold(marginals, enabled):
    np.testing.assert_array_equal(enabled_from_marginals(marginals, REQ, 0.5), enabled)


def test_enabled_from_marginals_other_thresholds():
    np.testing.assert_array_equal(enabled_from_marginals([0.7, 0.7], REQ, 0.8),
                                  [True, False, False, False])
    np.testing.assert_array_equal(enabled_from_marginals([0.0, 0.0], REQ, 0.0),
                                  [True, True, True, True])
