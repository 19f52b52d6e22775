"""The task kit: :func:`check_task`."""

from __future__ import annotations

import pickle

import numpy as np

from capframe.interfaces import Task
from capframe.testing.report import Kit, check_pickles, no_global_random, require
from capframe.lockstep.compiled import available as compiled_available
from capframe.testing.requirements_kit import check_requirements
from capframe.testing.vector_kit import check_compiled_path, check_vector_path


def _in_range(env, s, after: str) -> None:
    n = env.n_discrete_states
    require(isinstance(s, (int, np.integer)) and 0 <= s < n,
            f"state index {s!r} after {after} is outside range(0, {n}), the range "
            f"n_discrete_states = {n} declares: n_discrete_states must count every index "
            "reset_index or step_index can return, terminal states included"
            + (f" (at least {s + 1} here)" if isinstance(s, (int, np.integer)) and s >= n
               else ""))


EXHAUSTIVE_COMBINATIONS = 64
"""Up to this many combinations (k <= 6) the kit checks every person; beyond, a seeded
sample (:func:`kit_combinations`)."""


def check_task(spec, n_steps: int = 2000, seed: int = 0) -> list[str]:
    """Check a registered task: gymnasium's env checker, equal spaces for every combination
    (a seeded sample of them beyond :data:`EXHAUSTIVE_COMBINATIONS`), seeded determinism
    without the global random generators, a picklable factory, params and task (a pickle
    round trip keeps behaviour), the fast path agreeing with ``step`` and staying in
    ``range(n_discrete_states)``, that each declared capability changes the dynamics or the
    rewards, for a task declaring ``has_factored_outcomes`` that each action's outcome
    depends only on ``C(a)``, and a long random run that stays finite. Every check runs;
    returns the names of the checks, or raises :class:`ConformanceError` with all of them,
    passed and failed."""
    kit = Kit(spec)
    built: dict = {}
    kit.prerequisite("the factory builds the task for every combination",
                     lambda: built.update(_build(spec, seed)))
    probe, envs, combos = built["probe"], built["envs"], built["combinations"]
    env = envs[-1]
    a_rng = np.random.default_rng(seed)  # one stream: the fast-path run, then the long run
    checks = [
        ("gymnasium check_env for every combination", lambda: _env_checker(envs)),
        ("the same spaces for every combination", lambda: _same_spaces(envs)),
        ("one name and one requirement set per action",
         lambda: require(len(probe.action_names) == probe.action_space.n,
                         "one name per action")),
        ("the same seed gives the same rollout",
         lambda: _determinism(spec, combos, envs, seed)),
        ("factory, params and task pickle; a round trip keeps behaviour",
         lambda: _round_trip(spec, env, seed)),
        ("discretize(observation) agrees with the fast path",
         lambda: _fast_path(env, a_rng, seed)),
        ("each declared capability changes the dynamics or the rewards",
         lambda: _each_capability_matters(spec, probe.capability_space, seed)),
    ]
    if getattr(probe, "has_cues", False) or type(probe).cues is not Task.cues:
        checks.append(("cues: declared, finite or NaN, and asking for them changes no rollout",
                       lambda: _check_cues(spec, combos, seed)))
    if getattr(probe, "has_factored_outcomes", False):
        checks.append(("each action's outcome depends only on the capabilities it requires",
                       lambda: check_requirements(spec, seed=seed)))
    if probe.vector_steps([0]) is not None or compiled_available(probe):
        checks.append(("the lock-step paths agree with step_index",
                       lambda: _lock_step_paths(spec, probe, seed)))
    checks.append((f"{n_steps} random steps stay finite and in range",
                   lambda: _long_run(env, a_rng, n_steps, seed)))
    for name, fn in checks:
        kit.check(name, fn)
    return kit.finish()


def _lock_step_paths(spec, probe, seed: int) -> None:
    """The numpy lock-step path and, with numba, the compiled one, against step_index."""
    if probe.vector_steps([0]) is not None:
        check_vector_path(spec, seed=seed)
    if compiled_available(probe):
        check_compiled_path(spec, seed=seed)


def kit_combinations(space, seed: int = 0) -> list[int]:
    """The persons the kit builds one by one: every combination up to
    :data:`EXHAUSTIVE_COMBINATIONS`; beyond, none, all, each capability alone, each one
    missing from all, and as many again (at least :data:`EXHAUSTIVE_COMBINATIONS` in all)
    drawn with a generator seeded by ``seed``."""
    n, k = space.n_combinations, space.k
    if n <= EXHAUSTIVE_COMBINATIONS:
        return list(range(n))
    full = n - 1
    picks = {0, full} | {1 << j for j in range(k)} | {full ^ (1 << j) for j in range(k)}
    rng = np.random.default_rng(seed)
    target = max(2 * len(picks), EXHAUSTIVE_COMBINATIONS)
    while len(picks) < target:
        picks.add(int(rng.integers(n)))
    return sorted(picks)


def _build(spec, seed: int = 0) -> dict:
    probe = spec.factory(spec.params())
    combos = kit_combinations(probe.capability_space, seed)
    return {"probe": probe, "combinations": combos,
            "envs": [spec.factory(spec.params(), capabilities=c) for c in combos]}


def _env_checker(envs) -> None:
    from gymnasium.utils.env_checker import check_env

    for e in envs:
        check_env(e, skip_render_check=True)


def _same_spaces(envs) -> None:
    for e in envs[1:]:
        require(e.observation_space == envs[0].observation_space, "observation spaces differ")
        require(e.action_space == envs[0].action_space, "action spaces differ")


def _rollout(env, seed: int) -> list:
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out = [np.asarray(obs).tolist()]
    for _ in range(200):
        obs, r, te, tr, _ = env.step(int(rng.integers(env.action_space.n)))
        out.append((np.asarray(obs).tolist(), r, te, tr))
        if te or tr:
            obs, _ = env.reset()
            out.append(np.asarray(obs).tolist())
    return out


def _determinism(spec, combos, envs, seed: int) -> None:
    with no_global_random(f"task {spec.name!r}",
                          "the task's own generator, self._rng (see Task._begin_episode)"):
        for c, e in zip(combos, envs):
            f = spec.factory(spec.params(), capabilities=c)
            require(_rollout(e, seed) == _rollout(f, seed),
                    f"combination {c}: same seed, other rollout")


def _round_trip(spec, env, seed: int) -> None:
    check_pickles(spec)
    env.reset(seed=seed)
    clone = pickle.loads(pickle.dumps(env))  # our own bytes, just made: no foreign file
    rng = np.random.default_rng(seed)
    for _ in range(100):
        a = int(rng.integers(env.action_space.n))
        x, y = env.step(a), clone.step(a)
        require(np.array_equal(x[0], y[0]) and x[1:4] == y[1:4], "pickled copy diverges")
        if x[2] or x[3]:
            env.reset(), clone.reset()


def _fast_path(env, a_rng, seed: int) -> None:
    obs, info = env.reset(seed=seed)
    require(env.discretize(obs) == info["state_index"], "discretize(reset obs) != state index")
    _in_range(env, info["state_index"], "reset")
    for _ in range(200):
        a = int(a_rng.integers(env.action_space.n))
        obs, r, te, tr, info = env.step(a)
        require(env.discretize(obs) == info["state_index"], "discretize(obs) != state index")
        _in_range(env, info["state_index"], f"step({a})")
        if te or tr:
            obs, info = env.reset()
            require(env.discretize(obs) == info["state_index"],
                    "discretize(reset obs) differs")


def _long_run(env, a_rng, n_steps: int, seed: int) -> None:
    total = 0.0
    env.reset_index(seed=seed)
    for _ in range(n_steps):
        a = int(a_rng.integers(env.action_space.n))
        s, r, te, tr = env.step_index(a)
        require(np.isfinite(r), "non-finite reward")
        _in_range(env, s, f"step_index({a})")
        total += r
        if te or tr:
            env.reset_index()
    require(np.isfinite(total), "the total reward of the random run is not finite")


def _each_capability_matters(spec, space, seed: int) -> None:
    """Each declared capability must change the dynamics or the rewards (else it cannot be
    estimated): flip one capability, replay the same actions on the same seeds."""
    full = space.n_combinations - 1
    for j, cap in enumerate(space.names):
        with_cap = spec.factory(spec.params(), capabilities=full)
        without = spec.factory(spec.params(), capabilities=full & ~(1 << j))
        same = _same_rollouts(with_cap, without, seed)
        require(same is None,
                f"capability {cap!r} changes neither the dynamics nor the rewards in "
                f"{same and same[0]} seeded random rollouts ({same and same[1]} steps): it "
                "cannot be estimated")


def _same_rollouts(with_cap, without, seed: int) -> tuple[int, int] | None:
    """None at the first difference; ``(rollouts, steps)`` if there is none: at least 20
    rollouts of up to 100 steps and ``max(2000, 20 * n_actions**2)`` steps in all (with
    many actions, the one that shows a capability is rarely drawn)."""
    budget, steps, trial = max(2000, 20 * with_cap.action_space.n ** 2), 0, 0
    while trial < 20 or steps < budget:
        act_rng = np.random.default_rng(seed + trial)
        if with_cap.reset_index(seed=seed + trial) != without.reset_index(seed=seed + trial):
            return None
        trial += 1
        for _ in range(100):
            act = int(act_rng.integers(with_cap.action_space.n))
            x, y = with_cap.step_index(act), without.step_index(act)
            steps += 1
            if x != y:
                return None
            if x[2] or x[3]:
                break
    return trial, steps


def _check_cues(spec, combos, seed: int) -> None:
    """A task with cues: ``has_cues`` set, numeric cues (NaN for unseen), and the same seeded
    rollout whether or not ``cues()`` is called after every step (a cue must not draw from
    the task's generator)."""
    probe = spec.factory(spec.params())
    require(getattr(probe, "has_cues", False),
            f"{type(probe).__name__} overrides cues() but has_cues is False; set "
            "has_cues = True so cue-reading evidence sources accept the task")
    for c in combos:
        watched = spec.factory(spec.params(), capabilities=c)
        plain = spec.factory(spec.params(), capabilities=c)
        rng = np.random.default_rng(seed + c)
        x, y = watched.reset_index(seed=seed), plain.reset_index(seed=seed)
        for _ in range(300):
            cue = watched.cues()
            if cue is not None:
                arr = np.asarray(cue, dtype=np.float64)
                require(not np.isinf(arr).any(),
                        f"combination {c}: cue {cue!r} has inf; use NaN for not seen")
            require(x == y, f"combination {c}: asking for cues changed the rollout "
                            "(does cues() draw from the task's random generator?)")
            a = int(rng.integers(watched.action_space.n))
            x, y = watched.step_index(a), plain.step_index(a)
            if x[2] or x[3]:
                x, y = watched.reset_index(), plain.reset_index()
        require(x == y, f"combination {c}: asking for cues changed the rollout")
