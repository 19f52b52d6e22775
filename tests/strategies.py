"""Hypothesis strategies shared by the test suite (import as ``strategies``; ``tests/`` is on
``sys.path`` because it holds the root ``conftest.py``).

* :func:`capability_spaces` -- ``CapabilitySpace`` with ``k`` in ``min_k..max_k`` (1..6).
* :func:`log_likelihoods` -- one log-likelihood vector over ``2**k`` combinations: finite
  values (moderate or, with ``extreme=True``, as large as +-1e300 and as small as +-1e-300) and
  some ``-inf`` entries, never all ``-inf``.
* :func:`evidence_sequences` -- several such vectors sharing one combination that none rules
  out, so that no update in any order can rule out every combination.
* :func:`independent_priors` -- one presence probability per capability.
* :func:`joint_log_priors` -- an arbitrary joint log prior (some ``-inf`` entries allowed).
"""

from __future__ import annotations

import math

import hypothesis.strategies as st
import numpy as np

from capframe.capabilities import CapabilitySpace
from capframe_plugins.learners.tabular_q import TabularQ

NEG_INF = -math.inf

# Names that CapabilitySpace accepts: non-empty, no "+", not "none".
capability_names = st.from_regex(r"[a-z][a-z0-9_]{0,7}", fullmatch=True).filter(
    lambda s: s != "none"
)


@st.composite
def capability_spaces(draw, min_k: int = 1, max_k: int = 6) -> CapabilitySpace:
    k = draw(st.integers(min_k, max_k))
    names = draw(st.lists(capability_names, min_size=k, max_size=k, unique=True))
    return CapabilitySpace(names)


#: Log-likelihood values of the size real evidence sources produce.
moderate_values = st.floats(-30.0, 30.0, allow_nan=False, allow_infinity=False)

#: Very large and very small finite magnitudes, mixed with moderate ones.
extreme_values = st.one_of(
    moderate_values,
    st.sampled_from([1e300, -1e300, 1e200, -1e200, 1e-300, -1e-300, 5e-324, 0.0, -0.0]),
    st.floats(-1e300, 1e300, allow_nan=False, allow_infinity=False),
)


@st.composite
def log_likelihoods(draw, n: int, *, extreme: bool = False, neg_inf: bool = True,
                    keep: int | None = None) -> np.ndarray:
    """A float vector of length ``n``. About one entry in five is ``-inf`` when ``neg_inf``,
    never all of them, and never entry ``keep`` when given."""
    values = draw(st.lists(extreme_values if extreme else moderate_values,
                           min_size=n, max_size=n))
    if neg_inf and n > 1:
        ruled = draw(st.lists(st.integers(0, 4).map(lambda x: x == 0), min_size=n, max_size=n))
        survivor = keep if keep is not None else draw(st.integers(0, n - 1))
        ruled[survivor] = False
        values = [NEG_INF if r else v for v, r in zip(values, ruled)]
    return np.array(values, dtype=np.float64)


@st.composite
def evidence_sequences(draw, n: int, *, min_size: int = 1, max_size: int = 5,
                       extreme: bool = False, neg_inf: bool = True) -> list[np.ndarray]:
    """Several log-likelihood vectors over ``n`` combinations that all keep one common
    combination possible (so no prefix, in any order, rules out everything)."""
    keep = draw(st.integers(0, n - 1))
    size = draw(st.integers(min_size, max_size))
    return [draw(log_likelihoods(n, extreme=extreme, neg_inf=neg_inf, keep=keep))
            for _ in range(size)]


def independent_priors(k: int) -> st.SearchStrategy[tuple[float, ...]]:
    """One probability of presence per capability, strictly inside (0, 1); often the paper's
    0.8 for all."""
    each = st.one_of(st.just(0.8), st.floats(0.02, 0.98))
    return st.one_of(st.just((0.8,) * k), st.tuples(*([each] * k)))


@st.composite
def joint_log_priors(draw, n: int) -> np.ndarray:
    """An unnormalised joint log prior over ``n`` combinations; some entries may be -inf,
    never all."""
    return draw(log_likelihoods(n, neg_inf=True))


def spaces_with_evidence(min_k: int = 1, max_k: int = 6, **kw):
    """``(space, [L_1, ..., L_m])`` with vectors sized for the space."""
    return capability_spaces(min_k, max_k).flatmap(
        lambda s: st.tuples(st.just(s), evidence_sequences(s.n_combinations, **kw)))


class NoTableQ(TabularQ):
    """A tabular learner without ``.table``: forces the policy bank's generic (non-tabular)
    path, with the same values."""

    @property
    def table(self):
        raise AttributeError("table")

    def batch_action_values(self, observations):
        return np.array([self.q[int(o)] for o in observations], dtype=np.float64)
