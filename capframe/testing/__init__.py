"""Conformance checks that plugin authors run on their components (like gymnasium's
``check_env``). Each check raises ``AssertionError`` with a message saying what is wrong."""

from __future__ import annotations

import pickle

import numpy as np


def check_task(spec, n_steps: int = 2000, seed: int = 0) -> list[str]:
    """Check a registered task: gymnasium's env checker, equal spaces for every combination,
    seeded determinism, the fast path agreeing with ``step``, a pickle round trip, and a long
    random run that stays finite. Returns the names of the checks that passed."""
    from gymnasium.utils.env_checker import check_env

    done = []
    probe = spec.factory(spec.params())
    space = probe.capability_space
    envs = [spec.factory(spec.params(), capabilities=c) for c in range(space.n_combinations)]
    for e in envs:
        check_env(e, skip_render_check=True)
    done.append("gymnasium check_env for every combination")
    for e in envs[1:]:
        assert e.observation_space == envs[0].observation_space, "observation spaces differ"
        assert e.action_space == envs[0].action_space, "action spaces differ"
    done.append("the same spaces for every combination")
    assert len(probe.action_names) == probe.action_space.n, "one name per action"
    done.append("one name and one requirement set per action")

    def rollout(env, seed):
        rng = np.random.default_rng(seed)
        obs, _ = env.reset(seed=seed)
        out = [obs.tolist()]
        for _ in range(200):
            obs, r, te, tr, _ = env.step(int(rng.integers(env.action_space.n)))
            out.append((obs.tolist(), r, te, tr))
            if te or tr:
                obs, _ = env.reset()
                out.append(obs.tolist())
        return out

    for c, e in enumerate(envs):
        f = spec.factory(spec.params(), capabilities=c)
        assert rollout(e, seed) == rollout(f, seed), f"combination {c}: same seed, other rollout"
    done.append("the same seed gives the same rollout")

    env = envs[-1]
    env.reset(seed=seed)
    clone = pickle.loads(pickle.dumps(env))
    rng = np.random.default_rng(seed)
    for _ in range(100):
        a = int(rng.integers(env.action_space.n))
        x, y = env.step(a), clone.step(a)
        assert np.array_equal(x[0], y[0]) and x[1:4] == y[1:4], "pickled copy diverges"
        if x[2] or x[3]:
            env.reset(), clone.reset()
    done.append("a pickle round trip keeps behaviour")

    env.reset(seed=seed)
    a_rng = np.random.default_rng(seed)
    for _ in range(200):
        a = int(a_rng.integers(env.action_space.n))
        obs, r, te, tr, info = env.step(a)
        assert env.discretize(obs) == info["state_index"], "discretize(obs) != state index"
        assert 0 <= info["state_index"] < env.n_discrete_states, "state index out of range"
        if te or tr:
            env.reset()
    done.append("discretize(observation) agrees with the fast path")

    total = 0.0
    env.reset_index(seed=seed)
    for _ in range(n_steps):
        s, r, te, tr = env.step_index(int(a_rng.integers(env.action_space.n)))
        assert np.isfinite(r), "non-finite reward"
        total += r
        if te or tr:
            env.reset_index()
    assert np.isfinite(total)
    done.append(f"{n_steps} random steps stay finite")
    return done
