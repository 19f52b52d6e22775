"""Per-copy streams of uniforms for lock-step runs, each the same stream as a
``random.Random``'s ``random()``.

A scalar task or agent draws ``rng.random()`` one at a time. In lock-step, many copies
advance together and each draws from its *own* stream, some copies drawing at a step and
others not. :class:`Uniforms` keeps a block of each copy's next uniforms and a read
position per copy: ``take(rows)`` returns the next uniform of each listed copy and moves
only those on. Blocks are refilled from a numpy ``RandomState`` set to the copy's Mersenne
Twister state: CPython's ``random()`` and numpy's ``random_sample()`` both build a double
from two 32-bit outputs the same way, so copy ``i`` sees exactly the numbers its
``random.Random`` would have given, in the same order.
"""

from __future__ import annotations

import random

import numpy as np

BLOCK = 2048
"""Uniforms drawn per copy at a refill."""


def _state_of(rng: random.Random) -> np.random.RandomState:
    state = rng.getstate()[1]
    rs = np.random.RandomState()
    rs.set_state(("MT19937", np.array(state[:624], dtype=np.uint32), state[624]))
    return rs


class Uniforms:
    """The uniform streams of ``len(rngs)`` copies (``rngs``: their ``random.Random``s,
    copied: the originals are not advanced)."""

    def __init__(self, rngs, block: int = BLOCK):
        self._src = [_state_of(r) for r in rngs]
        n = len(self._src)
        self.block = block
        self._buf = np.empty((n, 2 * block))
        for i, rs in enumerate(self._src):
            self._buf[i] = rs.random_sample(2 * block)
        self._width = 2 * block
        self._flat = self._buf.reshape(-1)  # a view: one gather per take
        self._pos = np.zeros(n, dtype=np.intp)

    def take(self, rows: np.ndarray) -> np.ndarray:
        """The next uniform of each copy in ``rows`` (distinct indices), moving them on."""
        pos = self._pos[rows]
        out = self._flat.take(rows * self._width + pos)
        pos += 1
        self._pos[rows] = pos
        if pos.max(initial=0) >= self.block:
            self._refill(rows[pos >= self.block])
        return out

    def take_all(self) -> np.ndarray:
        """:meth:`take` for every copy."""
        return self.take(np.arange(len(self._pos)))

    def _refill(self, rows) -> None:
        b = self.block
        for i in rows.tolist():  # rare: once per ``block`` draws of a copy
            p = self._pos[i]
            buf = self._buf[i]
            rest = 2 * b - p
            buf[:rest] = buf[p:]
            buf[rest:] = self._src[i].random_sample(p)
            self._pos[i] = 0
