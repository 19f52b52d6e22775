"""What the simulated persons did: counts of transitions per capability combination.

Pre-training runs every combination's simulated person through thousands of episodes. What
followed each action there is the robot's best knowledge of ``P_c(s', r, done | s, a)`` for
a task that declares no model (:meth:`~capframe.interfaces.Task.transition_model`), and the
outcome evidence source (``outcome``) compares the online person's transitions with it.

:class:`OutcomeCounts` holds ``count[c, s, a, s', r, terminated]`` sparsely;
:class:`RecordingTask` wraps a task during pre-training and counts every step under the
combination of the episode's person (``task.combination``), whatever learner acts, so the
counts do not depend on which learner the bank holds. They travel inside the bank file
(``outcomes.*`` arrays, meta ``outcome_counts``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from capframe.checkpoint import ArraySpec
from capframe.errors import CheckpointError

FORMAT = 1
"""Version of the arrays written by :meth:`OutcomeCounts.arrays` (bank meta
``outcome_counts``)."""


class OutcomeCounts:
    """Sparse transition counts ``(c, s, a, s', r, terminated) -> n``."""

    def __init__(self, n_combinations: int):
        if n_combinations < 1:
            raise ValueError(f"need at least one combination, got {n_combinations}")
        self.n_combinations = int(n_combinations)
        self._counts: dict[tuple, int] | None = {}
        self._rows: tuple | None = None  # (keys, rewards, counts) not yet in the dict
        self._sorted: tuple | None = None  # (dict, len, total, arrays) of sorted_arrays()

    @property
    def counts(self) -> dict[tuple, int]:
        """``(c, s, a, s', r, terminated) -> n`` (built when first read where the counts
        came as rows: :meth:`from_rows`, :meth:`merged`, :meth:`from_arrays`)."""
        if self._counts is None:
            keys, rewards, n = self._rows
            self._counts = {(c, s, a, s2, r, bool(t)): k for (c, s, a, s2, t), r, k in
                            zip(keys.tolist(), rewards.tolist(), n.tolist())}
            self._rows = None
            if self._sorted is not None and self._sorted[0] is None:
                self._sorted = (self._counts, *self._sorted[1:])
        return self._counts

    @counts.setter
    def counts(self, value: dict[tuple, int]) -> None:
        self._counts, self._rows, self._sorted = value, None, None

    @classmethod
    def from_rows(cls, n_combinations: int, keys, rewards, counts, *, is_sorted=False
                  ) -> "OutcomeCounts":
        """Counts given as rows of distinct keys (``keys (n, 5)``: c, s, a, s', terminated;
        ``rewards``; ``counts``), the dict in their order; ``is_sorted``: in the order of
        :meth:`sorted_arrays` already."""
        out = cls(n_combinations)
        out._counts, out._rows = None, (keys, rewards, counts)
        if is_sorted:
            out._sorted = (None, len(keys), int(counts.sum()), out._rows)
        return out

    @classmethod
    def merged(cls, n_combinations: int, parts) -> "OutcomeCounts":
        """``parts`` merged in order (as :meth:`merge` one after the other); with numpy
        where every part is still rows (compiled pre-training's), into sorted rows."""
        parts = list(parts)
        if not parts or any(p._counts is not None for p in parts):
            out = cls(n_combinations)
            for p in parts:
                out.merge(p)
            return out
        if any(p.n_combinations != n_combinations for p in parts):
            raise ValueError("cannot merge counts over other numbers of combinations")
        keys = np.concatenate([p._rows[0] for p in parts]).reshape(-1, 5)
        rewards = np.concatenate([p._rows[1] for p in parts])
        n = np.concatenate([p._rows[2] for p in parts])
        order = np.lexsort((keys[:, 4], rewards, keys[:, 3], keys[:, 2], keys[:, 1], keys[:, 0]))
        keys, rewards, n = keys[order], rewards[order], n[order]
        first = np.ones(len(keys), bool)  # a new key; stable: the first part's reward kept
        first[1:] = (keys[1:] != keys[:-1]).any(axis=1) | (rewards[1:] != rewards[:-1])
        starts = np.flatnonzero(first)
        summed = np.add.reduceat(n, starts) if len(n) else n
        return cls.from_rows(n_combinations, np.ascontiguousarray(keys[starts]),
                             rewards[starts], summed.astype(np.int64), is_sorted=True)

    def record(self, combination: int, state: int, action: int, next_state: int,
               reward: float, terminated: bool) -> None:
        key = (combination, state, action, next_state, reward, terminated)
        c = self.counts
        c[key] = c.get(key, 0) + 1

    def merge(self, other: "OutcomeCounts") -> "OutcomeCounts":
        if other.n_combinations != self.n_combinations:
            raise ValueError(f"cannot merge counts over {other.n_combinations} combinations "
                             f"into counts over {self.n_combinations}")
        self._sorted = None
        c = self.counts
        for key, n in other.counts.items():
            c[key] = c.get(key, 0) + n
        return self

    @property
    def total(self) -> int:
        return int(self._rows[2].sum()) if self._counts is None else sum(self.counts.values())

    def __len__(self) -> int:
        return len(self._rows[0]) if self._counts is None else len(self.counts)

    def sorted_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(keys (n, 5) int64: c, s, a, s', terminated; rewards; counts)`` in the order of
        ``sorted(counts.items())`` (by c, s, a, s', reward, terminated), kept until the
        counts change (``record``, ``merge``, or a dict of another size or total)."""
        held = self._sorted
        if held is not None and self._counts is None:
            return held[3]
        c = self.counts
        if held is not None and held[0] is c and held[1] == len(c):
            if held[2] == sum(c.values()):
                return held[3]
        if c:
            cols = list(zip(*c))
            keys = np.array([cols[0], cols[1], cols[2], cols[3], cols[5]], np.int64).T
            rewards = np.array(cols[4], np.float64)
            counts = np.fromiter(c.values(), np.int64, len(c))
        else:
            keys, rewards, counts = np.zeros((0, 5), np.int64), np.zeros(0), np.zeros(0, np.int64)
        order = np.lexsort((keys[:, 4], rewards, keys[:, 3], keys[:, 2], keys[:, 1], keys[:, 0]))
        out = (np.ascontiguousarray(keys[order]), rewards[order], counts[order])
        self._sorted = (c, len(c), int(counts.sum()), out)
        return out

    # -- files ------------------------------------------------------------------------------
    def arrays(self, prefix: str = "outcomes.") -> dict[str, np.ndarray]:
        """Plain numpy arrays (no pickle) for a checkpoint: ``keys`` ``(n, 5)`` int64 (c, s, a,
        s', terminated), ``rewards`` float64, ``counts`` int64, sorted by key."""
        keys, rewards, counts = (a.copy() for a in self.sorted_arrays())
        return {f"{prefix}keys": keys, f"{prefix}rewards": rewards, f"{prefix}counts": counts,
                f"{prefix}n_combinations": np.array([self.n_combinations], dtype=np.int64)}

    @staticmethod
    def schema(prefix: str = "outcomes.") -> dict[str, ArraySpec]:
        """What :meth:`from_arrays` reads (for :func:`~capframe.checkpoint.load_arrays`):
        integer keys ``(n, 5)``, non-negative; finite float rewards; integer counts of at
        least 1; one integer ``n_combinations`` of at least 1."""
        return {f"{prefix}keys": ArraySpec(kind="i", shape=(None, 5), minimum=0),
                f"{prefix}rewards": ArraySpec(kind="f", ndim=1, finite=True),
                f"{prefix}counts": ArraySpec(kind="i", ndim=1, minimum=1),
                f"{prefix}n_combinations": ArraySpec(kind="i", shape=(1,), minimum=1)}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], prefix: str = "outcomes.",
                    where: str = "bank") -> "OutcomeCounts":
        """The inverse of :meth:`arrays`; raises :class:`CheckpointError` naming what is
        wrong (missing array, shape, dtype, negative count, combination out of range)."""
        names = ("keys", "rewards", "counts", "n_combinations")
        missing = [n for n in names if prefix + n not in arrays]
        if missing:
            raise CheckpointError(f"{where}: outcome counts lack array(s) "
                                  f"{[prefix + n for n in missing]}")
        keys, rewards, counts, ncomb = (np.asarray(arrays[prefix + n]) for n in names)
        schema = cls.schema(prefix)
        for name, arr in zip(names, (keys, rewards, counts, ncomb)):
            kind = schema[prefix + name].kind
            if arr.dtype.kind not in kind:
                raise CheckpointError(f"{where}: outcome {name} have dtype {arr.dtype}, "
                                      f"expected {schema[prefix + name].describe_kind()}")
        if keys.ndim != 2 or keys.shape[1] != 5 or rewards.shape != (len(keys),) or \
                counts.shape != (len(keys),) or ncomb.shape != (1,):
            raise CheckpointError(f"{where}: outcome arrays have shapes keys {keys.shape}, "
                                  f"rewards {rewards.shape}, counts {counts.shape}, "
                                  f"n_combinations {ncomb.shape}; expected (n, 5), (n,), (n,), "
                                  "(1,)")
        n_comb = int(ncomb[0])
        if n_comb < 1 or (len(keys) and (keys[:, 0].min() < 0 or keys[:, 0].max() >= n_comb)):
            raise CheckpointError(f"{where}: outcome counts name combinations outside "
                                  f"0..{n_comb - 1}")
        if len(keys) and ((counts <= 0).any() or (keys[:, 1:4] < 0).any() or
                          not np.isfinite(rewards).all() or
                          not np.isin(keys[:, 4], (0, 1)).all()):
            raise CheckpointError(f"{where}: outcome counts must be positive, with "
                                  "non-negative state and action indices, finite rewards and "
                                  "terminated flags 0 or 1")
        keys = np.ascontiguousarray(keys, np.int64)
        rewards, counts = rewards.astype(np.float64), counts.astype(np.int64)
        order = np.lexsort((keys[:, 4], rewards, keys[:, 3], keys[:, 2], keys[:, 1], keys[:, 0]))
        ordered = (order == np.arange(len(keys))).all()
        distinct = ordered and not ((keys[1:] == keys[:-1]).all(axis=1) &
                                    (rewards[1:] == rewards[:-1])).any()
        if distinct:  # as written: the dict when first read, sorted_arrays() at no cost
            return cls.from_rows(n_comb, keys, rewards, counts, is_sorted=True)
        out = cls(n_comb)
        out.counts = {(int(c), int(s), int(a), int(s2), float(r), bool(t)): int(n)
                      for (c, s, a, s2, t), r, n in zip(keys.tolist(), rewards.tolist(),
                                                        counts.tolist())}
        return out


class RecordingTask:
    """A task whose ``step_index`` also counts the transition into ``counts`` under the
    current episode's combination. Everything else is the wrapped task's (attribute access
    is forwarded), so any pre-training loop runs on it unchanged."""

    def __init__(self, task: Any, counts: OutcomeCounts):
        self._task = task
        self._counts = counts
        self._state = -1

    def __getattr__(self, name):
        return getattr(self._task, name)

    def reset_index(self, **kwargs) -> int:
        self._state = s = self._task.reset_index(**kwargs)
        return s

    def step_index(self, action: int):
        s2, r, terminated, truncated = self._task.step_index(action)
        self._counts.record(self._task.combination, self._state, int(action), s2, float(r),
                            bool(terminated))
        self._state = s2
        return s2, r, terminated, truncated
