"""The acting values of a DQN learner, cached per state so that acting does not run the
network at every step.

For tasks of at most :data:`TABLE_LIMIT` states the cache is a table of ``Q(s, .)`` for every
state, recomputed by blocks of states (one forward pass per block) only when the weights
changed and a value of that block is asked for; a greedy choice is then a Python ``max``
over a cached row, as with ``tabular-q``. Larger tasks cache the rows asked for, per state,
until the weights change.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .network import forward

TABLE_LIMIT = 65536
"""Tasks with at most this many states keep acting and target values for every state."""
VALUE_BLOCK = 512
"""States per forward pass when the table of acting values is refilled (the default block)."""


class ValueCache:
    """``Q(s, .)`` of the network ``layers`` (views that the learner updates in place) on the
    input table ``table`` (``None``: one-hot) for ``n_states`` states. ``all_idx``: the
    tensor of every state index when the task is small enough for a full table, else
    ``None``. Call :meth:`invalidate` whenever the weights change."""

    def __init__(self, layers, table, n_states: int, n_actions: int, all_idx, block: int,
                 device):
        self.layers, self.table, self.all_idx = layers, table, all_idx
        self.n_states, self.n_actions = n_states, n_actions
        self.block, self.device = block, device
        self.small = all_idx is not None
        self.dirty = True
        self._rows = None
        self._qtab: np.ndarray | None = None

    def invalidate(self) -> None:
        self.dirty = True

    def _refresh(self) -> None:
        """After the weights changed: every cached value is stale."""
        if self.small:
            if self._qtab is None:
                self._qtab = np.empty((self.n_states, self.n_actions), dtype=np.float32)
            self._stale = [True] * -(-self.n_states // self.block)
            self._rows = [None] * self.n_states
        else:
            self._rows = {}
        self.dirty = False

    def _fill(self, b: int) -> None:
        """The values of block ``b``: one forward pass (small tasks)."""
        lo = b * self.block
        hi = min(self.n_states, lo + self.block)
        self._qtab[lo:hi] = forward(self.layers, self.table,
                                    self.all_idx[lo:hi]).cpu().numpy()
        self._stale[b] = False

    def row(self, s: int) -> list[float]:
        """``Q(s, .)`` as a list of floats."""
        if self.dirty:
            self._refresh()
        row = self._rows[s] if self.small else self._rows.get(s)
        if row is None:
            if self.small:
                b = s // self.block
                if self._stale[b]:
                    self._fill(b)
                row = self._qtab[s].tolist()
            else:
                import torch

                idx = torch.tensor([s], device=self.device)
                row = forward(self.layers, self.table, idx)[0].cpu().tolist()
            self._rows[s] = row
        return row

    def batch(self, observations: Sequence) -> np.ndarray:
        """``(len(observations), n_actions)`` float64 values."""
        idx = np.asarray(observations, dtype=np.intp)
        if self.small:
            if self.dirty:
                self._refresh()
            for b in np.unique(idx // self.block).tolist():
                if self._stale[b]:
                    self._fill(b)
            return self._qtab[idx].astype(np.float64)
        import torch

        t = torch.from_numpy(idx.astype(np.int64)).to(self.device)
        return forward(self.layers, self.table, t).cpu().numpy().astype(np.float64)
