"""The learner kit: :func:`check_learner` on :class:`ChainTask`."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from capframe.interfaces import Task
from capframe.testing.report import PICKLES, Kit, check_pickles, require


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
    """Q-learning on ``task`` through the loop that pre-training uses."""
    import random

    from capframe.agent import EpsilonGreedy, rollout

    task.reset_index(seed=seed)
    rollout(task, learner, episodes, explorer=EpsilonGreedy(
        random.Random(seed), lambda episode: epsilon, task.action_space.n))


def check_learner(spec, episodes: int = 300, seed: int = 0) -> list[str]:
    """Check a registered learner on a trivial chain: it solves the chain, is deterministic
    under a seed, survives a save/load round trip (after perturbing its parameters) with
    equal parameters and equal actions, gives finite action values, honours ``enabled``,
    gives normalised action probabilities, and its factory and params pickle. Every check
    runs; returns their names, or raises :class:`ConformanceError` with all of them."""
    kit = Kit(spec)
    chain = ChainTask(capabilities=0)
    states = range(chain.n - 1)
    own: dict = {}

    def make():
        return spec.factory(spec.params(), task=chain)

    kit.prerequisite("the factory builds the learner", lambda: own.update(a=make()))
    a = own["a"]

    def solves():
        _train(a, chain, episodes, seed)
        greedy = [a.greedy_action(s) for s in states]
        require(greedy == [1] * len(greedy),
                f"greedy actions on the chain {greedy}, expected all 1")

    kit.check("solves a trivial chain task", solves)
    sa = a.state_dict()

    def deterministic():
        b = make()
        _train(b, ChainTask(capabilities=0), episodes, seed)
        sb = b.state_dict()
        require(sa.keys() == sb.keys() and all(np.array_equal(sa[k], sb[k]) for k in sa),
                "two runs with one seed gave different parameters")

    kit.check("deterministic under a seed", deterministic)
    rng = np.random.default_rng(seed)
    # perturbed in each array's own dtype, so a float32 learner can store it exactly
    perturbed = {k: (v + rng.normal(size=v.shape)).astype(v.dtype)
                 if np.issubdtype(v.dtype, np.floating) else v for k, v in sa.items()}

    kit.check("save/load round trip keeps parameters and actions",
              lambda: _round_trip(a, make, states, perturbed))

    def values():
        for s in states:
            v = np.asarray(a.action_values(s), dtype=float)
            require(v.shape == (chain.action_space.n,) and np.all(np.isfinite(v)),
                    f"action values at {s}: {v}")
            require(a.greedy_action(s, [0]) == 0, "greedy_action ignored the enabled set")

    kit.check("finite action values; greedy choice only among enabled actions", values)
    kit.check("action probabilities finite, positive on enabled actions, summing to one",
              lambda: _check_probabilities(a, chain, states, perturbed))
    kit.check(PICKLES, lambda: check_pickles(spec))
    return kit.finish()


def _round_trip(a, make, states, perturbed) -> None:
    import tempfile
    from pathlib import Path

    a.load_state_dict(perturbed)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "learner.npz"
        a.save(path)
        c = make()
        c.load(path)
    sc = c.state_dict()
    require(all(np.array_equal(sc[k], perturbed[k]) for k in perturbed),
            "save/load changed the parameters")
    require([c.greedy_action(s) for s in states] == [a.greedy_action(s) for s in states],
            "save/load changed the actions")


def _check_probabilities(a, chain, states, perturbed) -> None:
    """Finite and normalised also where a naive softmax would overflow (values scaled by
    1e3); positive on every enabled action where the values differ by a few units."""
    for scale in (1.0, 1e3):
        a.load_state_dict({k: v * scale if np.issubdtype(v.dtype, np.floating) else v
                           for k, v in perturbed.items()})
        for s in states:
            for enabled in (None, [0], [1], [0, 1]):
                allowed = range(chain.action_space.n) if enabled is None else enabled
                for temperature in (1e-3, 1.0, 50.0):
                    p = np.asarray(a.action_probabilities(s, enabled, temperature), dtype=float)
                    require(p.shape == (chain.action_space.n,) and np.all(np.isfinite(p)),
                            f"action probabilities at {s} (T={temperature}): {p}")
                    require(abs(p.sum() - 1.0) <= 1e-9,
                            f"action probabilities at {s} sum to {p.sum()}, not 1")
                    require(all(p[i] == 0 for i in range(len(p)) if i not in allowed),
                            f"a disabled action has probability > 0 at {s}: {p}")
                    if scale == 1.0 and temperature >= 1.0:
                        require(all(p[i] > 0 for i in allowed),
                                f"an enabled action has probability 0 at {s} "
                                f"(T={temperature}): {p}")
