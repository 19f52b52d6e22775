"""The :class:`EvidenceSource` interface and the batch it scores."""

from __future__ import annotations

import abc
from collections.abc import Sequence
from typing import Any

import attrs
import numpy as np


@attrs.frozen(eq=False)
class EvidenceBatch:
    """``l`` non-exploratory state-action pairs (paper Alg. 1), with what was enabled.

    Build one with :meth:`of` (which converts and checks); the session builds them directly.
    """

    observations: Sequence
    """The states in which the actions were chosen (state indices or observations)."""
    actions: np.ndarray
    """The chosen actions (int array)."""
    enabled: np.ndarray
    """``(l, n_actions)`` bool: the actions enabled when each choice was made."""
    step: int = 0
    """Evidence pairs used before this batch (the x-axis of the paper's Fig. 5)."""
    extras: Sequence = ()
    """Per-pair extra observations a source may use: with a source that sets
    ``uses_extras``, the task's :meth:`~capframe.interfaces.Task.cues` of the transition that
    followed each action (``None`` where nothing was seen)."""

    @classmethod
    def of(cls, observations, actions, enabled, step: int = 0, extras=()) -> "EvidenceBatch":
        actions = np.asarray(actions, dtype=np.intp)
        enabled = np.asarray(enabled, dtype=bool)
        if actions.ndim != 1 or enabled.ndim != 2 or len(enabled) != len(actions) or \
                len(observations) != len(actions):
            raise ValueError(
                f"an evidence batch needs l observations, l actions and an (l, n_actions) "
                f"mask; got {len(observations)}, {actions.shape}, {enabled.shape}")
        return cls(tuple(observations), actions, enabled, int(step), tuple(extras))

    def __len__(self) -> int:
        return len(self.actions)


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
    detector); the experiment seeds one per trial, combination and agent. ``None`` outside an
    experiment: such a source then seeds its own from its parameters."""


class EvidenceSource(abc.ABC):
    """Returns ``L[i] = log P(evidence | combination i)`` up to an additive constant.

    Sources add up in log space; a source never normalises across sources. Values must be
    finite or ``-inf`` (ruled out); NaN and ``+inf`` are refused by the session.
    """

    name: str = "evidence"
    uses_extras: bool = False
    """Set True when the source reads ``batch.extras``: only then does the agent ask the
    task for its cues at every evidence step (the default path stays free of that cost)."""

    def bind(self, context: EvidenceContext) -> None:
        """Receive the spaces and bank before the first batch."""
        self.context = context

    @abc.abstractmethod
    def log_likelihood(self, batch: EvidenceBatch) -> np.ndarray:
        """A float vector of length ``2**k``."""
