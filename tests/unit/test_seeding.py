"""Seeding: one root seed, streams addressed by (purpose, indices)."""

from __future__ import annotations

import random

import numpy as np
import pytest

from capframe.seeding import AGENT, ENVIRONMENT, PRETRAIN, int_seed, numpy_rng, python_rng


def _np_draws(*address):
    return numpy_rng(*address).integers(0, 2**62, size=8).tolist()


def _py_draws(*address):
    r = python_rng(*address)
    return [r.getrandbits(62) for _ in range(8)]


ADDRESSES = [
    (0, PRETRAIN), (0, ENVIRONMENT), (0, AGENT), (1, AGENT),
    (0, AGENT, 0), (0, AGENT, 1), (0, AGENT, 1, 2), (0, AGENT, 2, 1), (0, AGENT, 1, 0),
    (7, ENVIRONMENT, 3, 0),
]


@pytest.mark.parametrize("address", ADDRESSES)
def test_same_address_same_stream(address):
    assert _np_draws(*address) == _np_draws(*address)
    assert _py_draws(*address) == _py_draws(*address)
    assert int_seed(*address) == int_seed(*address)


def test_different_addresses_differ():
    for draw in (_np_draws, _py_draws):
        streams = [tuple(draw(*a)) for a in ADDRESSES]
        assert len(set(streams)) == len(ADDRESSES)
    seeds = [int_seed(*a) for a in ADDRESSES]
    assert len(set(seeds)) == len(ADDRESSES)


def test_int_seed_range_and_type():
    for a in ADDRESSES:
        s = int_seed(*a)
        assert type(s) is int and 0 <= s < 2**63


def test_stream_depends_only_on_its_address_not_on_draw_order():
    alone = _np_draws(5, AGENT, 3)
    for a in ADDRESSES:  # draw other streams first
        _np_draws(*a)
    assert _np_draws(5, AGENT, 3) == alone
    # numpy index types are accepted and give the same stream
    assert _np_draws(np.int64(5), AGENT, np.int32(3)) == alone


def test_no_global_rng_is_touched():
    random.seed(123)
    np.random.seed(123)
    py_state, np_state = random.getstate(), np.random.get_state()
    _np_draws(0, AGENT, 1)
    _py_draws(0, AGENT, 1)
    int_seed(0, AGENT, 1)
    assert random.getstate() == py_state
    after = np.random.get_state()
    assert after[0] == np_state[0] and (after[1] == np_state[1]).all() and after[2] == np_state[2]
