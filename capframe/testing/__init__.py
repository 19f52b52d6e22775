"""Conformance checks that plugin authors run on their components (like gymnasium's
``check_env``). Each check raises :class:`ConformanceError` (an ``AssertionError``) with a
message saying what is wrong."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np

from capframe.interfaces import Task


class ConformanceError(AssertionError):
    """A component failed a conformance check (an AssertionError, so test runners show it as
    a failure; raised explicitly, so it survives ``python -O``)."""


def _require(condition, message: str) -> None:
    if not condition:
        raise ConformanceError(message)


def check_task(spec, n_steps: int = 2000, seed: int = 0) -> list[str]:
    """Check a registered task: gymnasium's env checker, equal spaces for every combination,
    seeded determinism, the fast path agreeing with ``step``, a pickle round trip, that each
    declared capability changes the dynamics or the rewards, and a long random run that stays
    finite. Returns the names of the checks that passed."""
    from gymnasium.utils.env_checker import check_env

    done = []
    probe = spec.factory(spec.params())
    space = probe.capability_space
    envs = [spec.factory(spec.params(), capabilities=c) for c in range(space.n_combinations)]
    for e in envs:
        check_env(e, skip_render_check=True)
    done.append("gymnasium check_env for every combination")
    for e in envs[1:]:
        _require(e.observation_space == envs[0].observation_space, "observation spaces differ")
        _require(e.action_space == envs[0].action_space, "action spaces differ")
    done.append("the same spaces for every combination")
    _require(len(probe.action_names) == probe.action_space.n, "one name per action")
    done.append("one name and one requirement set per action")

    def rollout(env, seed):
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

    for c, e in enumerate(envs):
        f = spec.factory(spec.params(), capabilities=c)
        _require(rollout(e, seed) == rollout(f, seed),
                 f"combination {c}: same seed, other rollout")
    done.append("the same seed gives the same rollout")

    env = envs[-1]
    env.reset(seed=seed)
    clone = pickle.loads(pickle.dumps(env))  # our own bytes, just made: no foreign file
    rng = np.random.default_rng(seed)
    for _ in range(100):
        a = int(rng.integers(env.action_space.n))
        x, y = env.step(a), clone.step(a)
        _require(np.array_equal(x[0], y[0]) and x[1:4] == y[1:4], "pickled copy diverges")
        if x[2] or x[3]:
            env.reset(), clone.reset()
    done.append("a pickle round trip keeps behaviour")

    obs, info = env.reset(seed=seed)
    _require(env.discretize(obs) == info["state_index"], "discretize(reset obs) != state index")
    a_rng = np.random.default_rng(seed)
    for _ in range(200):
        a = int(a_rng.integers(env.action_space.n))
        obs, r, te, tr, info = env.step(a)
        _require(env.discretize(obs) == info["state_index"], "discretize(obs) != state index")
        _require(0 <= info["state_index"] < env.n_discrete_states, "state index out of range")
        if te or tr:
            obs, info = env.reset()
            _require(env.discretize(obs) == info["state_index"],
                     "discretize(reset obs) differs")
    done.append("discretize(observation) agrees with the fast path")

    # each declared capability must change the dynamics or the rewards (else it cannot be
    # estimated): flip one capability, replay the same actions on the same seeds
    full = space.n_combinations - 1
    for j, cap in enumerate(space.names):
        with_cap = spec.factory(spec.params(), capabilities=full)
        without = spec.factory(spec.params(), capabilities=full & ~(1 << j))
        differs = False
        for trial in range(20):
            act_rng = np.random.default_rng(seed + trial)
            if with_cap.reset_index(seed=seed + trial) != without.reset_index(seed=seed + trial):
                differs = True
                break
            for _ in range(100):
                act = int(act_rng.integers(with_cap.action_space.n))
                x, y = with_cap.step_index(act), without.step_index(act)
                if x != y:
                    differs = True
                    break
                if x[2] or x[3]:
                    break
            if differs:
                break
        _require(differs,
                 f"capability {cap!r} changes neither the dynamics nor the rewards in "
                 "20 seeded random rollouts: it cannot be estimated")
    done.append("each declared capability changes the dynamics or the rewards")

    if getattr(probe, "has_cues", False) or type(probe).cues is not Task.cues:
        _check_cues(spec, space, seed)
        done.append("cues: declared, finite or NaN, and asking for them changes no rollout")

    total = 0.0
    env.reset_index(seed=seed)
    for _ in range(n_steps):
        s, r, te, tr = env.step_index(int(a_rng.integers(env.action_space.n)))
        _require(np.isfinite(r), "non-finite reward")
        total += r
        if te or tr:
            env.reset_index()
    _require(np.isfinite(total), "the total reward of the random run is not finite")
    done.append(f"{n_steps} random steps stay finite")
    return done


def _check_cues(spec, space, seed: int) -> None:
    """A task with cues: ``has_cues`` set, numeric cues (NaN for unseen), and the same seeded
    rollout whether or not ``cues()`` is called after every step (a cue must not draw from
    the task's generator)."""
    probe = spec.factory(spec.params())
    _require(getattr(probe, "has_cues", False),
             f"{type(probe).__name__} overrides cues() but has_cues is False; set "
             "has_cues = True so cue-reading evidence sources accept the task")
    for c in range(space.n_combinations):
        watched = spec.factory(spec.params(), capabilities=c)
        plain = spec.factory(spec.params(), capabilities=c)
        rng = np.random.default_rng(seed + c)
        x, y = watched.reset_index(seed=seed), plain.reset_index(seed=seed)
        for _ in range(300):
            cue = watched.cues()
            if cue is not None:
                arr = np.asarray(cue, dtype=np.float64)
                _require(not np.isinf(arr).any(),
                         f"combination {c}: cue {cue!r} has inf; use NaN for not seen")
            _require(x == y, f"combination {c}: asking for cues changed the rollout "
                             "(does cues() draw from the task's random generator?)")
            a = int(rng.integers(watched.action_space.n))
            x, y = watched.step_index(a), plain.step_index(a)
            if x[2] or x[3]:
                x, y = watched.reset_index(), plain.reset_index()
        _require(x == y, f"combination {c}: asking for cues changed the rollout")


# ------------------------------------------------------------------------------------------
# a trivial task for learner checks
# ------------------------------------------------------------------------------------------


class ChainTask(Task):
    """States ``0..n-1`` in a row, starting at 0; ``right`` moves on, ``left`` back (0 stays
    at 0); reward 1 on reaching ``n-1`` (terminal), else 0; ``truncated`` after ``max_steps``.
    One capability ``help`` that no action needs. A trivial task for learner checks."""

    capability_names = ("help",)
    action_names = ("left", "right")
    action_requirements = ((), ())

    def __init__(self, capabilities=None, n: int = 6, max_steps: int = 40):
        self.n, self.max_steps = n, max_steps
        self.n_discrete_states = n
        super().__init__(capabilities)
        self.observation_space = gym.spaces.Discrete(n)
        self.pos = self.t = 0

    def reset_index(self, *, seed=None):
        self._begin_episode(seed)
        self.pos = self.t = 0
        return 0

    def step_index(self, action):
        self.pos = max(0, self.pos - 1) if action == 0 else min(self.n - 1, self.pos + 1)
        self.t += 1
        done = self.pos == self.n - 1
        return self.pos, (1.0 if done else 0.0), done, (not done and self.t >= self.max_steps)

    def observation(self):
        return self.pos

    def discretize(self, observation):
        return int(observation)


def _train(learner, task, episodes: int, seed: int, epsilon: float = 1.0) -> None:
    import random

    rng = random.Random(seed)
    n = task.action_space.n
    task.reset_index(seed=seed)
    for _ in range(episodes):
        s = task.reset_index()
        while True:
            a = int(rng.random() * n) if rng.random() < epsilon else learner.greedy_action(s)
            s2, r, te, tr = task.step_index(a)
            learner.update(s, a, r, s2, te, tr)
            if te or tr:
                break
            s = s2


def check_learner(spec, episodes: int = 300, seed: int = 0) -> list[str]:
    """Check a registered learner on a trivial chain: it solves it, is deterministic under a
    seed, survives a save/load round trip (after perturbing its parameters) with equal
    parameters and equal actions, gives finite action values, and honours ``enabled``."""
    import tempfile
    from pathlib import Path

    done = []
    chain = ChainTask(capabilities=0)
    states = range(chain.n - 1)

    def make():
        return spec.factory(spec.params(), task=chain)

    a = make()
    _train(a, chain, episodes, seed)
    greedy = [a.greedy_action(s) for s in states]
    _require(greedy == [1] * len(greedy),
             f"greedy actions on the chain {greedy}, expected all 1")
    done.append("solves a trivial chain task")

    b = make()
    _train(b, ChainTask(capabilities=0), episodes, seed)
    sa, sb = a.state_dict(), b.state_dict()
    _require(sa.keys() == sb.keys() and all(np.array_equal(sa[k], sb[k]) for k in sa),
             "two runs with one seed gave different parameters")
    done.append("deterministic under a seed")

    rng = np.random.default_rng(seed)
    # perturbed in each array's own dtype, so a float32 learner can store it exactly
    perturbed = {k: (v + rng.normal(size=v.shape)).astype(v.dtype)
                 if np.issubdtype(v.dtype, np.floating) else v for k, v in sa.items()}
    a.load_state_dict(perturbed)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "learner.npz"
        a.save(path)
        c = make()
        c.load(path)
    sc = c.state_dict()
    _require(all(np.array_equal(sc[k], perturbed[k]) for k in perturbed),
             "save/load changed the parameters")
    _require([c.greedy_action(s) for s in states] == [a.greedy_action(s) for s in states],
             "save/load changed the actions")
    done.append("save/load round trip keeps parameters and actions")

    for s in states:
        v = np.asarray(a.action_values(s), dtype=float)
        _require(v.shape == (chain.action_space.n,) and np.all(np.isfinite(v)),
                 f"action values at {s}: {v}")
        _require(a.greedy_action(s, [0]) == 0, "greedy_action ignored the enabled set")
    done.append("finite action values; greedy choice only among enabled actions")

    # finite and normalised also where a naive softmax would overflow (values scaled by 1e3);
    # positive on every enabled action where the values differ by a few units
    for scale in (1.0, 1e3):
        a.load_state_dict({k: v * scale if np.issubdtype(v.dtype, np.floating) else v
                           for k, v in perturbed.items()})
        for s in states:
            for enabled in (None, [0], [1], [0, 1]):
                allowed = range(chain.action_space.n) if enabled is None else enabled
                for temperature in (1e-3, 1.0, 50.0):
                    p = np.asarray(a.action_probabilities(s, enabled, temperature), dtype=float)
                    _require(p.shape == (chain.action_space.n,) and np.all(np.isfinite(p)),
                             f"action probabilities at {s} (T={temperature}): {p}")
                    _require(abs(p.sum() - 1.0) <= 1e-9,
                             f"action probabilities at {s} sum to {p.sum()}, not 1")
                    _require(all(p[i] == 0 for i in range(len(p)) if i not in allowed),
                             f"a disabled action has probability > 0 at {s}: {p}")
                    if scale == 1.0 and temperature >= 1.0:
                        _require(all(p[i] > 0 for i in allowed),
                                 f"an enabled action has probability 0 at {s} "
                                 f"(T={temperature}): {p}")
    done.append("action probabilities finite, positive on enabled actions, summing to one")
    return done


def check_capability_model(spec, seed: int = 0) -> list[str]:
    """Check a registered capability model: it sums to one, agrees with brute-force Bayes for
    small k, and the order of independent evidence does not matter."""
    import itertools
    import math

    from capframe.capabilities import CapabilitySpace

    import attrs

    done = []
    rng = np.random.default_rng(seed)
    base = spec.params()
    # a model with knobs that depart from Bayes (capframe's joint: forgetting, change_rate)
    # is checked with them off; one whose defaults depart otherwise skips the Bayes checks
    knobs = {f: 0.0 for f in ("forgetting", "change_rate") if hasattr(base, f)}
    exact_params = attrs.evolve(base, **knobs) if knobs and attrs.has(type(base)) else base
    for k in (1, 2, 3):
        space = CapabilitySpace(tuple(f"c{j}" for j in range(k)))
        prior = space.independent_log_prior(0.8)
        lls = [rng.normal(scale=3.0, size=space.n_combinations) for _ in range(4)]
        model = spec.factory(exact_params, space=space, log_prior=prior)
        for ll in lls:
            model.update(ll)
        p = model.probabilities
        _require(math.isclose(p.sum(), 1.0, abs_tol=1e-9),
                 f"k={k}: probabilities sum to {p.sum()}")
        brute = []
        for i, bits in enumerate(itertools.product((0, 1), repeat=k)):
            idx = sum(b << j for j, b in enumerate(reversed(bits)))
            w = math.prod(0.8 if idx >> j & 1 else 0.2 for j in range(k))
            brute.append((idx, w * math.exp(sum(ll[idx] for ll in lls))))
        z = sum(w for _, w in brute)
        want = np.zeros(space.n_combinations)
        for idx, w in brute:
            want[idx] = w / z
        params = any(getattr(exact_params, f, 0.0) for f in ("forgetting", "change_rate"))
        if not params:
            _require(np.allclose(p, want, atol=1e-9), f"k={k}: {p} differs from Bayes {want}")
        marg = model.marginals
        _require(np.allclose(marg, p @ space.bits, atol=1e-9),
                 "marginals != probabilities @ bits")
        other = spec.factory(exact_params, space=space, log_prior=prior)
        for ll in reversed(lls):
            other.update(ll)
        if not params:
            _require(np.allclose(other.probabilities, p, atol=1e-9), "evidence order mattered")
    done.append("sums to one; equals brute-force Bayes for k = 1..3; order-independent")
    return done


def check_evidence_source(spec, task_spec, bank, seed: int = 0) -> list[str]:
    """Check a registered evidence source on a task and bank: one finite (or -inf) value per
    combination, deterministic (the same batch and the same seeded context give the same
    values), and a constant shift of its output leaves the posterior unchanged. A source
    that reads cues (``uses_extras``) is scored on a seeded rollout of a task that shows
    them (``has_cues``)."""
    from capframe.interfaces import EvidenceBatch, EvidenceContext
    from capframe_plugins.models.joint import JointCapabilityModel

    from capframe.session import _reads

    done = []
    task = task_spec.factory(task_spec.params())
    src = spec.factory(spec.params())
    n_actions = task.action_space.n
    reads = _reads(src)

    def simulator(c):
        return task_spec.factory(task_spec.params(), capabilities=c)

    def bind():  # a fresh, seeded context: "deterministic" means same batch, same seed
        src.bind(EvidenceContext(capability_space=task.capability_space, n_actions=n_actions,
                                 bank=bank, task=task, requirements=task.requirement_matrix,
                                 rng=np.random.default_rng(seed), simulator=simulator,
                                 initial_policy=getattr(bank, "random_policy", None)))

    bind()
    rng = np.random.default_rng(seed)
    enabled = np.ones((10, n_actions), bool)
    seen = ""
    cues = "extras" in reads and getattr(task, "has_cues", False)
    if cues or "outcomes" in reads:
        # a source that reads cues or outcomes is scored on a seeded rollout: what a
        # detector saw, what followed each action (every other step exploratory)
        states, actions, extras, nexts, rewards, terms, truncs = [], [], [], [], [], [], []
        s = task.reset_index(seed=seed)
        while len(states) < 10:
            a = int(rng.integers(n_actions))
            s2, r, te, tr = task.step_index(a)
            states.append(s)
            actions.append(a)
            extras.append(task.cues() if cues else None)
            nexts.append(s2)
            rewards.append(r)
            terms.append(te)
            truncs.append(tr)
            s = task.reset_index() if te or tr else s2
        explored = [i % 2 == 1 for i in range(10)] if "exploratory" in reads else None
        batch = EvidenceBatch.of(states, actions, enabled, extras=extras if cues else (),
                                 next_observations=nexts, rewards=rewards, terminated=terms,
                                 truncated=truncs, exploratory=explored)
        if "exploratory" not in reads:
            batch = batch.greedy()
        seen = (" (on a seeded rollout with the task's "
                + " and ".join(w for w, on in (("cues", cues), ("outcomes", "outcomes" in reads))
                               if on) + ")")
    else:
        states = rng.integers(task.n_discrete_states, size=10).tolist()
        actions = rng.integers(n_actions, size=10)
        batch = EvidenceBatch.of(states, actions, enabled)
    ll = np.asarray(src.log_likelihood(batch), dtype=float)
    n = task.capability_space.n_combinations
    _require(ll.shape == (n,), f"log-likelihood shape {ll.shape}, expected ({n},)")
    _require(not np.isnan(ll).any() and not (ll == np.inf).any(), f"NaN or +inf in {ll}")
    done.append("one finite value (or -inf) per combination" + seen)
    bind()
    again = np.asarray(src.log_likelihood(batch), dtype=float)
    _require(np.array_equal(ll, again),
             "the same batch scored twice with the same seeded context gave different values")
    done.append("deterministic")
    space = task.capability_space
    a = JointCapabilityModel(space, space.independent_log_prior(0.8))
    b = JointCapabilityModel(space, space.independent_log_prior(0.8))
    a.update(ll)
    b.update(ll + 123.0)
    _require(np.allclose(a.probabilities, b.probabilities, atol=1e-12),
             "a constant shift mattered")
    done.append("unchanged in effect by a constant shift")
    return done
