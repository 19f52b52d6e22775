"""The manipulation task compiled with numba, for the compiled lock-step engine
(:meth:`ManipulationTask.compiled_steps`): ``reset_index`` and ``step_index`` rule for rule,
drawing from a copy of the task's own stream (:mod:`capframe.lockstep.mt`) where they call
``self._rng`` (``random()``, and ``shuffle`` as CPython does it with ``randrange``).

A copy's state is ``int64[19]``: the combination (word 0), has color, has swap, 1 for a
person drawn at every reset, t, the board's code, the objects outside per colour (words 6
to 9) and the board (words 10 to 18). ``ints``: ``phi``, ``phi`` as seen without color and
the state index, each over the 4**9 codes, then the bits of color and swap.
"""

from __future__ import annotations

import functools
from types import SimpleNamespace

import numpy as np
from numba import njit

from capframe.lockstep.kernel import RESET_SIGNATURE, STEP_SIGNATURE
from capframe.lockstep.mt import randbelow, uniform
from capframe_plugins.tasks import manipulation as m

N_CODES = 4 ** m.N_SLOTS
_P4 = np.array(m.P4, dtype=np.int64)
_PAIRS = np.array(m.PAIRS, dtype=np.int64)


def compiled(task):
    """``task``'s compiled path (what :mod:`capframe.lockstep.compiled` needs)."""
    names = task.capability_space.names
    ints = _ints(tuple(names))
    p = task.params
    floats = np.array([p.max_steps, p.place_reward, p.swap_reward, p.ask_reward,
                       p.no_change_penalty, p.goal_reward, p.improve_p], dtype=np.float64)

    def initial_state(combination):
        st = np.zeros(19, dtype=np.int64)
        if combination is None:
            st[3] = 1
        else:
            st[0] = combination
            st[1] = combination >> names.index("color") & 1
            st[2] = combination >> names.index("swap") & 1
        return st

    return SimpleNamespace(reset=reset, step=step, ints=ints, floats=floats,
                           max_steps=p.max_steps, initial_state=initial_state)


@functools.lru_cache(maxsize=4)
def _ints(names: tuple) -> np.ndarray:
    """The lookup tables as one array, built once: every person's task shares it (the
    kernels only read it)."""
    phi, warm, index, _, _ = m.tables()
    ints = np.concatenate([np.array(phi, np.int64), np.array(warm, np.int64),
                           np.array(index, np.int64),
                           np.array([names.index("color"), names.index("swap")], np.int64)])
    return ints


@njit(cache=True)
def _pick(mt, n) -> int:
    """``_pick``: the only option, or ``int(random() * n)``."""
    return 0 if n == 1 else int(uniform(mt) * n)


@njit(RESET_SIGNATURE, cache=True)
def reset(st, ints, floats, mt) -> int:
    if st[3]:  # a fresh person: rng.randrange(4)
        st[0] = randbelow(mt, 4)
        st[1] = st[0] >> ints[3 * N_CODES] & 1
        st[2] = st[0] >> ints[3 * N_CODES + 1] & 1
    objects = np.array([1, 1, 2, 2, 2, 2, 3, 3, 3], dtype=np.int64)
    board = np.zeros(9, dtype=np.int64)
    while True:
        empty = int(uniform(mt) * (m.MAX_EMPTY + 1))
        for i in range(8, 0, -1):  # rng.shuffle(objects)
            j = randbelow(mt, i + 1)
            objects[i], objects[j] = objects[j], objects[i]
        for i in range(9):
            board[i] = objects[i] if i < 9 - empty else 0
        for i in range(8, 0, -1):  # rng.shuffle(board)
            j = randbelow(mt, i + 1)
            board[i], board[j] = board[j], board[i]
        code = 0
        for i in range(9):
            code += board[i] * _P4[i]
        if ints[code] < 9:
            break
    st[4] = 0
    st[5] = code
    st[6], st[7], st[8], st[9] = 0, 2, 4, 3
    for i in range(9):
        st[10 + i] = board[i]
        st[6 + board[i]] -= 1
    st[6] = 0
    return ints[2 * N_CODES + code]


@njit(cache=True)
def _place(st, ints, colour, mt) -> int:
    """``place_X``: the empty slot giving the highest phi, ties at random; the new code."""
    code = st[5]
    if not st[6 + colour]:
        return code
    best = np.empty(9, np.int64)
    n, top = 0, -1
    for i in range(9):
        if st[10 + i] == 0:
            v = ints[code + colour * _P4[i]]
            if v > top:
                n, top = 0, v
            if v == top:
                best[n] = i
                n += 1
    if n == 0:
        return code
    i = best[_pick(mt, n)]
    st[10 + i] = colour
    st[6 + colour] -= 1
    return code + colour * _P4[i]


@njit(cache=True)
def _robot_swap(st, ints, x, y, mt) -> int:
    """``swap_X_Y`` by the robot: the pair giving the highest phi, ties at random."""
    code = st[5]
    bi, bj = np.empty(81, np.int64), np.empty(81, np.int64)
    n, top = 0, -1
    for i in range(9):
        if st[10 + i] != x:
            continue
        for j in range(9):
            if st[10 + j] != y:
                continue
            v = ints[code + (y - x) * (_P4[i] - _P4[j])]
            if v > top:
                n, top = 0, v
            if v == top:
                bi[n], bj[n] = i, j
                n += 1
    if n == 0:
        return code
    k = _pick(mt, n)
    i, j = bi[k], bj[k]
    st[10 + i], st[10 + j] = y, x
    return code + (y - x) * (_P4[i] - _P4[j])


@njit(cache=True)
def _person(st, ints, x, y, mt, improve_p) -> int:
    """``_person_pair`` (a person with swap): the new code, or the old one (no pair)."""
    code = st[5]
    judge = 0 if st[1] else N_CODES  # phi, or phi as seen without color
    pi, pj = np.empty(81, np.int64), np.empty(81, np.int64)
    n = 0
    for i in range(9):
        bi = st[10 + i]
        if st[1]:
            if bi != x:
                continue
            for j in range(9):
                if st[10 + j] == y:
                    pi[n], pj[n] = i, j
                    n += 1
        elif bi == 1 or bi == 2:  # warm
            for j in range(9):
                bj = st[10 + j]
                if (y == 2 and j > i and (bj == 1 or bj == 2)) or (y != 2 and bj == 3):
                    pi[n], pj[n] = i, j
                    n += 1
    if n == 0:
        return code
    now = ints[judge + code]
    groups = np.empty((3, 81), np.int64)  # best, same, worse: pair numbers
    sizes = np.zeros(3, np.int64)
    top = now
    for k in range(n):
        i, j = pi[k], pj[k]
        v = ints[judge + code + (st[10 + j] - st[10 + i]) * (_P4[i] - _P4[j])]
        if v > top:
            sizes[0], top = 0, v
            groups[0, 0] = k
            sizes[0] = 1
        elif v == top and v > now:
            groups[0, sizes[0]] = k
            sizes[0] += 1
        elif v == now:
            groups[1, sizes[1]] = k
            sizes[1] += 1
        elif v < now:
            groups[2, sizes[2]] = k
            sizes[2] += 1
    order = (0, 1, 2) if uniform(mt) < improve_p else (2, 1, 0)
    for g in order:
        if sizes[g]:
            k = groups[g, _pick(mt, sizes[g])]
            i, j = pi[k], pj[k]
            bi, bj = st[10 + i], st[10 + j]
            st[10 + i], st[10 + j] = bj, bi
            return code + (bj - bi) * (_P4[i] - _P4[j])
    return code


@njit(STEP_SIGNATURE, cache=True)
def step(st, ints, floats, action, mt):
    code = st[5]
    if action < 3:
        reward = floats[1]
        new = _place(st, ints, action + 1, mt)
    else:
        x, y = _PAIRS[(action - 3) % 3, 0], _PAIRS[(action - 3) % 3, 1]
        if action < 6:
            reward = floats[2]
            new = _robot_swap(st, ints, x, y, mt)
        else:
            reward = floats[3]
            new = _person(st, ints, x, y, mt, floats[6]) if st[2] else code
    st[5] = new
    st[4] += 1
    if new == code:
        reward += floats[4]
    terminated = ints[new] == 9
    if terminated:
        reward += floats[5]
    truncated = (not terminated) and st[4] >= floats[0]
    return ints[2 * N_CODES + new], reward, terminated, truncated
