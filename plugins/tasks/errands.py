"""The ``errands`` task family: k capabilities, k a parameter (``n_capabilities``, 1 to 24).

A robot runs ``errands`` errands in a row for a person. Each errand is of one of k + m
kinds (m = ``pair_kinds``, 0 by default), drawn uniformly at each errand; kind j < k is one
the person can help with if they have capability j (walk fast to a meeting, take the
stairs, lift a box, read a label, ...); pair kind k + i (i < m) needs two capabilities, i
and (i + 1) % k, so the pair kinds chain neighbouring capabilities.

* Capabilities: the first k of :data:`CAPABILITIES`, in that order.
* Actions: ``do_it_myself`` (needs nothing: the robot does the errand alone, slowly:
  ``self_reward`` and the errand is done), ``ask_<capability>`` for each capability
  (needs that capability: the person helps with an errand of that kind: ``help_reward``;
  a person who has the capability succeeds with ``success_p`` and the errand is done,
  otherwise it stays to do), then ``ask_<cap_i>_and_<cap_(i+1)%k>`` for each pair kind i
  (needs both: the same with a person who has both). Asking for help of another kind than
  the errand's achieves nothing: ``help_reward``, the errand stays.
* So an action's outcome depends only on the capabilities it requires (``C(a)``), the
  structure a factored capability model can use; the task declares it
  (``has_factored_outcomes``) and the task kit checks it. A pair action's outcome couples
  its two capabilities (the evidence is about both at once).
* State: (errand number, kind of the current errand) -> ``number * (k + m) + kind``; all
  errands done ends the episode (``done_reward`` for the last one's step); ``max_steps``
  truncates. With m = 0 the task is exactly the one without pair kinds.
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


def _pairs(instance, attribute, value):
    k = instance.n_capabilities
    top = k if k >= 2 else 0
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= top:
        why = ("a pair kind needs two capabilities" if k < 2 else
               f"pair kind i needs capabilities i and (i + 1) % {k}")
        raise ValueError(f"pair_kinds must be an integer in 0..{top} for n_capabilities = "
                         f"{k} ({why}), got {value!r}")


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
    pair_kinds: int = attrs.field(default=0, validator=_pairs)
    """m: errand kinds needing two capabilities, 0 to k (0 when k = 1); pair kind i needs
    capabilities i and (i + 1) % k and has its own action. 0: no pair kinds."""


class ErrandsTask(Task):
    """Errands with a person who may help; see the module docstring."""

    has_factored_outcomes = True
    """Each action's outcome depends only on ``C(a)`` (the task kit checks it)."""

    def __init__(self, capabilities=None, params: ErrandsParams | None = None):
        self.params = p = params or ErrandsParams()
        k, m = p.n_capabilities, p.pair_kinds
        # the declarations depend on k and m, so they are the instance's (the class has none)
        self.capability_names = names = CAPABILITIES[:k]
        pairs = [(i, (i + 1) % k) for i in range(m)]
        self.n_kinds = k + m
        """Errand kinds: k single ones, then the m pair kinds."""
        self.action_names = ("do_it_myself",) + tuple(f"ask_{c}" for c in names) + \
            tuple(f"ask_{names[i]}_and_{names[j]}" for i, j in pairs)
        self.action_requirements = ((),) + tuple((c,) for c in names) + \
            tuple((names[i], names[j]) for i, j in pairs)
        # action a serves errand kind a - 1 (do_it_myself: every kind) and needs the
        # capabilities of the mask
        self._masks = (0,) + tuple(1 << j for j in range(k)) + \
            tuple(1 << i | 1 << j for i, j in pairs)
        self.n_discrete_states = p.errands * self.n_kinds + 1
        super().__init__(capabilities)
        self.observation_space = gym.spaces.MultiDiscrete([p.errands + 1, self.n_kinds])
        self.number, self.kind, self.t = 0, 0, 0

    def _state(self) -> int:
        if self.number >= self.params.errands:
            return self.params.errands * self.n_kinds
        return self.number * self.n_kinds + self.kind

    def reset_index(self, *, seed=None):
        rng = self._begin_episode(seed)
        self.number, self.t = 0, 0
        self.kind = rng.randrange(self.n_kinds)
        return self._state()

    def step_index(self, action):
        p, rng = self.params, self._rng
        self.t += 1
        if action == 0:
            reward, done = p.self_reward, True
        else:
            reward, mask = p.help_reward, self._masks[action]
            done = (action - 1 == self.kind and self.combination & mask == mask
                    and rng.random() < p.success_p)
        if done:
            self.number += 1
            if self.number < p.errands:
                self.kind = rng.randrange(self.n_kinds)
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
            return self.params.errands * self.n_kinds
        return number * self.n_kinds + kind

    def state_features(self):
        """Errand number (scaled) and a one-hot code of the kind (k + m kinds)."""
        p, kinds = self.params, self.n_kinds
        feats = np.zeros((self.n_discrete_states, kinds + 1), dtype=np.float32)
        for s in range(self.n_discrete_states - 1):
            feats[s, 0] = (s // kinds) / p.errands
            feats[s, 1 + s % kinds] = 1.0
        feats[-1, 0] = 1.0
        return feats

    def transition_model(self):
        """The MDP over state indices for the fixed person (time limit left out)."""
        from capframe.planning import TabularModel

        if self.random_capabilities:
            return None
        p, n, kinds = self.params, self.n_discrete_states, self.n_kinds
        n_a = len(self.action_names)
        s = np.arange(n - 1)
        number, kind = np.divmod(s, kinds)
        # the probability that the step finishes the errand: action a - 1 serves kind a - 1
        masks = np.array(self._masks, dtype=np.int64)
        capable = self.combination & masks == masks
        serves = (kind[:, None] == np.arange(-1, n_a - 1)) & capable
        ok = p.success_p * serves
        ok[:, 0] = 1.0
        probs = np.zeros((n, n_a, n))
        probs[s[:, None], np.arange(n_a), s[:, None]] = 1.0 - ok
        more = number + 1 < p.errands  # the next errand, of each kind with 1 / (k + m)
        nxt = (number[more] + 1)[:, None] * kinds + np.arange(kinds)
        probs[s[more][:, None, None], np.arange(n_a)[:, None], nxt[:, None, :]] = \
            ok[more][:, :, None] / kinds
        rewards = np.zeros((n, n_a))
        rewards[s] = np.where(np.arange(n_a) == 0, p.self_reward, p.help_reward)
        rewards[s[~more]] += ok[~more] * p.done_reward
        return TabularModel(probs, rewards, note="the time limit (max_steps) is left out")


def _factory(params: ErrandsParams, capabilities=None) -> ErrandsTask:
    return ErrandsTask(capabilities=capabilities, params=params)


SPEC = ComponentSpec(
    name="errands", kind="task", factory=_factory, params=ErrandsParams,
    gym_id="capframe/Errands-v0",
    description="k capabilities as a parameter (1-24): errands a person may help with, "
                "each action needing one capability (or two: pair_kinds)")
"""The component, with its gymnasium id (declared here only)."""
register_gym_id(SPEC)


@capframe.hookimpl
def capframe_register_tasks():
    return [SPEC]
