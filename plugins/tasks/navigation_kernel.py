"""The navigation task compiled with numba, for the compiled lock-step engine
(:meth:`NavigationTask.compiled_steps`): ``reset_index`` and ``step_index`` rule for rule,
drawing from a copy of the task's own stream (:mod:`capframe.lockstep.mt`) where they call
``self._rng.random()``.

A copy's state is ``int64[8]``: the person's combination (word 0, as every compiled task
keeps it), cell, door bits, distance, t, has fast, has open, and 1 for a person drawn
afresh at every reset (pre-training's random-capability person). The tables (``ints``):
the move table ``(cell, doors, action) -> (cell, moved)`` flattened, the adjacent doors
per cell, then the bits of ``fast`` and ``open``; the parameters (``floats``): see
:func:`tables`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from capframe.lockstep.kernel import RESET_SIGNATURE, STEP_SIGNATURE
from capframe.lockstep.mt import randbelow, uniform
from capframe_plugins.tasks import navigation as nav

N_CELLS = nav.WIDTH * nav.HEIGHT
_ADJ = N_CELLS * 4 * 8 * 2  # where the adjacency table starts in ``ints``


def tables(task) -> tuple[np.ndarray, np.ndarray]:
    """``(ints, floats)`` of ``task`` (its parameters, its map)."""
    p = task.params
    moves = np.array(task._moves, dtype=np.int64).reshape(-1)
    names = task.capability_space.names
    ints = np.concatenate([moves, np.array(task._adjacent, dtype=np.int64),
                           np.array([names.index("fast"), names.index("open")], np.int64)])
    q = [s for s, _ in task._shift] + [2.0] * (3 - len(task._shift))  # 2.0: never reached
    floats = np.array([p.max_steps, p.door_open_p, p.slow_step_p, p.refuse_p, p.step_reward,
                       p.goal_reward, p.distance_penalty, task._goal, len(task._shift),
                       *q], dtype=np.float64)
    return ints, floats


def initial_state(task, combination: int | None) -> np.ndarray:
    """A copy with the fixed person ``combination`` (None: drawn at every reset)."""
    st = np.zeros(8, dtype=np.int64)
    if combination is None:
        st[7] = 1
    else:
        names = task.capability_space.names
        st[0] = combination
        st[5] = combination >> names.index("fast") & 1
        st[6] = combination >> names.index("open") & 1
    return st


@njit(cache=True)
def _person(st, ints) -> None:
    st[5] = st[0] >> ints[_ADJ + N_CELLS] & 1
    st[6] = st[0] >> ints[_ADJ + N_CELLS + 1] & 1


@njit(cache=True)
def _index(st, floats, u) -> int:
    d = st[3]
    shift = 0
    for j in range(int(floats[8])):  # the perception bands, as NavigationTask._bucket
        q = floats[9 + j]
        if u >= q:
            shift = j + 1
        elif u < 1.0 - q:
            shift = -(j + 1)
        else:
            break
    d += shift
    d = 0 if d < 0 else (2 if d > 2 else d)
    return (st[1] * 3 + d) * 4 + st[2]


@njit(RESET_SIGNATURE, cache=True)
def reset(st, ints, floats, mt) -> int:
    if st[7]:  # Task._begin_episode: a fresh person, rng.randrange(4)
        st[0] = randbelow(mt, 4)
        _person(st, ints)
    st[1] = nav.START[1] * nav.WIDTH + nav.START[0]
    first = uniform(mt) < floats[1]
    second = uniform(mt) < floats[1]
    st[2] = (1 if first else 0) | ((1 if second else 0) << 1)
    st[3] = 0
    st[4] = 0
    return _index(st, floats, uniform(mt))


@njit(STEP_SIGNATURE, cache=True)
def step(st, ints, floats, action, mt):
    reward = floats[4]
    cell, doors, dist = st[1], st[2], st[3]
    moved = 0
    if action == 8:
        closed = ints[_ADJ + cell] & ~doors
        if closed and st[6] and uniform(mt) >= floats[3]:
            doors |= closed
    else:
        at = ((cell * 4 + doors) * 8 + action) * 2
        cell, moved = ints[at], ints[at + 1]
    if st[5] and uniform(mt) >= floats[2]:
        dist = 0
    else:
        dist = dist + moved - 1
        if dist < 0:
            dist = 0
    if dist > 1:
        reward += floats[6]
        dist = 0
    t = st[4] + 1
    terminated = cell == int(floats[7])
    if terminated:
        reward += floats[5]
    truncated = (not terminated) and t >= floats[0]
    st[1], st[2], st[3], st[4] = cell, doors, dist, t
    return _index(st, floats, uniform(mt)), reward, terminated, truncated


def compiled(task):
    """``task``'s compiled path: what :mod:`capframe.lockstep.compiled` needs."""
    from types import SimpleNamespace

    ints, floats = tables(task)
    return SimpleNamespace(reset=reset, step=step, ints=ints, floats=floats,
                           max_steps=task.params.max_steps,
                           initial_state=lambda c: initial_state(task, c))
