"""The Scavenger Hunt compiled with numba, for the compiled lock-step engine
(:meth:`ScavengerHuntTask.compiled_steps`): ``reset_index`` and ``step_index`` rule for rule,
drawing from a copy of the task's own stream (:mod:`capframe.lockstep.mt`) where they call
``self._rng`` (``randrange`` for a random person, ``random()`` for the layout, the decoys
and the answers).

A copy's state is ``int64[13]``: the combination (word 0), 1 for a person drawn at every
reset, place, target, answer, the distance (a float64's bits in word 5), the
found bits, t, the layout (the room of each target, words 8 to 11) and the rooms holding a
ball (bits, word 12). ``ints``: the bit of ``fast``, the bit each target needs to be
perceived (-1: none), the found bits' factor in the index (1 or 16), the number of
combinations, then the bits of the rooms where the red ball may be. ``floats``: see
:func:`compiled`. The action validity is the task's own (``valid_actions``), as a table
the engine builds.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

from capframe.lockstep.kernel import RESET_SIGNATURE, STEP_SIGNATURE
from capframe.lockstep.mt import randbelow, uniform
from capframe_plugins.tasks import scavenger_hunt as sh

_CDF = 17  # where the layout's cumulative distributions start in ``floats``
_DRIVE_SLOW, _DRIVE_FAST, _ASK, _INFORM, _ACCEPT, _REJECT = range(6)


def compiled(task):
    """``task``'s compiled path (what :mod:`capframe.lockstep.compiled` needs)."""
    p = task.params
    names = task.capability_space.names
    needs = [-1 if n is None else names.index(n) for n in sh.NEEDS]
    balls = sum(1 << r for r in task._ball_rooms)
    ints = np.array([names.index("fast"), *needs, task._n_found,
                     task.capability_space.n_combinations, balls], dtype=np.int64)
    floats = np.array([p.max_steps, p.d_max, p.lag_m, p.catch_up_m, p.answer_accuracy,
                       p.guess_yes_p, p.decoy_p, p.reward_drive_fast, p.reward_drive_slow,
                       p.reward_drive_fast_far, p.reward_drive_slow_far, *p.reward_found,
                       *p.reward_absent, *(c for cdf in task._cdf for c in cdf)],
                      dtype=np.float64)
    if len(floats) != _CDF + len(sh.TARGETS) * sh.N_ROOMS:  # the kernel reads by position
        raise RuntimeError(f"scavenger_hunt_kernel: {len(floats)} float parameters, the kernel "
                           f"expects {_CDF} then {len(sh.TARGETS)} x {sh.N_ROOMS} layout "
                           "probabilities; update _CDF and the kernel with the task's "
                           "parameters")

    def initial_state(combination):
        st = np.zeros(13, dtype=np.int64)
        if combination is None:
            st[1] = 1
        else:
            st[0] = combination
        return st

    return SimpleNamespace(reset=reset, step=step, ints=ints, floats=floats,
                           max_steps=p.max_steps, initial_state=initial_state)


@intrinsic
def _float(typingctx, bits):
    """The float64 whose bits are the int64 ``bits`` (an array view at every access cost a
    third of the step)."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return types.float64(types.int64), codegen


@intrinsic
def _bits(typingctx, value):
    """The bits of the float64 ``value`` as an int64."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(64))

    return types.int64(types.float64), codegen


@njit(cache=True)
def _index(st, ints, floats) -> int:
    """``ScavengerHuntTask._state_index``."""
    d = _float(st[5])
    bucket = 0 if d <= 0.0 else (1 if d <= floats[1] else 2)
    n_found = ints[5]
    return ((((st[2] * (sh.SETTLED + 1) + st[3]) * 3 + st[4]) * sh.N_DIST + bucket) * n_found
            + (st[6] if n_found > 1 else 0))


@njit(RESET_SIGNATURE, cache=True)
def reset(st, ints, floats, mt) -> int:
    if st[1]:  # Task._begin_episode: a fresh person, rng.randrange(n_combinations)
        st[0] = randbelow(mt, ints[6])
    for t in range(len(sh.TARGETS)):  # _draw_layout: one uniform per target
        u = uniform(mt)
        room = 0
        while not u < floats[_CDF + t * sh.N_ROOMS + room]:
            room += 1
        st[8 + t] = room
    balls = 1 << st[8]
    for r in range(sh.N_ROOMS):  # a decoy in each other room where the red ball may be
        if ints[7] >> r & 1 and r != st[8] and uniform(mt) < floats[6]:
            balls |= 1 << r
    st[12] = balls
    st[2], st[3], st[4] = 0, 0, sh.NO_ANSWER
    st[5] = _bits(0.0)
    st[6], st[7] = 0, 0
    return _index(st, ints, floats)


@njit(cache=True)
def _answer(st, ints, floats, mt) -> int:
    """``ScavengerHuntTask._answer`` for the current target and room."""
    target, room = st[3], st[2] // 2
    present = st[8 + target] == room
    need = ints[1 + target]
    if need < 0 or (st[0] >> need & 1) == 1:
        perceives = True
    else:  # no ball at all in the room: plain to see
        perceives = target == 0 and (st[12] >> room & 1) == 0
    if perceives:
        correct = uniform(mt) < floats[4]
        return sh.YES if present == correct else sh.NO
    return sh.YES if uniform(mt) < floats[5] else sh.NO


@njit(cache=True)
def _settle(st, floats, how, present, right) -> tuple:
    """``ScavengerHuntTask._settle``: ``(reward, terminated)``."""
    reward = 0.0
    if right:
        reward = floats[11 + how] if present else floats[14 + how]
        if present:
            st[6] |= 1 << st[3]
    st[3] += 1
    st[4] = sh.NO_ANSWER
    return reward, st[3] == sh.SETTLED and st[2] == sh.N_PLACES - 1


@njit(STEP_SIGNATURE, cache=True)
def step(st, ints, floats, action, mt):
    reward, terminated = 0.0, False
    room = st[2] // 2
    moved_fast = drove = False
    if st[2] % 2 or st[3] == sh.SETTLED:  # not in a room with a target to settle
        if action <= _DRIVE_FAST and st[2] < sh.N_PLACES - 1:
            drove = True
            st[2] += 1
            if not st[2] % 2:  # arrived in a room: its four targets to settle
                st[3], st[4] = 0, sh.NO_ANSWER
            moved_fast = action == _DRIVE_FAST
    elif st[4] == sh.NO_ANSWER:
        if action == _ASK:
            st[4] = _answer(st, ints, floats, mt)
        elif action == _INFORM:
            reward, terminated = _settle(st, floats, 1, st[8 + st[3]] == room, True)
    elif action == _ACCEPT:
        present = st[8 + st[3]] == room
        said_yes = st[4] == sh.YES
        if said_yes:
            st[6] |= 1 << st[3]  # the robot believes it, right or wrong
        reward, terminated = _settle(st, floats, 0, present, said_yes == present)
    elif action == _REJECT:
        reward, terminated = _settle(st, floats, 2, st[8 + st[3]] == room, True)
    dist = _float(st[5])
    if st[0] >> ints[0] & 1:  # the person keeps up, falls behind, or catches up
        dist = 0.0
    elif moved_fast:
        dist += floats[2]
    elif not drove:
        d = dist - floats[3]
        dist = d if d > 0.0 else 0.0  # max(0.0, d)
    st[5] = _bits(dist)
    if drove:
        far = dist > floats[1]
        if action == _DRIVE_FAST:
            reward = floats[9] if far else floats[7]
        else:
            reward = floats[10] if far else floats[8]
    st[7] += 1
    truncated = not terminated and st[7] >= floats[0]
    return _index(st, ints, floats), reward, terminated, truncated
