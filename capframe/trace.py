"""One run's recorded estimates as two arrays, the form every engine hands on.

A navigation experiment records about 12,000 estimates per run and 240 runs; as Python
``(step, tuple)`` pairs that is about 9 million float objects, each converted back to arrays
by the summary, the convergence tables and the plots. A :class:`Trace` keeps them as one
``int64`` array of steps and one ``(records, k)`` array of marginals (8 bytes a number
instead of about 32), and reads as the old list of pairs wherever code iterates, indexes or
compares it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


class Trace(Sequence):
    """``steps[i]``: the evidence pairs used when record ``i`` was taken; ``marginals[i]``:
    the marginals then, in capability order. As a sequence: ``(step, marginals tuple)``."""

    __slots__ = ("steps", "marginals")

    def __init__(self, steps, marginals):
        steps = np.asarray(steps, dtype=np.int64)
        marginals = np.asarray(marginals, dtype=np.float64)
        if steps.ndim != 1 or marginals.ndim != 2 or len(steps) != len(marginals):
            raise ValueError(f"a trace needs (n,) steps and (n, k) marginals, got shapes "
                             f"{steps.shape} and {marginals.shape}")
        self.steps, self.marginals = steps, marginals

    @classmethod
    def of(cls, records, k: int | None = None) -> Trace:
        """``records`` as a trace: a trace itself, or ``[(step, marginals)]`` (``k``: the
        width when there are no records)."""
        if isinstance(records, Trace):
            return records
        records = list(records)
        if not records:
            return cls(np.zeros(0, np.int64), np.zeros((0, k or 0)))
        return cls([s for s, _ in records], [m for _, m in records])

    @property
    def k(self) -> int:
        return self.marginals.shape[1]

    def __len__(self) -> int:
        return len(self.steps)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return Trace(self.steps[i], self.marginals[i])
        return int(self.steps[i]), tuple(self.marginals[i].tolist())

    def __iter__(self):
        return zip(self.steps.tolist(), map(tuple, self.marginals.tolist()))

    def __eq__(self, other) -> bool:
        if isinstance(other, Trace):
            return bool(np.array_equal(self.steps, other.steps)
                        and np.array_equal(self.marginals, other.marginals))
        if isinstance(other, Sequence) and not isinstance(other, (str, bytes)):
            return list(self) == list(other)
        return NotImplemented

    __hash__ = None  # mutable arrays inside

    def __repr__(self) -> str:
        return f"Trace({len(self)} records, k = {self.k})"

    def __getstate__(self):
        return self.steps, self.marginals

    def __setstate__(self, state) -> None:
        self.steps, self.marginals = state
