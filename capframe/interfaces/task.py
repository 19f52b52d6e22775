"""The :class:`Task` interface: a gymnasium ``Env`` whose simulated person has capabilities."""

from __future__ import annotations

import abc
import random
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from capframe.capabilities import CapabilitySpace
from capframe.diagnostics import comma_hint
from capframe.errors import ConfigError, PluginDefinitionError


class Task(gym.Env, abc.ABC):
    """A collaborative task with a simulated person of known (to the simulator) capabilities.

    Contract, on top of gymnasium's ``Env`` (``reset``/``step``, ``terminated`` apart from
    ``truncated``, seeding through ``reset(seed=...)``):

    * ``capability_names``: the person's binary capabilities, in bit order (class attribute).
    * ``action_names``: one name per discrete action; ``action_space`` is ``Discrete(len)``.
    * ``action_requirements``: ``C(a)`` per action, a tuple of capability names each.
    * The person's capabilities: ``capabilities=None`` draws a fresh uniformly random
      combination at every ``reset`` (the paper's random-capability pre-training); otherwise a
      fixed combination, given as anything :meth:`CapabilitySpace.combination_index` accepts.
    * A discrete fast path for tabular learners and tight simulation loops:
      ``n_discrete_states``, :meth:`discretize` (observation -> state index), and
      :meth:`reset_index` / :meth:`step_index`, which advance the same internal state as
      ``reset``/``step`` but return the state index and skip building observation arrays.
      ``discretize(step(a)[0]) == step_index(a)[0]`` for the same random stream.
    * Randomness comes only from the generator seeded by ``reset(seed=...)`` (a
      ``random.Random`` seeded from gymnasium's ``np_random`` for per-step speed).
    * Optional state features for function approximation: :meth:`state_features` gives one
      feature vector per state index (default ``None``: learners use a one-hot code of the
      index), so that a network learner works on the same fast path as a tabular one.
    * Optional action validity: a task whose actions are not all meaningful everywhere sets
      ``has_action_validity = True`` and returns the valid actions of a state index from
      :meth:`valid_actions` (a tuple, the same object for the same set). Learners and
      exploration then choose among actions that are both valid and enabled by the
      capability mask; ``info["action_mask"]`` carries them for gymnasium users.
    * Optional cues, what an observer of the person (a camera and a detector) sees:
      :meth:`cues` returns the cue of the transition just made by ``step``/``step_index``
      (or of the ``reset``). The default is ``None``: the task shows nothing. A task that
      shows something overrides it and sets ``has_cues = True``. The convention the
      built-in ``vision`` source reads: ``k`` floats (a tuple or an array) in capability order,
      ``1.0`` where the person just *displayed* capability ``j`` (walked fast, opened the
      door), ``0.0`` where the situation called for it and they did not, ``NaN`` where this
      step shows nothing about it. Cues are behaviour, not the hidden truth: a capable person
      who slips shows ``0.0``. A task may instead return a camera frame (an array) for a
      source built around a real detector callable. Cues are asked for only when an evidence
      source reads them (``EvidenceSource.uses_extras``), at evidence steps; they reach the
      source as ``EvidenceBatch.extras``.
    * Optional model: :meth:`transition_model` gives the MDP over state indices for the
      current person, so that ``capframe.planning`` can compute exact ``Q*`` (default
      ``None``).
    """

    capability_names: ClassVar[tuple[str, ...]] = ()
    action_names: ClassVar[tuple[str, ...]] = ()
    action_requirements: ClassVar[tuple[tuple[str, ...], ...]] = ()
    n_discrete_states: int = 0
    has_action_validity: ClassVar[bool] = False
    has_cues: ClassVar[bool] = False
    has_factored_outcomes: ClassVar[bool] = False
    """True when what follows action ``a`` (next state, reward, end) depends only on the
    capabilities in ``C(a)``: persons who differ only outside ``C(a)`` fare alike with
    ``a`` (the task kit checks it). Outcome evidence then keeps one predictive per pattern
    of ``C(a)``, which the factored capability model needs at large k. False (the default,
    and the paper's tasks: a slow person lags on every move, whatever the move requires):
    the outcome may depend on every capability."""

    def __init__(self, capabilities: Any = None):
        _check_declarations(self)
        self.capability_space = CapabilitySpace(self.capability_names)
        self.requirement_matrix = self.capability_space.requirement_matrix(
            self.action_requirements
        )
        self.action_space = gym.spaces.Discrete(len(self.action_names))
        self._rng: random.Random | None = None
        self._fixed: int | None = None
        self.set_capabilities(capabilities)
        self.combination = self._fixed if self._fixed is not None else 0

    # -- capabilities ---------------------------------------------------------------------
    def set_capabilities(self, capabilities: Any) -> None:
        """Fix the person's combination (name, index, names or flags), or ``None`` for a fresh
        random one per episode. Takes effect at the next reset."""
        self._fixed = (
            None if capabilities is None else self.capability_space.combination_index(capabilities)
        )

    @property
    def random_capabilities(self) -> bool:
        """Whether each episode draws a fresh random combination."""
        return self._fixed is None

    def person_has(self, name: str) -> bool:
        """Whether the current episode's person has capability ``name``."""
        try:
            return bool(self.combination >> self.capability_names.index(name) & 1)
        except ValueError:
            raise PluginDefinitionError(_undeclared(self, name)) from None

    # -- seeding ----------------------------------------------------------------------------
    def _seed(self, seed: int | None) -> random.Random:
        if seed is not None or self._rng is None:
            gym.Env.reset(self, seed=seed)
            self._rng = random.Random(int(self.np_random.integers(0, 2**63 - 1)))
        return self._rng

    def _begin_episode(self, seed: int | None) -> random.Random:
        rng = self._seed(seed)
        if self._fixed is None:
            self.combination = rng.randrange(self.capability_space.n_combinations)
        else:
            self.combination = self._fixed
        return rng

    # -- gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        state = self.reset_index(seed=seed)
        return self.observation(), self.info(state)

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(
                f"invalid action {action!r}: valid actions are 0..{self.action_space.n - 1} "
                f"({', '.join(self.action_names)})"
            )
        state, reward, terminated, truncated = self.step_index(int(action))
        return self.observation(), reward, terminated, truncated, self.info(state)

    def info(self, state_index: int) -> dict:
        info = {"state_index": state_index, "combination": self.combination}
        if self.has_action_validity:
            mask = np.zeros(self.action_space.n, dtype=np.int8)
            mask[list(self.valid_actions(state_index))] = 1
            info["action_mask"] = mask
        return info

    def valid_actions(self, state_index: int) -> tuple[int, ...] | None:
        """The actions valid in a state (only called when ``has_action_validity``); None
        means all of them."""
        return None

    def cues(self) -> Any:
        """What an observer sees of the person at the transition just made (see the class
        docstring); ``None`` (the default): nothing."""
        return None

    def state_features(self) -> np.ndarray | None:
        """A ``(n_discrete_states, d)`` float array: row ``i`` is the input a function
        approximator (e.g. the DQN learner) sees for state index ``i``. ``None`` (the
        default) means no task-specific encoding: learners use a one-hot code of the index.
        Override with an encoding that lets values generalise between states (e.g. the
        decoded observation, or one-hot codes of its parts)."""
        return None

    def transition_model(self):
        """Optional: the task's MDP for the current person, as a
        :class:`capframe.planning.TabularModel` over the state indices (transition
        probabilities and expected rewards), for exact values by value iteration (the
        ground truth a learned bank is measured against). Default ``None``: no model.
        Only for a task with a fixed person (``capabilities`` not ``None``)."""
        return None

    def vector_steps(self, combinations):
        """Optional lock-step path: an object that steps ``len(combinations)`` copies of
        this task (with this task's parameters, copy ``i`` with the fixed person
        ``combinations[i]``) as arrays, with ``reset(rows, uniforms) -> states`` and
        ``step(rows, actions, uniforms) -> (states, rewards, terminated, truncated)``.
        ``rows`` are the copies to advance (distinct indices), ``actions`` one per row, and
        ``uniforms.take(rows_that_draw)`` gives each listed copy its next uniform: the path
        must draw, per copy, exactly where and in the order that ``reset_index`` /
        ``step_index`` call ``self._rng.random()``, so that a copy given its task's stream
        behaves as that task does (the conformance kit compares them). Default ``None``:
        no lock-step path (the engine runs this task one step at a time). See
        docs/plugins.md, "A lock-step path"."""
        return None

    # -- to implement -----------------------------------------------------------------------
    @abc.abstractmethod
    def reset_index(self, *, seed: int | None = None) -> int:
        """Start an episode; return the discrete state index. Call ``self._begin_episode(seed)``."""

    @abc.abstractmethod
    def step_index(self, action: int) -> tuple[int, float, bool, bool]:
        """Advance one step: ``(state_index, reward, terminated, truncated)``."""

    @abc.abstractmethod
    def observation(self) -> np.ndarray:
        """The current observation, an element of ``observation_space``."""

    @abc.abstractmethod
    def discretize(self, observation: np.ndarray) -> int:
        """Map an observation to a state index in ``range(n_discrete_states)``."""


def params_with_overrides(params_cls: type, params: Any, overrides: dict, where: str) -> Any:
    """``params`` (or the defaults of ``params_cls``) with the keyword ``overrides`` a
    gymnasium user passed to ``gym.make(id, key=value)``, validated like a config table:
    unknown keys and wrong types raise :class:`ConfigError` listing every problem."""
    import attrs

    from capframe.registry import attrs_problems, parse_attrs

    if not overrides:
        return params if params is not None else params_cls()
    problems = attrs_problems(params_cls, overrides, where)
    if problems:
        raise ConfigError(problems)
    base = attrs.asdict(params if params is not None else params_cls(), recurse=False)
    return parse_attrs(params_cls, {**base, **overrides}, where)


def _where(task: Task, field: str) -> str:
    cls = type(task)
    return f"{cls.__module__}.{cls.__qualname__}.{field}"


def _declaration_problems(task: Task) -> list[str]:
    names, actions, reqs = task.capability_names, task.action_names, task.action_requirements
    problems = []
    for field, value in (("capability_names", names), ("action_names", actions),
                         ("action_requirements", reqs)):
        hint = comma_hint(value)
        if hint:
            problems.append(f"{_where(task, field)}: {hint}")
    if problems:
        return problems
    if len(reqs) != len(actions):
        problems.append(
            f"{_where(task, 'action_requirements')}: {len(reqs)} entries for the "
            f"{len(actions)} actions of action_names {tuple(actions)!r}: declare one tuple "
            "per action, in the order of action_names (() for an action that needs none)")
    for a, req in enumerate(reqs):
        hint = comma_hint(req)
        if hint:
            problems.append(f"{_where(task, f'action_requirements[{a}]')}: {hint}")
            continue
        for n in req:
            if n not in names:
                problems.append(
                    f"{_where(task, f'action_requirements[{a}]')}: {n!r} is not in "
                    f"capability_names {tuple(names)!r}; declare it there or fix the name"
                    + _did_you_mean(n, names))
    if not problems and not any(len(r) == 0 for r in reqs):
        problems.append(
            f"{_where(task, 'action_requirements')}: every action requires some capability, "
            "so the mask could disable all of them; declare at least one action that "
            "requires none (a fallback the robot can always take)")
    return problems


def _check_declarations(task: Task) -> None:
    """The class declarations, each problem with the field and the likely fix (a
    :class:`PluginDefinitionError`, also a ``TypeError``)."""
    problems = _declaration_problems(task)
    if problems:
        raise PluginDefinitionError(problems)


def _did_you_mean(name, names) -> str:
    import difflib

    close = difflib.get_close_matches(str(name), [str(n) for n in names], n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _undeclared(task: Task, name) -> str:
    return (f"{_where(task, f'person_has({name!r})')}: {name!r} is not a declared "
            f"capability; capability_names = {tuple(task.capability_names)!r}: add it "
            f"there or fix the name{_did_you_mean(name, task.capability_names)}")
