"""Tabular Q-learning on a task's discrete state index.

Observations are the task's discrete state indices (``Task.n_discrete_states``,
``Task.discretize``); the task documents its own discretisation. The table is a list of
Python lists: for tasks of a few hundred states, per-step numpy calls on 9-element rows cost
more than the whole update, while :meth:`state_dict` gives a numpy array.

Update (Watkins)::

    target = r                                    if terminated
           = r + gamma * max_{a' enabled} Q(s', a')  otherwise (also when truncated)
    Q(s, a) += alpha * (target - Q(s, a))
"""

from __future__ import annotations

from collections.abc import Sequence

import attrs
import numpy as np

import capframe
from capframe.checkpoint import ArraySpec, check_arrays
from capframe.interfaces import Learner
from capframe.registry import ComponentSpec
from capframe.validators import unit_interval


@attrs.frozen
class TabularQParams:
    """Q-learning parameters (paper §VI-B, Fig. 2b defaults)."""

    alpha: float = attrs.field(default=0.1, validator=unit_interval)
    """Learning rate."""
    gamma: float = attrs.field(default=0.95, validator=unit_interval)
    """Discount factor."""
    initial_value: float = 0.0
    """Initial value of every table entry (before any pre-trained initialisation)."""


class TabularQ(Learner):
    """Q-table over ``n_states`` x ``n_actions``."""

    def __init__(self, n_states: int, n_actions: int, params: TabularQParams | None = None):
        if n_states <= 0 or n_actions <= 0:
            raise ValueError(f"need n_states > 0 and n_actions > 0, got {n_states}, {n_actions}")
        self.params = params or TabularQParams()
        self.n_states = n_states
        self.n_actions = n_actions
        self.alpha = self.params.alpha
        self.gamma = self.params.gamma
        v = float(self.params.initial_value)
        self.q: list[list[float]] = [[v] * n_actions for _ in range(n_states)]
        self.visits: list[int] = [0] * n_states
        """Updates made in each state: how much the table knows there (saved with it)."""
        self._all = list(range(n_actions))

    def action_values(self, observation) -> np.ndarray:
        return np.array(self.q[int(observation)], dtype=np.float64)

    def batch_action_values(self, observations: Sequence) -> np.ndarray:
        return self.table[np.asarray(observations, dtype=np.intp)]

    def greedy_action(self, observation, enabled: Sequence[int] | None = None) -> int:
        row = self.q[observation]
        # max() returns the first maximal element: ties go to the earliest enabled action
        return max(self._all if enabled is None else enabled, key=row.__getitem__)

    def update(self, observation, action, reward, next_observation, terminated, truncated,
               next_enabled=None) -> None:
        row = self.q[observation]
        if terminated:
            target = reward
        else:
            nrow = self.q[next_observation]
            if next_enabled is None:
                m = max(nrow)
            else:
                m = max(map(nrow.__getitem__, next_enabled))
            target = reward + self.gamma * m
        row[action] += self.alpha * (target - row[action])
        self.visits[observation] += 1

    # -- parameters ---------------------------------------------------------------------
    @property
    def table(self) -> np.ndarray:
        """The Q-table as a ``(n_states, n_actions)`` float64 array (a copy)."""
        return np.array(self.q, dtype=np.float64)

    def state_dict(self) -> dict[str, np.ndarray]:
        return {"q": self.table, "visits": np.array(self.visits, dtype=np.int64)}

    def state_schema(self) -> dict[str, ArraySpec]:
        """What :meth:`load_state_dict` accepts (a bank passes it to
        :func:`~capframe.checkpoint.load_arrays`): ``q`` a finite float table of this
        learner's shape, ``visits`` (optional) non-negative integers, one per state."""
        return {"q": ArraySpec(kind="f", shape=(self.n_states, self.n_actions), finite=True),
                "visits": ArraySpec(kind="iu", shape=(self.n_states,), minimum=0,
                                    required=False)}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        check_arrays(state, self.state_schema(), where="tabular-q state")
        visits = state.get("visits")
        self.visits = [0] * self.n_states if visits is None else \
            [int(v) for v in np.asarray(visits).tolist()]
        self.q = np.asarray(state["q"], dtype=np.float64).tolist()

    def copy(self) -> "TabularQ":
        new = TabularQ(self.n_states, self.n_actions, self.params)
        new.q = [row[:] for row in self.q]
        new.visits = self.visits[:]
        return new


def _factory(params: TabularQParams, task) -> TabularQ:
    n = getattr(task, "n_discrete_states", 0)
    if not n:
        raise capframe.ConfigError(
            f"tabular-q needs a task with a discrete state index (n_discrete_states > 0); "
            f"{type(task).__name__} has none")
    return TabularQ(n, task.action_space.n, params)


@capframe.hookimpl
def capframe_register_learners():
    return [ComponentSpec(name="tabular-q", kind="learner", factory=_factory,
                          params=TabularQParams,
                          description="tabular Q-learning on the task's discrete state index")]
