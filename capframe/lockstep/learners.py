"""The learner side of the lock-step engine: every run's learner as one object, for the
engine's loop (:mod:`capframe.lockstep.engine`), whatever the learner.

A runs' learner gives ``values(rows, s)`` (each listed run's action values at its state,
``(len, A)``), ``update(rows, s, a, r, s2, terminated, next_enabled)`` (one transition of
each listed run, bootstrapping over ``next_enabled``, ``(len, A)``) and ``retire(rows)``
(those runs are done). :func:`runs_learner` builds the one of a bank: tabular Q-learning
(:class:`TabularRuns`, the loop's arithmetic bit for bit) or ``dqn``
(:class:`~capframe.lockstep.dqn.BatchedDQN`, one batched network).
"""

from __future__ import annotations

import numpy as np

from capframe import seeding
from capframe.errors import ConfigError


class TabularRuns:
    """``n`` copies of a tabular-q learner (``learner.table``, ``alpha``, ``gamma``)."""

    def __init__(self, learner, n: int):
        self.q = np.tile(learner.table, (n, 1, 1))
        self.alpha, self.gamma = learner.alpha, learner.gamma

    def values(self, rows, s) -> np.ndarray:
        return self.q[rows, s]

    def update(self, rows, s, a, r, s2, terminated, next_enabled) -> None:
        nxt = np.where(next_enabled, self.q[rows, s2], -np.inf).max(axis=1)
        target = np.where(terminated, r, r + self.gamma * nxt)
        old = self.q[rows, s, a]
        self.q[rows, s, a] = old + self.alpha * (target - old)

    def retire(self, rows) -> None:
        pass


class TableBank:
    """A bank whose policies are networks, seen through their values at every state
    (``tabular``: ``(2**k, S, A)``, the float64 of the networks' float32 values): what the
    batched evidence forms and the advice read. Everything else is the bank's."""

    def __init__(self, bank, n_states: int):
        self._bank = bank
        self.tabular = bank.values(range(n_states))
        self.tabular.flags.writeable = False

    def __getattr__(self, name):
        return getattr(self._bank, name)


def runs_learner(cfg, bank, ident):
    """``(runs' learner, initial values (S, A), bank as the sessions read it)`` for the runs
    ``ident`` (``[(trial, combination, agent)]``), each starting from a copy of the bank's
    initial policy (``cfg.experiment.init``)."""
    learner = bank.initial_policy(cfg.experiment.init)
    if hasattr(learner, "table"):
        return TabularRuns(learner, len(ident)), learner.table, bank
    if cfg.learner.name != "dqn":
        raise ConfigError(f"the lock-step engine runs tabular-q and dqn, not "
                          f"{cfg.learner.name!r}")
    from capframe.lockstep.dqn import BatchedDQN

    seeds = [seeding.seed_sequence(cfg.seed, seeding.AGENT, t, c, a, 1) for t, c, a in ident]
    n_states = learner.n_states
    q0 = learner.batch_action_values(range(n_states))
    return BatchedDQN.tiled(learner, seeds), q0, TableBank(bank, n_states)
