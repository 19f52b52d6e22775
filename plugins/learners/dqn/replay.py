"""The replay buffer of a DQN learner: transitions in preallocated numpy arrays (no
per-step tensor allocation), each with the id of its next state's action mask in a small
table of the distinct masks seen."""

from __future__ import annotations

from typing import Any

import numpy as np

MASK_CACHE_LIMIT = 4096
"""Action-mask objects remembered by identity; beyond this many (a caller that builds a new
list every step) the memo is cleared."""


class MaskTable:
    """The distinct next-state action masks, as rows of a boolean tensor (``tensor``, on the
    learner's device); id 0 is "all actions"."""

    def __init__(self, n_actions: int, device):
        self.n_actions, self.device = n_actions, device
        self.rows = [np.ones(n_actions, dtype=bool)]
        self._of: dict[bytes, int] = {self.rows[0].tobytes(): 0}
        self._by_obj: dict[int, tuple[Any, int]] = {}
        self._stack()

    def __len__(self) -> int:
        return len(self.rows)

    def _stack(self) -> None:
        import torch

        self.tensor = torch.from_numpy(np.stack(self.rows)).to(self.device)

    def id_of(self, enabled) -> int:
        """The id of the mask enabling the action indices ``enabled`` (added if new)."""
        hit = self._by_obj.get(id(enabled))
        if hit is not None and hit[0] is enabled:  # the loops pass cached lists
            return hit[1]
        row = np.zeros(self.n_actions, dtype=bool)
        row[np.asarray(list(enabled), dtype=np.intp)] = True
        if not row.any():
            raise ValueError("next_enabled is empty: a state needs at least one action")
        key = row.tobytes()
        mid = self._of.get(key)
        if mid is None:
            mid = self._of[key] = len(self.rows)
            self.rows.append(row)
            self._stack()
        if len(self._by_obj) > MASK_CACHE_LIMIT:
            self._by_obj.clear()
        self._by_obj[id(enabled)] = (enabled, mid)  # the reference keeps the id unique
        return mid


class ReplayBuffer:
    """``capacity`` transitions (the oldest overwritten), sampled uniformly with replacement
    from a numpy stream of ``seed``."""

    def __init__(self, capacity: int, n_actions: int, seed: int, device):
        self.device = device
        self.ints = np.zeros((4, capacity), dtype=np.int64)  # s, a, s', next-mask id
        self.floats = np.zeros((2, capacity), dtype=np.float32)  # r, gamma * (1 - terminated)
        self.pos = self.size = 0
        self.rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1,)))
        self.masks = MaskTable(n_actions, device)

    def add(self, s, a, r, s2, discount: float, mask_id: int) -> None:
        i = self.pos
        ints, floats = self.ints, self.floats
        ints[0, i] = s
        ints[1, i] = a
        ints[2, i] = s2
        ints[3, i] = mask_id
        floats[0, i] = r
        floats[1, i] = discount
        i += 1
        cap = ints.shape[1]
        self.pos = 0 if i == cap else i
        if self.size < cap:
            self.size += 1

    def sample(self, batch_size: int):
        """A minibatch: (s, a, s', mask id, r, discount) tensors."""
        import torch

        idx = self.rng.integers(0, self.size, size=batch_size)
        ints = torch.from_numpy(self.ints[:, idx]).to(self.device)
        floats = torch.from_numpy(self.floats[:, idx]).to(self.device)
        return ints[0], ints[1], ints[2], ints[3], floats[0], floats[1]
