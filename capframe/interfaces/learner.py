"""The :class:`Learner` interface: action values for acting, ``update`` for learning."""

from __future__ import annotations

import abc
from collections.abc import Sequence
from pathlib import Path

import numpy as np


class Learner(abc.ABC):
    """A value-based RL learner over a discrete action space.

    Acting and learning are separate: :meth:`action_values` / :meth:`greedy_action` only read,
    :meth:`update` only learns from one transition. A learner knows nothing about
    capabilities except the action mask it is handed (``enabled``: a sequence of enabled
    action indices, or ``None`` for all).
    """

    n_actions: int

    @abc.abstractmethod
    def action_values(self, observation) -> np.ndarray:
        """``Q(s, .)`` as a float array of length ``n_actions``."""

    def batch_action_values(self, observations: Sequence) -> np.ndarray:
        """``(len(observations), n_actions)`` action values. Override when a batch is cheaper."""
        return np.stack([self.action_values(o) for o in observations])

    @abc.abstractmethod
    def greedy_action(self, observation, enabled: Sequence[int] | None = None) -> int:
        """The enabled action of highest value (ties: the lowest index)."""

    def action_probabilities(self, observation, enabled: Sequence[int] | None = None,
                             temperature: float = 1.0) -> np.ndarray:
        """The Boltzmann policy ``pi(a | s) ~ exp(Q(s, a) / temperature)`` over the enabled
        actions (0 for the others; ``enabled`` is a sequence of action indices, or ``None``
        for all), computed stably (max subtracted): finite and summing to one for any finite
        values, positive on every enabled action unless its value lies more than about
        ``700 * temperature`` below the best (exp underflows). ``temperature`` > 0 is in
        reward units, as in the policy evidence source."""
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature!r}")
        q = np.asarray(self.action_values(observation), dtype=float)
        if enabled is None:
            idx = np.arange(len(q))
        else:
            idx = np.asarray(list(enabled))
            if idx.dtype == bool:
                raise ValueError("enabled must list action indices, not a boolean mask "
                                 "(use np.flatnonzero(mask))")
            idx = idx.astype(np.intp)
        if idx.size == 0:
            raise ValueError("no enabled action: a policy needs at least one")
        z = q[idx] / temperature
        w = np.exp(z - z.max())
        p = np.zeros(len(q))
        p[idx] = w / w.sum()
        return p

    @abc.abstractmethod
    def update(
        self,
        observation,
        action: int,
        reward: float,
        next_observation,
        terminated: bool,
        truncated: bool,
        next_enabled: Sequence[int] | None = None,
    ) -> None:
        """Learn from one transition. ``terminated`` stops bootstrapping; ``truncated`` (a time
        limit) does not. ``next_enabled`` restricts the bootstrap max to the actions enabled
        in the next state."""

    @abc.abstractmethod
    def state_dict(self) -> dict[str, np.ndarray]:
        """Learned parameters as named numpy arrays (nothing that needs pickle)."""

    @abc.abstractmethod
    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Replace the learned parameters; raise :class:`~capframe.errors.CheckpointError` on
        a shape mismatch, with saved against expected."""

    def copy(self) -> "Learner":
        """An independent learner with equal parameters."""
        import copy

        return copy.deepcopy(self)

    def save(self, path: str | Path) -> None:
        from capframe.checkpoint import save_arrays

        save_arrays(path, self.state_dict(), {"learner": type(self).__name__})

    def load(self, path: str | Path) -> None:
        from capframe.checkpoint import load_arrays

        declare = getattr(self, "state_schema", None)  # what each array must be, if declared
        arrays, _ = load_arrays(path, expected_meta={"learner": type(self).__name__},
                                schema=declare() if callable(declare) else None)
        self.load_state_dict(arrays)
