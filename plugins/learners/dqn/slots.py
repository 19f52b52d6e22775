"""``dqn-conditioned`` at large ``k``: the input rows of ``Q(s, c)`` made on demand.

Up to :data:`EAGER_LIMIT` combinations the conditioned network's master holds a table of the
input rows of every code, ``(2**k + 1) * n`` rows (:func:`.bank.conditioned_features`).
Beyond, nothing of size ``2**k`` is built: the master's index is ``slot * n + s`` over the
slots of the combinations pre-training met (slot 0: the unknown person; a slot is made the
first time a combination is met, :meth:`SlotRows.slot_of`), and its input rows
``[features(s), code(c)]`` are concatenated per batch (:class:`SlotRows`). A policy of the
bank is a view with its own ``n`` rows ``[features(s), code(c)]``
(:func:`code_rows`), built when asked for, for any combination, met or not.
"""

from __future__ import annotations

import numpy as np

EAGER_LIMIT = 64
"""Up to this many combinations (k <= 6) ``dqn-conditioned`` keeps its table of every code's
rows (bit-identical to the bank before slots); beyond, slots (:class:`SlotRows`)."""
VALUES_LIMIT = 4096
"""The most combinations (k <= 12) for which a conditioned bank answers ``values`` (every
combination's action values at once) and ``visits``."""
SEEN_IN_META = 16
"""Combinations met in pre-training listed in the bank's meta (the file has all)."""


def combination_code(c: int, k: int) -> np.ndarray:
    """``(k,)`` float32: +1 where combination ``c`` has capability ``j``, else -1 (row ``c``
    of :func:`.bank.condition_codes`, without the table)."""
    bits = (int(c) >> np.arange(k, dtype=np.int64)) & 1
    return (2.0 * bits - 1.0).astype(np.float32)


def code_rows(features: np.ndarray, code: np.ndarray) -> np.ndarray:
    """``(n, d + k)``: ``[features(s), code]`` for every state ``s``."""
    return np.hstack([features, np.tile(code, (len(features), 1))]).astype(np.float32)


def seen_summary(seen: list[int], n_combinations: int, told: int, untold: int) -> dict:
    """The bank meta's bounded record of the combinations pre-training told the network."""
    return {"distinct": len(seen), "of": int(n_combinations), "first": seen[:SEEN_IN_META],
            "episodes_told": told, "episodes_unknown": untold}


class SlotRows:
    """The master's input rows, made per batch: row ``slot * n + s`` is ``[features(s),
    code(slot)]``; slot 0 codes the unknown person (zeros), slot ``i >= 1`` the ``i``-th
    combination met (:attr:`combinations`). ``capacity`` slots at most."""

    def __init__(self, features: np.ndarray, k: int, capacity: int, device):
        import torch

        from .learner import feature_digest

        self.base = np.asarray(features, dtype=np.float32)
        self.n, self.k, self.capacity = len(self.base), k, capacity
        self.width = self.base.shape[1] + k
        self.digest = f"slots:{feature_digest(self.base)}:k{k}"
        self._F = torch.from_numpy(self.base).to(device)
        self._codes = torch.zeros((capacity, k), device=device)
        self.combinations: list[int] = []
        """The combination of slot ``i + 1``, in the order met."""
        self._slot: dict[int, int] = {}

    def slot_of(self, c: int, create: bool = True) -> int | None:
        """The slot of combination ``c``, made if new (``create``; else ``None``)."""
        slot = self._slot.get(c)
        if slot is None and create:
            import torch

            slot = len(self.combinations) + 1
            if slot >= self.capacity:
                raise RuntimeError(f"all {self.capacity} slots of the conditioned network "
                                   "are taken")
            self._codes[slot] = torch.from_numpy(combination_code(c, self.k))
            self._slot[c] = slot
            self.combinations.append(int(c))
        return slot

    def __getitem__(self, idx):
        import torch

        n = self.n
        return torch.cat((self._F[idx % n],
                          self._codes[torch.div(idx, n, rounding_mode="floor")]), 1)


def coded_values(layers, base: np.ndarray, combinations: np.ndarray, observations,
                 device) -> np.ndarray:
    """``(m, len(observations), n_actions)`` float64: ``Q(s, c)`` of the network ``layers``
    for ``combinations[i, j]`` (an ``(m, len(observations))`` int array) at observation
    ``j``, one forward pass over the rows ``[base[s], code(c)]`` (``base``: the ``(n, d)``
    state features)."""
    import torch

    from .network import forward

    obs = np.asarray(observations, dtype=np.intp)
    combos = np.asarray(combinations, dtype=np.int64)
    m, r, d = combos.shape[0], len(obs), base.shape[1]
    k = layers[0][0].shape[0] - d
    codes = 2.0 * ((combos[:, :, None] >> np.arange(k)) & 1) - 1.0  # (m, r, k)
    x = np.concatenate([np.broadcast_to(base[obs], (m, r, d)), codes], axis=2)
    table = torch.from_numpy(np.ascontiguousarray(x.reshape(m * r, d + k), dtype=np.float32))
    with torch.no_grad():
        q = forward(layers, table.to(device), torch.arange(m * r, device=device))
    return q.cpu().numpy().astype(np.float64).reshape(m, r, -1)
