"""``learner.ensemble = M``: each policy is ``M`` DQNs acting on their mean, so that the
bank's approximation errors, which decide the policy evidence where the exact values nearly
tie, partly cancel (docs/results/dqn.md, "Replicates")."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import attrs
import numpy as np

from capframe.errors import CheckpointError, ConfigError

from .learner import DQN, RowLearner
from .params import DQNParams


def member_seeds(seed: int, m: int) -> list[int]:
    """Seeds of an ensemble's ``m`` networks, derived from ``seed`` (distinct from the seeds
    of other ensembles' members, unlike ``seed + i``)."""
    return [int(x) for x in np.random.SeedSequence(seed, spawn_key=(2,)).generate_state(m)]


class DQNEnsemble(RowLearner):
    """``params.ensemble`` DQNs trained on the same transitions, acting on their mean.

    Every transition goes to every member (each keeps its replay buffer and draws its own
    minibatches, from its own seed); :meth:`action_values` and the bank's values are the
    members' mean, greedy choices the argmax of the mean over the enabled actions. The
    checkpoint holds each member's arrays under ``member{i}.``. Costs ``ensemble`` times
    the gradient steps of one DQN, the same environment steps."""

    def __init__(self, n_states: int, n_actions: int, params: DQNParams,
                 features: np.ndarray | None = None, meta: dict[str, Any] | None = None):
        if params.ensemble < 2:
            raise ConfigError(f"DQNEnsemble needs ensemble >= 2, got {params.ensemble}")
        self.params = params
        self.n_states, self.n_actions = n_states, n_actions
        self.features = features
        self.members = [DQN(n_states, n_actions, attrs.evolve(params, seed=sd), features, meta)
                        for sd in member_seeds(params.seed, params.ensemble)]
        self.meta = dict(self.members[0].meta, learner=type(self).__name__,
                         params=attrs.asdict(params))
        self._all = list(range(n_actions))
        self._rows: dict[int, list[float]] = {}
        self._version = self.gradient_steps

    @property
    def gradient_steps(self) -> int:
        """Gradient steps of the first member (0: the ensemble has not learned yet). The
        members see the same transitions with the same schedule, so they take their
        gradient steps together: this changes exactly when the mean's weights do."""
        return self.members[0].gradient_steps

    @property
    def _adam_t(self) -> int:
        # the old name, read by experiments/dqn_fast_trace.py: remove once it reads
        # gradient_steps
        return self.gradient_steps

    @property
    def steps(self) -> int:
        return self.members[0].steps

    @property
    def visits(self) -> list[int]:
        return self.members[0].visits

    def _row(self, s: int) -> list[float]:
        row = self._rows.get(s)
        if row is None:
            row = self._rows[s] = [sum(v) / len(self.members) for v in
                                   zip(*(m._row(s) for m in self.members))]
        return row

    def batch_action_values(self, observations: Sequence) -> np.ndarray:
        return np.mean([m.batch_action_values(observations) for m in self.members], axis=0)

    def update(self, observation, action, reward, next_observation, terminated, truncated,
               next_enabled=None) -> None:
        for m in self.members:
            m.update(observation, action, reward, next_observation, terminated, truncated,
                     next_enabled)
        version = self.gradient_steps
        if version != self._version:
            self._version = version
            self._rows = {}

    def state_dict(self) -> dict[str, np.ndarray]:
        return {f"member{i}.{k}": v for i, m in enumerate(self.members)
                for k, v in m.state_dict().items()}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        saved = sorted({k.split(".", 1)[0] for k in state if k.startswith("member")})
        want = [f"member{i}" for i in range(len(self.members))]
        if set(saved) != set(want):
            raise CheckpointError(f"dqn ensemble: saved members {saved}, expected {want} "
                                  f"(ensemble = {len(self.members)})")
        for i, m in enumerate(self.members):
            prefix = f"member{i}."
            m.load_state_dict({k[len(prefix):]: v for k, v in state.items()
                               if k.startswith(prefix)})
        self._rows = {}
        self._version = self.gradient_steps

    def copy(self) -> DQNEnsemble:
        new = DQNEnsemble(self.n_states, self.n_actions, self.params, self.features,
                          self.members[0].meta)
        new.load_state_dict(self.state_dict())
        return new
