"""capframe.trace.Trace: a run's estimates as arrays that read as the old list of
``(step, marginals tuple)`` pairs."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from capframe.trace import Trace

PAIRS = [(0, (0.8, 0.8)), (10, (0.7, 0.9)), (20, (0.25, 0.95))]


def test_it_reads_as_the_list_of_pairs():
    t = Trace.of(PAIRS)
    assert len(t) == 3 and list(t) == PAIRS
    assert t[-1] == (20, (0.25, 0.95)) and t[0][0] == 0
    assert isinstance(t[1][0], int) and isinstance(t[1][1][0], float)
    assert t == PAIRS and PAIRS == t  # both ways round
    assert t != PAIRS[:2] and t != [(0, (0.8, 0.8)), (10, (0.7, 0.9)), (20, (0.25, 0.9))]
    assert list(t[1:]) == PAIRS[1:] and isinstance(t[1:], Trace)
    assert t.steps.dtype == np.int64 and t.marginals.shape == (3, 2) and t.k == 2


def test_arrays_equal_and_pickled_traces_compare_equal():
    t = Trace.of(PAIRS)
    assert Trace(t.steps.copy(), t.marginals.copy()) == t
    back = pickle.loads(pickle.dumps(t))
    assert back == t and back is not t and np.array_equal(back.marginals, t.marginals)
    other = Trace(t.steps, t.marginals + 1e-15)
    assert other != t


def test_of_keeps_a_trace_and_builds_an_empty_one_of_the_given_width():
    t = Trace.of(PAIRS)
    assert Trace.of(t) is t
    empty = Trace.of([], 4)
    assert len(empty) == 0 and empty.marginals.shape == (0, 4) and not empty


@pytest.mark.parametrize("steps, marg", [([0, 1], [[0.5]]), ([[0]], [[0.5]]),
                                         ([0], [0.5])])
def test_mismatched_shapes_are_refused_with_both_shapes(steps, marg):
    with pytest.raises(ValueError, match="shapes"):
        Trace(steps, marg)
