"""CPython's ``random.Random`` in numba: the Mersenne Twister (MT19937) and ``random()``
(53-bit doubles from two 32-bit outputs), so that compiled code draws, from a copied
state, exactly the numbers the scalar engine's generator would have drawn.

A stream is a ``uint32[625]`` array: the 624 words of ``Random.getstate()[1]`` and the
position (the 625th entry), as :func:`state_of` builds it.
"""

from __future__ import annotations

import random as _random

import numpy as np
from numba import njit


def state_of(rng: _random.Random) -> np.ndarray:
    """The stream of ``rng`` (a copy: ``rng`` is not advanced)."""
    return np.array(rng.getstate()[1], dtype=np.uint32)


@njit(cache=True, inline="always")
def _twist(mt):
    for k in range(624):
        y = (mt[k] & np.uint32(0x80000000)) | (mt[(k + 1) % 624] & np.uint32(0x7fffffff))
        v = mt[(k + 397) % 624] ^ (y >> np.uint32(1))
        if y & np.uint32(1):
            v ^= np.uint32(0x9908b0df)
        mt[k] = v
    mt[624] = 0


@njit(cache=True)
def _word(mt) -> np.uint32:
    if mt[624] >= 624:
        _twist(mt)
    y = mt[mt[624]]
    mt[624] += 1
    y ^= y >> np.uint32(11)
    y ^= (y << np.uint32(7)) & np.uint32(0x9d2c5680)
    y ^= (y << np.uint32(15)) & np.uint32(0xefc60000)
    y ^= y >> np.uint32(18)
    return y


@njit(cache=True)
def uniform(mt) -> float:
    """``random.Random.random()`` on the stream ``mt``."""
    a = _word(mt) >> np.uint32(5)
    b = _word(mt) >> np.uint32(6)
    return (a * 67108864.0 + b) * (1.0 / 9007199254740992.0)


@njit(cache=True)
def randbelow(mt, n: int) -> int:
    """``random.Random.randrange(n)`` (``_randbelow_with_getrandbits``), for ``n`` below
    ``2**32``: ``getrandbits(n.bit_length())`` until it is below ``n``."""
    k = 0
    while (n >> k) > 0:
        k += 1
    while True:
        r = int(_word(mt) >> np.uint32(32 - k))
        if r < n:
            return r
