"""The :class:`EvidenceSource` interface and the batch it scores."""

from __future__ import annotations

import abc
from collections.abc import Sequence
from typing import Any

import attrs
import numpy as np


READS = ("outcomes", "exploratory", "extras")
"""What a source may declare in :attr:`EvidenceSource.reads`."""


@attrs.frozen(eq=False)
class EvidenceBatch:
    """The steps since the last update, with what was enabled and, where a source reads
    them, what followed.

    By default (the paper's Alg. 1) a batch holds ``l`` non-exploratory state-action pairs.
    When a source of the session declares ``"exploratory"`` in :attr:`EvidenceSource.reads`,
    the session collects every step and completes a batch after ``l`` steps; each source
    still sees only what it reads: a source that does not read ``"exploratory"`` gets
    :meth:`greedy`, the non-exploratory pairs alone.

    Build one with :meth:`of` (which converts and checks); the session builds them directly.
    """

    observations: Sequence
    """The states in which the actions were chosen (state indices or observations)."""
    actions: np.ndarray
    """The chosen actions (int array)."""
    enabled: np.ndarray
    """``(l, n_actions)`` bool: the actions enabled when each choice was made."""
    step: int = 0
    """Evidence pairs (non-exploratory) used before this batch (the x-axis of the paper's
    Fig. 5)."""
    extras: Sequence = ()
    """Per-pair extra observations a source may use: with a source that reads ``"extras"``
    (or sets ``uses_extras``), the task's :meth:`~capframe.interfaces.Task.cues` of the
    transition that followed each action (``None`` where nothing was seen)."""
    next_observations: Sequence = ()
    """With a source that reads ``"outcomes"``: the state each action led to (empty
    otherwise)."""
    rewards: np.ndarray | None = None
    """With ``"outcomes"``: the reward of each step (float array)."""
    terminated: np.ndarray | None = None
    """With ``"outcomes"``: whether each step ended the episode (bool array)."""
    truncated: np.ndarray | None = None
    """With ``"outcomes"``: whether a time limit cut the episode after each step."""
    exploratory: np.ndarray | None = None
    """Bool per step: chosen by exploration (random, advice or a probe of a masked action),
    not by the learner's greedy choice. ``None``: every step is non-exploratory."""
    marginals: np.ndarray | None = None
    """The belief the batch is scored against: ``P(c_j = 1)`` for each capability before
    this batch's update (read-only; a :class:`~capframe.Session` sets it). For a source
    that scores the hypotheses near the current estimate only (the policy source's
    ``combinations = "local"``). ``None`` in a batch built by hand without it."""

    @classmethod
    def of(cls, observations, actions, enabled, step: int = 0, extras=(), *,
           next_observations=(), rewards=None, terminated=None, truncated=None,
           exploratory=None, marginals=None) -> "EvidenceBatch":
        actions = np.asarray(actions, dtype=np.intp)
        enabled = np.asarray(enabled, dtype=bool)
        n = len(actions)
        if actions.ndim != 1 or enabled.ndim != 2 or len(enabled) != n or \
                len(observations) != n:
            raise ValueError(
                f"an evidence batch needs l observations, l actions and an (l, n_actions) "
                f"mask; got {len(observations)}, {actions.shape}, {enabled.shape}")
        arrays = {}
        for name, value, dtype in (("rewards", rewards, np.float64),
                                   ("terminated", terminated, bool),
                                   ("truncated", truncated, bool),
                                   ("exploratory", exploratory, bool)):
            if value is not None:
                value = np.asarray(value, dtype=dtype)
                if value.shape != (n,):
                    raise ValueError(f"an evidence batch of {n} steps needs {n} {name}, "
                                     f"got shape {value.shape}")
            arrays[name] = value
        if len(next_observations) not in (0, n):
            raise ValueError(f"an evidence batch of {n} steps needs {n} next observations "
                             f"(or none), got {len(next_observations)}")
        if marginals is not None:
            marginals = np.asarray(marginals, dtype=np.float64)
        return cls(tuple(observations), actions, enabled, int(step), tuple(extras),
                   tuple(next_observations), **arrays, marginals=marginals)

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def has_outcomes(self) -> bool:
        return len(self.next_observations) == len(self.actions) and self.rewards is not None

    def greedy(self) -> "EvidenceBatch":
        """The non-exploratory pairs alone (Alg. 1): ``self`` when there is no exploratory
        step."""
        if self.exploratory is None or not self.exploratory.any():
            return self
        return self.subset(np.flatnonzero(~self.exploratory))

    def subset(self, rows) -> "EvidenceBatch":
        """The steps ``rows`` (indices, in order) of this batch."""
        keep = np.asarray(rows, dtype=np.intp)
        n = len(self.actions)

        def pick(seq):
            return tuple(seq[i] for i in keep.tolist()) if len(seq) == n else seq

        def pick_array(arr):
            return None if arr is None else arr[keep]

        return EvidenceBatch(pick(self.observations), self.actions[keep], self.enabled[keep],
                             self.step, pick(self.extras), pick(self.next_observations),
                             pick_array(self.rewards), pick_array(self.terminated),
                             pick_array(self.truncated), pick_array(self.exploratory),
                             self.marginals)


@attrs.frozen
class EvidenceContext:
    """What a source is bound to before scoring: the task's spaces and the policy bank."""

    capability_space: Any
    """The :class:`~capframe.capabilities.CapabilitySpace`."""
    n_actions: int
    bank: Any = None
    """The :class:`~capframe.bank.PolicyBank`, when one exists."""
    task: Any = None
    requirements: Any = None
    """``(n_actions, k)`` bool matrix of each action's required capabilities ``C(a)``."""
    rng: Any = None
    """A private ``numpy.random.Generator`` for sources that simulate noise (a simulated
    detector); the experiment seeds one per trial, combination and agent, the evidence kit
    one from its seed. ``None`` in a session built without one: such a source then seeds
    its own from its parameters. Never draw from the global ``numpy.random``."""
    initial_policy: Any = None
    """The :class:`~capframe.interfaces.Learner` the online learner started from (a copy,
    never updated), for sources that tell learned choices from inherited ones. ``None``
    when the caller gives none."""
    simulator: Any = None
    """``simulator(combination) -> Task``: a fresh task whose simulated person has that
    combination, with the task's parameters as pre-training used them (not the online
    person's, which the robot does not know). How a source reads a hypothetical person
    (``simulator(c).person_has(name)``, ``.transition_model()``, or a rollout seeded from
    :attr:`rng`); the online ``task``'s own person is the hidden truth. Set by the
    experiment and the evidence kit; ``None`` in a session built without one: a source that
    needs it then uses ``task``'s class and parameters."""
    factored: bool = False
    """Whether the session's capability model takes factors
    (:meth:`EvidenceSource.log_likelihood_factors`): a source that has them then builds what
    they need (tables per pattern of ``C(a)``) and never enumerates the ``2**k``
    combinations."""


class EvidenceSource(abc.ABC):
    """Returns ``L[i] = log P(evidence | combination i)`` up to an additive constant.

    Sources add up in log space; a source never normalises across sources. Values must be
    finite or ``-inf`` (ruled out); NaN and ``+inf`` are refused by the session.
    """

    name: str = "evidence"
    reads: frozenset[str] = frozenset()
    """What the source reads beyond states, actions and masks (a subset of :data:`READS`);
    the loop pays for nothing no source reads:

    * ``"outcomes"``: ``batch.next_observations``, ``rewards``, ``terminated``,
      ``truncated`` (what followed each action);
    * ``"exploratory"``: the exploratory steps too (``batch.exploratory`` tells them apart).
      Without it the source sees only the non-exploratory pairs, as in the paper's Alg. 1;
    * ``"extras"``: ``batch.extras``, the task's cues (the same as ``uses_extras``).
    """
    uses_extras: bool = False
    """Set True when the source reads ``batch.extras`` (equivalent to ``"extras"`` in
    :attr:`reads`): only then does the agent ask the task for its cues at every evidence
    step (the default path stays free of that cost)."""

    def bind(self, context: EvidenceContext) -> None:
        """Receive the spaces and bank before the first batch."""
        self.context = context

    @abc.abstractmethod
    def log_likelihood(self, batch: EvidenceBatch) -> np.ndarray:
        """A float vector of length ``2**k``."""

    def log_likelihood_factors(self, batch: EvidenceBatch) -> list:
        """Optional: the same evidence as factors, a list of ``(scope, table)`` pairs, each
        table ``2**len(scope)`` log-likelihoods over the patterns of the capabilities in
        ``scope`` (:mod:`capframe.factors`). A source that overrides this is asked for it
        when the session's capability model is factored (``context.factored``), and works
        at any ``k``; one that does not gives its dense vector, as one factor over every
        capability (at most ``k = 20``)."""
        raise NotImplementedError
