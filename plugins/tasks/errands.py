"""The ``errands`` task family: k capabilities, k a parameter (``n_capabilities``, 1 to 24).

A robot runs ``errands`` errands in a row for a person. Each errand is of one of k kinds,
drawn uniformly at each errand; kind j is one the person can help with if they have
capability j (walk fast to a meeting, take the stairs, lift a box, read a label, ...).

* Capabilities: the first k of :data:`CAPABILITIES`, in that order.
* Actions: ``do_it_myself`` (needs nothing: the robot does the errand alone, slowly:
  ``self_reward`` and the errand is done) and ``ask_<capability>`` for each capability
  (needs that capability: the person helps with an errand of that kind: ``help_reward``;
  a person who has the capability succeeds with ``success_p`` and the errand is done,
  otherwise it stays to do. Asking for help of another kind than the errand's achieves
  nothing: ``help_reward``, the errand stays).
* So an action's outcome depends only on the capabilities it requires (``C(a)``), the
  structure a factored capability model can use; the task declares it
  (``has_factored_outcomes``) and the task kit checks it.
* State: (errand number, kind of the current errand) -> ``number * k + kind``; all errands
  done ends the episode (``done_reward`` for the last one's step); ``max_steps`` truncates.
* The MDP is known: :meth:`transition_model`.
"""

from __future__ import annotations

import attrs
import gymnasium as gym
import numpy as np

import capframe
from capframe.interfaces import Task
from capframe.plugins import register_gym_id
from capframe.registry import ComponentSpec
from capframe.validators import at_least_one, unit_interval

CAPABILITIES = ("walk_fast", "stairs", "lift", "reach_high", "grip", "colour", "hearing",
                "reading", "sight", "balance", "bend", "carry", "twist", "speech", "memory",
                "night_sight", "kneel", "push", "pull", "fine_motor", "endurance", "smell",
                "touch", "speed_reading")
"""The capability of each errand kind, in order; a task with k = ``n_capabilities`` uses the
first k."""


def _k(instance, attribute, value):
    if not isinstance(value, int) or isinstance(value, bool) or \
            not 1 <= value <= len(CAPABILITIES):
        raise ValueError(f"n_capabilities must be an integer in 1..{len(CAPABILITIES)} (the "
                         f"capabilities: {', '.join(CAPABILITIES)}), got {value!r}")


@attrs.frozen
class ErrandsParams:
    """Parameters of the errands task."""

    n_capabilities: int = attrs.field(default=4, validator=_k)
    """k: the capabilities (and errand kinds), 1 to 24 (the first k of ``CAPABILITIES``)."""
    errands: int = attrs.field(default=6, validator=at_least_one)
    """Errands per episode."""
    success_p: float = attrs.field(default=0.9, validator=unit_interval)
    """Probability that a person with the capability succeeds when asked."""
    self_reward: float = -2.0
    """Reward of ``do_it_myself`` (the errand is done, slowly)."""
    help_reward: float = -1.0
    """Reward of a step asking the person for help, whatever follows."""
    done_reward: float = 10.0
    """Added at the step that finishes the last errand."""
    max_steps: int = attrs.field(default=30, validator=at_least_one)
    """Time limit per episode."""


class ErrandsTask(Task):
    """Errands with a person who may help; see the module docstring."""

    has_factored_outcomes = True
    """Each action's outcome depends only on ``C(a)`` (the task kit checks it)."""

    def __init__(self, capabilities=None, params: ErrandsParams | None = None):
        self.params = p = params or ErrandsParams()
        # the declarations depend on k, so they are the instance's (the class has none)
        self.capability_names = CAPABILITIES[:p.n_capabilities]
        self.action_names = ("do_it_myself",) + tuple(f"ask_{c}" for c in
                                                      self.capability_names)
        self.action_requirements = ((),) + tuple((c,) for c in self.capability_names)
        self.n_discrete_states = p.errands * p.n_capabilities + 1
        super().__init__(capabilities)
        self.observation_space = gym.spaces.MultiDiscrete([p.errands + 1, p.n_capabilities])
        self.number, self.kind, self.t = 0, 0, 0

    def _state(self) -> int:
        if self.number >= self.params.errands:
            return self.params.errands * self.params.n_capabilities
        return self.number * self.params.n_capabilities + self.kind

    def reset_index(self, *, seed=None):
        rng = self._begin_episode(seed)
        self.number, self.t = 0, 0
        self.kind = rng.randrange(self.params.n_capabilities)
        return self._state()

    def step_index(self, action):
        p, rng = self.params, self._rng
        self.t += 1
        if action == 0:
            reward, done = p.self_reward, True
        else:
            reward = p.help_reward
            done = (action - 1 == self.kind and self.combination >> self.kind & 1
                    and rng.random() < p.success_p)
        if done:
            self.number += 1
            if self.number < p.errands:
                self.kind = rng.randrange(p.n_capabilities)
        terminated = self.number >= p.errands
        if terminated:
            reward += p.done_reward
        return self._state(), float(reward), terminated, not terminated and self.t >= p.max_steps

    def observation(self):
        return np.array([self.number, self.kind if self.number < self.params.errands else 0],
                        dtype=np.int64)

    def discretize(self, observation):
        number, kind = int(observation[0]), int(observation[1])
        if number >= self.params.errands:
            return self.params.errands * self.params.n_capabilities
        return number * self.params.n_capabilities + kind

    def state_features(self):
        """Errand number (scaled) and a one-hot code of the kind."""
        p = self.params
        feats = np.zeros((self.n_discrete_states, p.n_capabilities + 1), dtype=np.float32)
        for s in range(self.n_discrete_states - 1):
            feats[s, 0] = (s // p.n_capabilities) / p.errands
            feats[s, 1 + s % p.n_capabilities] = 1.0
        feats[-1, 0] = 1.0
        return feats

    def transition_model(self):
        """The MDP over state indices for the fixed person (time limit left out)."""
        from capframe.planning import TabularModel

        if self.random_capabilities:
            return None
        p, n, k = self.params, self.n_discrete_states, self.params.n_capabilities
        s = np.arange(n - 1)
        number, kind = np.divmod(s, k)
        ok = np.zeros((n - 1, k + 1))  # the probability that the step finishes the errand
        ok[:, 0] = 1.0
        ok[s, 1 + kind] = p.success_p * (self.combination >> kind & 1)
        probs = np.zeros((n, k + 1, n))
        probs[s[:, None], np.arange(k + 1), s[:, None]] = 1.0 - ok
        more = number + 1 < p.errands  # the next errand, of each kind with 1 / k
        nxt = (number[more] + 1)[:, None] * k + np.arange(k)
        probs[s[more][:, None, None], np.arange(k + 1)[:, None], nxt[:, None, :]] = \
            ok[more][:, :, None] / k
        rewards = np.zeros((n, k + 1))
        rewards[s] = np.where(np.arange(k + 1) == 0, p.self_reward, p.help_reward)
        rewards[s[~more]] += ok[~more] * p.done_reward
        return TabularModel(probs, rewards, note="the time limit (max_steps) is left out")


def _factory(params: ErrandsParams, capabilities=None) -> ErrandsTask:
    return ErrandsTask(capabilities=capabilities, params=params)


SPEC = ComponentSpec(
    name="errands", kind="task", factory=_factory, params=ErrandsParams,
    gym_id="capframe/Errands-v0",
    description="k capabilities as a parameter (1-24): errands a person may help with, "
                "each action needing one capability")
"""The component, with its gymnasium id (declared here only)."""
register_gym_id(SPEC)


@capframe.hookimpl
def capframe_register_tasks():
    return [SPEC]
