"""Pre-training compiled (numba): one policy's epsilon-greedy Q-learning with its transition
counts (:func:`pretrain_one`), and the bank's greedy evaluation, every policy with every
person (:func:`greedy_totals`). Both take the task's compiled ``reset`` and ``step``
(:mod:`capframe.lockstep.kernel`'s signatures) as first-class functions, so one compiled
and disk-cached kernel runs every task.

The transition counts are kept in an open-addressing hash table over plain arrays (a typed
``Dict`` with tuple keys cost a third of the step on the manipulation task): the entries in
the order first seen, as the ``Dict`` kept them, so the counts come back as before.
"""

from __future__ import annotations

import numpy as np
from numba import njit, types

from capframe.lockstep.kernel import _compiled, _greedy, _uniform
from capframe.lockstep.mt import uniform

_EMPTY = -1


@njit(cache=True, inline="always")
def _slot(k1, k2, rbits, mask) -> int:
    """The first slot to probe for a key (a multiplicative mix of its three words)."""
    h = np.uint64(k1) * np.uint64(0x9E3779B97F4A7C15)
    h ^= np.uint64(k2) * np.uint64(0xC2B2AE3D27D4EB4F)
    h ^= np.uint64(rbits) * np.uint64(0x165667B19E3779F9)
    h ^= h >> np.uint64(29)
    return np.int64(h & np.uint64(mask))


@njit(cache=True)
def _grown(slots, k1s, k2s, rewards, rbits, n):
    """The table with twice the slots, every entry placed again."""
    size = slots.shape[0] * 2
    out = np.full(size, _EMPTY, np.int64)
    mask = size - 1
    for e in range(n):
        i = _slot(k1s[e], k2s[e], rbits[e], mask)
        while out[i] != _EMPTY:
            i = (i + 1) & mask
        out[i] = e
    return out


@njit(cache=True)
def _bigger(a, n):
    out = np.empty(a.shape[0] * 2, a.dtype)
    out[:n] = a[:n]
    return out


@njit(cache=True, inline="always")
def _count(tab, n, k1, k2, r, rb):
    """Count the key ``(k1, k2, rb)`` (``r``: the reward, ``rb`` its bits) in the table
    ``tab`` of ``n`` entries: ``(tab, n)``, grown where full."""
    slots, k1s, k2s, rewards, rbits, n_seen = tab
    mask = slots.shape[0] - 1
    i = _slot(k1, k2, rb, mask)
    while slots[i] != _EMPTY:
        e = slots[i]
        if k1s[e] == k1 and k2s[e] == k2 and rbits[e] == rb:
            n_seen[e] += 1
            return tab, n
        i = (i + 1) & mask
    if 2 * (n + 1) > slots.shape[0]:
        slots = _grown(slots, k1s, k2s, rewards, rbits, n)
        mask = slots.shape[0] - 1
        i = _slot(k1, k2, rb, mask)
        while slots[i] != _EMPTY:
            i = (i + 1) & mask
    if n == k1s.shape[0]:
        k1s, k2s, rewards = _bigger(k1s, n), _bigger(k2s, n), _bigger(rewards, n)
        rbits, n_seen = _bigger(rbits, n), _bigger(n_seen, n)
    slots[i] = n
    k1s[n], k2s[n], rewards[n], rbits[n], n_seen[n] = k1, k2, r, rb, 1
    return (slots, k1s, k2s, rewards, rbits, n_seen), n + 1


def pretrain_one(st, ints, floats, valid, env_mt, ag_mt, q, visits, schedule, reset, step):
    """Pre-training of one policy (:func:`capframe.agent.pretrain_policy` on a
    :class:`~capframe.outcomes.RecordingTask`): ``schedule = (episodes, epsilon_start,
    epsilon_end, alpha, gamma)``; ``q`` and ``visits`` are updated in place; every choice
    and bootstrap among the valid actions (``valid``, per state). Returns the
    transition counts as ``(keys (n, 5): c, s, a, s', terminated; rewards; counts)``, in
    the order first seen. Compiled by :func:`pretrainer`."""
    episodes, e0, e1, alpha, gamma = schedule
    n_actions = q.shape[1]
    m = 1 << 11
    tab = (np.full(2 * m, _EMPTY, np.int64), np.empty(m, np.int64), np.empty(m, np.int64),
           np.empty(m), np.empty(m, np.int64), np.empty(m, np.int64))
    n = 0
    as_float = np.zeros(1)
    as_bits = as_float.view(np.int64)  # a reward's bits, for the hash
    for ep in range(int(episodes)):
        eps = e0 + (e1 - e0) * (ep / max(1, int(episodes) - 1))
        s = reset(st, ints, floats, env_mt)
        while True:
            if uniform(ag_mt) < eps:
                a = _uniform(uniform(ag_mt), valid[s])  # int(u * n_a) where all are valid
            else:
                a = _greedy(q[s], valid[s])
            s2, r, term, trunc = step(st, ints, floats, a, env_mt)
            # the key (c, s, a, s', r, terminated); r + 0.0: -0.0 counts as 0.0, as in a dict
            as_float[0] = r + 0.0
            tab, n = _count(tab, n, (st[0] * q.shape[0] + s) * n_actions + a, s2 * 2 + term,
                            r, as_bits[0])
            if term:
                target = r
            else:
                target = r + gamma * q[s2][_greedy(q[s2], valid[s2])]
            q[s, a] += alpha * (target - q[s, a])
            visits[s] += 1
            if term or trunc:
                break
            s = s2
    _, k1s, k2s, rewards, _, n_seen = tab
    keys = np.empty((n, 5), np.int64)
    per_c = q.shape[0] * n_actions
    for e in range(n):
        keys[e, 0], rest = k1s[e] // per_c, k1s[e] % per_c
        keys[e, 1], keys[e, 2] = rest // n_actions, rest % n_actions
        keys[e, 3], keys[e, 4] = k2s[e] >> 1, k2s[e] & 1
    return keys, rewards[:n].copy(), n_seen[:n].copy()


_COUNTS = types.Tuple((types.int64[:, ::1], types.float64[::1], types.int64[::1]))


def pretrainer(args):
    """:func:`pretrain_one` compiled for ``args`` (all but ``reset`` and ``step``)."""
    return _compiled(pretrain_one, _COUNTS, args)


def greedy_totals(policy, states, mts, qs, ints, floats, valid, episodes, totals, reset,
                  step):
    """:func:`capframe.agent.greedy_return`'s sum for each pair ``i``: the greedy policy
    ``qs[policy[i]]`` (among the valid actions) with the person of ``states[i]`` for
    ``episodes`` episodes from the stream ``mts[i]`` (the task's, just seeded), every reward
    added in the order received, into ``totals[i]``. Compiled by :func:`evaluator`."""
    for i in range(len(policy)):
        q = qs[policy[i]]
        st, mt = states[i].copy(), mts[i].copy()
        total = 0.0
        for _ in range(episodes):
            s = reset(st, ints, floats, mt)
            while True:
                s, r, term, trunc = step(st, ints, floats, _greedy(q[s], valid[s]), mt)
                total += r
                if term or trunc:
                    break
        totals[i] = total


def evaluator(args):
    """:func:`greedy_totals` compiled for ``args`` (all but ``reset`` and ``step``)."""
    return _compiled(greedy_totals, types.void, args)
