"""The task kit's check of a lock-step path (:meth:`Task.vector_steps`) against the task's
own ``reset_index`` / ``step_index``."""

from __future__ import annotations

import numpy as np

from capframe.lockstep.tape import Uniforms
from capframe.testing.report import require


def check_vector_path(spec, n_steps: int = 3000, seed: int = 0, copies_per_person: int = 2
                      ) -> None:
    """Step ``copies_per_person`` copies of every person both ways, from the same seeds
    and with the same random actions; raise :class:`ConformanceError` at the first state,
    reward or flag that differs, naming the copy, its person, the state and the action."""
    probe = spec.factory(spec.params())
    space = probe.capability_space
    combos = [c for c in range(space.n_combinations) for _ in range(copies_per_person)]
    tasks = [spec.factory(spec.params(), capabilities=c) for c in combos]
    for i, task in enumerate(tasks):
        task.reset_index(seed=seed + i)
    vec = tasks[0].vector_steps(np.array(combos))
    require(vec is not None, "vector_steps returned None for fixed persons")
    u = Uniforms([t._rng for t in tasks])
    rows = np.arange(len(tasks))
    state = [t.reset_index() for t in tasks]
    got = vec.reset(rows, u)
    for i in rows.tolist():
        require(int(got[i]) == state[i],
                f"vector_steps().reset disagrees with reset_index for copy {i} (person "
                f"{space.combination_name(combos[i])!r}): reset_index gave state {state[i]}, "
                f"the lock-step path {int(got[i])}")
    a_rng = np.random.default_rng(seed)
    n_actions = probe.action_space.n
    for t in range(n_steps):
        actions = a_rng.integers(n_actions, size=len(tasks))
        ref = [task.step_index(int(a)) for task, a in zip(tasks, actions)]
        out = vec.step(rows, actions, u)
        for i, (want, *have) in enumerate(zip(ref, *out)):
            have = (int(have[0]), float(have[1]), bool(have[2]), bool(have[3]))
            if have != tuple(want):
                a = int(actions[i])
                require(False, f"vector_steps disagrees with step_index at step {t}: copy "
                        f"{i} (person {space.combination_name(combos[i])!r}) in state "
                        f"{state[i]} with action {a} ({probe.action_names[a]}): step_index "
                        f"gave (state, reward, terminated, truncated) = {tuple(want)}, the "
                        f"lock-step path {have}. The path must draw a uniform exactly "
                        "where step_index calls self._rng.random() (and step_index must "
                        "draw only with random())")
        state = [w[0] for w in ref]
        done = [i for i, w in enumerate(ref) if w[2] or w[3]]
        if done:
            again = np.array(done)
            fresh = vec.reset(again, u)
            for j, i in enumerate(done):
                state[i] = tasks[i].reset_index()
                require(int(fresh[j]) == state[i],
                        f"vector_steps().reset disagrees with reset_index after an episode "
                        f"of copy {i}: {state[i]} against {int(fresh[j])}")


def check_compiled_path(spec, n_steps: int = 3000, seed: int = 0, copies_per_person: int = 2
                        ) -> None:
    """As :func:`check_vector_path`, for the compiled path (``compiled_steps()``, numba):
    each copy stepped by its compiled ``reset``/``step`` from a copy of its task's stream,
    against ``reset_index``/``step_index``; a random person too (the reset draws it)."""
    from capframe.lockstep.mt import state_of

    probe = spec.factory(spec.params())
    space = probe.capability_space
    combos = [c for c in range(space.n_combinations) for _ in range(copies_per_person)]
    combos.append(None)
    a_rng = np.random.default_rng(seed)
    for i, combo in enumerate(combos):
        task = spec.factory(spec.params(), capabilities=combo)
        task.reset_index(seed=seed + i)
        path = task.compiled_steps()
        require(path is not None, "compiled_steps returned None")
        st, mt = path.initial_state(combo), state_of(task._rng)
        who = "a random person" if combo is None else \
            f"person {space.combination_name(combo)!r}"
        state = task.reset_index()
        got = path.reset(st, path.ints, path.floats, mt)
        require(got == state, f"compiled reset disagrees with reset_index for copy {i} "
                              f"({who}): {state} against {got}")
        for t in range(n_steps // len(combos)):
            a = int(a_rng.integers(probe.action_space.n))
            want = task.step_index(a)
            have = path.step(st, path.ints, path.floats, a, mt)
            have = (int(have[0]), float(have[1]), bool(have[2]), bool(have[3]))
            require(have == tuple(want),
                    f"the compiled step disagrees with step_index at step {t}: copy {i} "
                    f"({who}) in state {state} with action {a} ({probe.action_names[a]}): "
                    f"step_index gave {tuple(want)}, the compiled path {have}. It must "
                    "draw (capframe.lockstep.mt.uniform) exactly where step_index calls "
                    "self._rng.random()")
            state = want[0]
            if want[2] or want[3]:
                state = task.reset_index()
                got = path.reset(st, path.ints, path.floats, mt)
                require(got == state and (combo is not None or st[0] == task.combination),
                        f"compiled reset after an episode of copy {i} ({who}): {state} "
                        f"against {got}")
