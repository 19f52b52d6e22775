r"""``dqn-conditioned``: one network ``Q(s, c)`` whose input is the state's features and the
capability vector; it *is* the whole policy bank (:class:`ConditionedBank`).

The input is ``[features(s), code(c)]`` with ``code(c)_j = +1`` if capability ``j`` is
present, ``-1`` if absent, and ``0`` for all ``j`` when the person is unknown (the
random-capability policy). The network is an ordinary :class:`~.learner.DQN` over the
augmented index ``slot * n + s``. Pre-training runs the random-capability episodes
(``pretrain.random_episodes``, default ``episodes * 2**k``) once: each episode the person is
drawn uniformly, and the network is told their combination, or, with probability
``unknown_fraction``, nothing (``code = 0``), which trains the random-capability policy
within the same network. ``policies[c]`` and ``random_policy`` are read-only
:class:`ConditionedView`\ s of the one network with a fixed code; ``bank.values`` answers
all combinations with one forward pass. Online learning starts from a copy of a view (an
ordinary ``dqn`` learner whose code is fixed).

:class:`ConditionedBankBuilder` pre-trains and loads such a bank; the registry reaches it
through the ``dqn-conditioned`` component.
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import attrs
import numpy as np

from capframe.bank import PolicyBank, add_outcomes, read_outcomes
from capframe.checkpoint import load_arrays, save_arrays
from capframe.errors import ConfigError
from capframe.outcomes import OutcomeCounts, RecordingTask

from .checkpoint import network_state
from .learner import DQN, RowLearner, feature_digest, task_features, task_meta
from .params import DQNParams
from .values import ValueCache

ONE_HOT_LIMIT = 4096
"""The most states for which ``dqn-conditioned`` builds a one-hot feature table (``n x n``)
when the task has no state features."""


def condition_codes(k: int) -> np.ndarray:
    """``(2**k + 1, k)``: row ``c`` codes combination ``c`` (+1 present, -1 absent); the last
    row (zeros) codes an unknown person."""
    combos = np.arange(2 ** k)[:, None]
    bits = (combos >> np.arange(k)[None, :]) & 1
    return np.vstack([2.0 * bits - 1.0, np.zeros((1, k))]).astype(np.float32)


def conditioned_features(params: DQNParams, task) -> np.ndarray:
    """``((2**k + 1) * n, d + k)``: row ``slot * n + s`` is ``[features(s), code(slot)]``."""
    n = task.n_discrete_states
    feats = task_features(params, task)
    if feats is None:
        if n > ONE_HOT_LIMIT:
            raise ConfigError(f"dqn-conditioned needs state features for a task of {n} states "
                              "(a one-hot input would be n x n); give the task state_features()")
        feats = np.eye(n, dtype=np.float32)
    codes = condition_codes(task.capability_space.k)
    slots = len(codes)
    return np.hstack([np.tile(feats, (slots, 1)), np.repeat(codes, n, axis=0)])


def conditioned_master(params: DQNParams, task) -> tuple[DQN, int]:
    """The one network, over the augmented index ``slot * n + s``, and ``n``."""
    if params.ensemble != 1:
        raise ConfigError(f"learner.ensemble = {params.ensemble}: dqn-conditioned is one "
                          "network; ensembles are for dqn (one ensemble per policy)")
    n = task.n_discrete_states
    feats = conditioned_features(params, task)
    meta = task_meta(task)
    meta["conditioned"] = True
    return DQN(len(feats), task.action_space.n, params, feats, meta, block=n), n


class ConditionedView(RowLearner):
    """The master network with the capability code fixed to ``slot``: a read-only learner
    over the base state index ``0..n-1`` that shares the master's weights (build views of a
    finished network). :meth:`copy` is an ordinary, independent :class:`~.learner.DQN`."""

    def __init__(self, master: DQN, slot: int, n: int):
        part = slice(slot * n, (slot + 1) * n)
        self.master, self.slot = master, slot
        self.params, self.device = master.params, master.device
        self.n_states, self.n_actions = n, master.n_actions
        self.features = master.features[part]
        self.steps = master.steps
        self.visits = master.visits[part]
        self.meta = dict(master.meta, n_states=n, features=feature_digest(self.features),
                         slot=slot)
        self._block = master._block
        all_idx = None
        if master._small:
            import torch

            all_idx = torch.arange(n, device=master.device)
        self._values = ValueCache(master.net.layers, master._F[part], n, self.n_actions,
                                  all_idx, self._block, master.device)
        self._all = list(range(self.n_actions))

    def _row(self, s: int) -> list[float]:
        return self._values.row(s)

    def batch_action_values(self, observations: Sequence) -> np.ndarray:
        return self._values.batch(observations)

    def update(self, *transition, **kwargs) -> None:
        raise TypeError("a policy of the conditioned bank is a read-only view of the one "
                        "network; learn on its copy() (bank.initial_policy does)")

    def state_dict(self) -> dict[str, np.ndarray]:
        return network_state(self.master.net, self.steps, self.visits)

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        raise TypeError("a policy of the conditioned bank is a read-only view; load the "
                        "bank (ConditionedBank.load_for) or a copy()")

    def copy(self) -> DQN:
        block = self._block if self._block < self.n_states else None
        new = DQN(self.n_states, self.n_actions, self.params, self.features, self.meta, block)
        new.load_state_dict(self.state_dict())
        return new


class ConditionedBank(PolicyBank):
    """A policy bank answered by one network ``Q(s, c)``: ``policies[c]`` and
    ``random_policy`` are views with a fixed capability code; :meth:`values` is one forward
    pass for every combination."""

    def __init__(self, space, action_names, master: DQN, n_states: int,
                 meta: dict[str, Any] | None = None, outcomes=None):
        self.master, self.n_states = master, n_states
        slots = space.n_combinations
        super().__init__(space, action_names,
                         [ConditionedView(master, c, n_states) for c in range(slots)],
                         ConditionedView(master, slots, n_states), meta, outcomes)

    def values(self, observations: Sequence) -> np.ndarray:
        obs = np.asarray(observations, dtype=np.intp)
        slots = self.space.n_combinations
        idx = (np.arange(slots)[:, None] * self.n_states + obs[None, :]).ravel()
        return self.master.batch_action_values(idx).reshape(slots, len(obs), self.n_actions)

    def save(self, path: str | Path) -> Path:
        meta = dict(self.meta)
        meta.update(capabilities=list(self.space.names), actions=list(self.action_names),
                    learner="DQN", bank="conditioned")
        arrays = {f"conditioned.{k}": v for k, v in self.master.state_dict().items()}
        add_outcomes(arrays, meta, self.outcomes)
        return save_arrays(path, arrays, meta)

    @classmethod
    def load_for(cls, path, space, action_names, params: DQNParams, task,
                 expected_meta: dict[str, Any] | None = None) -> ConditionedBank:
        expected = {"capabilities": list(space.names), "actions": list(action_names),
                    "learner": "DQN", "bank": "conditioned"}
        expected.update(expected_meta or {})
        arrays, meta = load_arrays(path, expected_meta=expected)
        outcomes = read_outcomes(arrays, meta, path)
        master, n = conditioned_master(params, task)
        state = {k.removeprefix("conditioned."): v for k, v in arrays.items()
                 if k.startswith("conditioned.")}
        master.load_state_dict(state)
        return cls(space, action_names, master, n, meta, outcomes)


class _ConditionedTask:
    """Pre-training adapter: the task's episodes with random persons, indices shifted to the
    slot of the person's combination (or the unknown slot with ``unknown_fraction``)."""

    def __init__(self, task, fraction: float, rng: random.Random):
        self.task, self.fraction, self.rng = task, fraction, rng
        self.n = task.n_discrete_states
        self.action_space = task.action_space
        self.has_action_validity = getattr(task, "has_action_validity", False)
        self.unknown = task.capability_space.n_combinations
        self.offset = 0

    def valid_actions(self, state):
        return self.task.valid_actions(state % self.n)

    def reset_index(self, *, seed=None):
        s = self.task.reset_index(seed=seed)
        slot = self.unknown if self.rng.random() < self.fraction else self.task.combination
        self.offset = slot * self.n
        return s + self.offset

    def step_index(self, action):
        s, r, te, tr = self.task.step_index(action)
        return s + self.offset, r, te, tr


class ConditionedBankBuilder:
    """How ``dqn-conditioned`` makes its own kind of bank: pre-train the one network
    (:meth:`pretrain`) or load it (:meth:`load`); the package's ``capframe_policy_bank``
    hook returns it for ``dqn-conditioned``."""

    @staticmethod
    def pretrain(cfg, workers=None) -> ConditionedBank:
        from capframe import seeding
        from capframe.agent import pretrain_policy
        from capframe.experiment import bank_meta, bank_quality, make_task

        task = make_task(cfg, capabilities=None)
        space = task.capability_space
        n_comb = space.n_combinations
        episodes = cfg.pretrain.random_episodes or cfg.pretrain.episodes * n_comb
        task.reset_index(seed=seeding.int_seed(cfg.seed, seeding.PRETRAIN, n_comb, 0))
        master, n = conditioned_master(cfg.learner.params, task)
        outcomes = OutcomeCounts(n_comb)
        adapter = _ConditionedTask(RecordingTask(task, outcomes),
                                   cfg.learner.params.unknown_fraction,
                                   seeding.python_rng(cfg.seed, seeding.PRETRAIN, n_comb, 2))
        pretrain_policy(adapter, master, cfg.pretrain, episodes,
                        seeding.python_rng(cfg.seed, seeding.PRETRAIN, n_comb, 1))
        meta = bank_meta(cfg)
        meta.update(pretrain=attrs.asdict(cfg.pretrain), seed=cfg.seed,
                    pretrain_env_steps=master.steps)
        bank = ConditionedBank(space, task.action_names, master, n, meta, outcomes)
        bank.meta["greedy_returns"] = bank_quality(cfg, space, bank.policies, bank.random_policy)
        return bank

    @staticmethod
    def load(cfg, path) -> ConditionedBank:
        from capframe.experiment import bank_meta, make_task

        task = make_task(cfg)
        return ConditionedBank.load_for(path, task.capability_space, task.action_names,
                                        cfg.learner.params, task, expected_meta=bank_meta(cfg))


def conditioned_learner(params: DQNParams, task) -> DQN:
    """A ``dqn-conditioned`` learner on its own: the network with an unknown person (the
    random-capability policy), an ordinary DQN over the task's state index."""
    master, n = conditioned_master(params, task)
    return ConditionedView(master, task.capability_space.n_combinations, n).copy()
