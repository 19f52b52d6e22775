"""One root seed -> a tree of independent streams, addressed by purpose and indices.

Each stream is ``SeedSequence(root, spawn_key=(purpose, *indices))``, so a stream depends only
on its address, never on how many other streams were drawn or in which process: results
are identical whatever the number of workers. No global RNG is touched.
"""

from __future__ import annotations

import functools
import random

import numpy as np

PRETRAIN = 0
ENVIRONMENT = 1
AGENT = 2
EVIDENCE = 3
PERSONS = 4


def seed_sequence(root: int, purpose: int, *indices: int) -> np.random.SeedSequence:
    return np.random.SeedSequence(entropy=int(root), spawn_key=(purpose, *map(int, indices)))


def int_seed(root: int, purpose: int, *indices: int) -> int:
    """A 63-bit integer seed for ``reset(seed=...)`` or ``random.Random``."""
    return int(seed_sequence(root, purpose, *indices).generate_state(2, np.uint64)[0] >> 1)


def python_rng(root: int, purpose: int, *indices: int) -> random.Random:
    """A private ``random.Random`` (fast scalar draws in inner loops)."""
    return random.Random(int_seed(root, purpose, *indices))


def numpy_rng(root: int, purpose: int, *indices: int) -> np.random.Generator:
    return np.random.default_rng(seed_sequence(root, purpose, *indices))


@functools.lru_cache(maxsize=16)
def sampled_persons(k: int, n: int, seed: int) -> tuple[int, ...]:
    """``n`` distinct combinations of ``k`` capabilities, uniformly at random: the first
    ``n`` distinct draws of the seed's stream, sorted."""
    rng = numpy_rng(seed, PERSONS, k)
    weights = [1 << j for j in range(k)]
    got: dict[int, None] = {}
    while len(got) < min(n, 1 << k):
        for row in rng.integers(0, 2, size=(n, k)).tolist():
            got.setdefault(sum(w for w, b in zip(weights, row) if b))
            if len(got) == n:
                break
    return tuple(sorted(got))
