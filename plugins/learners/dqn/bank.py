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

Beyond :data:`~.slots.EAGER_LIMIT` combinations (k > 6) nothing of size ``2**k`` is built
(:mod:`.slots`): the network trains over slots of the combinations pre-training met, views
are made on demand for any combination (met or not: ``Q(s, c)`` generalises over codes),
pre-training needs ``pretrain.random_episodes`` and ``bank.values`` (every combination at
once) is refused beyond :data:`~.slots.VALUES_LIMIT`. Either way the bank records the
combinations pre-training told the network (``bank.seen``, meta ``pretrain_seen``).

:class:`ConditionedBankBuilder` pre-trains and loads such a bank; the registry reaches it
through the ``dqn-conditioned`` component.
"""

from __future__ import annotations

import operator
import random
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import attrs
import numpy as np

from capframe.bank import PolicyBank, add_outcomes, read_outcomes
from capframe.checkpoint import load_arrays, save_arrays
from capframe.config_checks import needs_every_policy
from capframe.errors import CheckpointError, ConfigError
from capframe.outcomes import OutcomeCounts, RecordingTask

from .checkpoint import network_state
from .learner import DQN, RowLearner, feature_digest, task_features, task_meta
from .params import DQNParams, resolve_device
from .slots import (
    EAGER_LIMIT,
    VALUES_LIMIT,
    SlotRows,
    code_rows,
    coded_values,
    combination_code,
    seen_summary,
)
from .values import TABLE_LIMIT, ValueCache

PRETRAIN_EPISODE_LIMIT = 1_000_000
"""The most pre-training episodes ``dqn-conditioned`` runs without being told
(``pretrain.random_episodes``); the default, ``episodes * 2**k``, passes it at k >= 18."""
QUALITY_PERSONS = 4
"""Beyond ``EAGER_LIMIT`` combinations, the persons of the bank's ``greedy_returns`` table:
none, everyone capable and the first ones pre-training met."""
VIEW_CACHE = 1024
"""Views of a slotted bank kept at once (each holds ``n`` rows)."""

ONE_HOT_LIMIT = 4096
"""The most states for which ``dqn-conditioned`` builds a one-hot feature table (``n x n``)
when the task has no state features."""


def condition_codes(k: int) -> np.ndarray:
    """``(2**k + 1, k)``: row ``c`` codes combination ``c`` (+1 present, -1 absent); the last
    row (zeros) codes an unknown person."""
    combos = np.arange(2 ** k)[:, None]
    bits = (combos >> np.arange(k)[None, :]) & 1
    return np.vstack([2.0 * bits - 1.0, np.zeros((1, k))]).astype(np.float32)


def base_features(params: DQNParams, task) -> np.ndarray:
    """``(n, d)``: the task's state features, or a one-hot code for a small task."""
    n = task.n_discrete_states
    feats = task_features(params, task)
    if feats is None:
        if n > ONE_HOT_LIMIT:
            raise ConfigError(f"dqn-conditioned needs state features for a task of {n} states "
                              "(a one-hot input would be n x n); give the task state_features()")
        feats = np.eye(n, dtype=np.float32)
    return feats


def conditioned_features(params: DQNParams, task) -> np.ndarray:
    """``((2**k + 1) * n, d + k)``: row ``slot * n + s`` is ``[features(s), code(slot)]``
    (up to ``EAGER_LIMIT`` combinations; beyond, :class:`~.slots.SlotRows`)."""
    n = task.n_discrete_states
    feats = base_features(params, task)
    k = task.capability_space.k
    if 2 ** k > EAGER_LIMIT:
        raise ValueError(f"a table of every code's rows at k = {k}: dqn-conditioned uses "
                         f"slots beyond {EAGER_LIMIT} combinations (slot_master)")
    codes = condition_codes(k)
    slots = len(codes)
    return np.hstack([np.tile(feats, (slots, 1)), np.repeat(codes, n, axis=0)])


def _one_network(params: DQNParams) -> None:
    if params.ensemble != 1:
        raise ConfigError(f"learner.ensemble = {params.ensemble}: dqn-conditioned is one "
                          "network; ensembles are for dqn (one ensemble per policy)")


def conditioned_master(params: DQNParams, task) -> tuple[DQN, int]:
    """The one network, over the augmented index ``slot * n + s``, and ``n`` (a table of
    every code's rows: up to ``EAGER_LIMIT`` combinations)."""
    _one_network(params)
    n = task.n_discrete_states
    feats = conditioned_features(params, task)
    meta = task_meta(task)
    meta["conditioned"] = True
    return DQN(len(feats), task.action_space.n, params, feats, meta, block=n), n


def slot_master(params: DQNParams, task, capacity: int) -> tuple[DQN, int]:
    """The one network over ``capacity`` slots (:class:`~.slots.SlotRows`: slot 0 the
    unknown person, the others made as combinations are met), and ``n``."""
    _one_network(params)
    n = task.n_discrete_states
    rows = SlotRows(base_features(params, task), task.capability_space.k, capacity,
                    resolve_device(params.device))
    meta = task_meta(task)
    meta["conditioned"] = True
    return DQN(capacity * n, task.action_space.n, params, None, meta, block=n, rows=rows), n


def slot_view(master: DQN, c: int, n: int, k: int) -> ConditionedView:
    """The view of a slotted master with the code of combination ``c`` (``2**k``: the
    unknown person), met in pre-training or not; its own ``n`` input rows."""
    rows = master._row_source
    unknown = c == 2 ** k
    code = np.zeros(k, dtype=np.float32) if unknown else combination_code(c, k)
    slot = 0 if unknown else rows.slot_of(c, create=False)
    visits = [0] * n if slot is None else master.visits[slot * n:(slot + 1) * n]
    return ConditionedView(master, c, n, code_rows(rows.base, code), visits)


class ConditionedView(RowLearner):
    """The master network with the capability code fixed to ``slot``: a read-only learner
    over the base state index ``0..n-1`` that shares the master's weights (build views of a
    finished network). :meth:`copy` is an ordinary, independent :class:`~.learner.DQN`.
    ``features`` and ``visits``: the view's own input rows and counts (a slotted master,
    :func:`slot_view`; ``slot`` is then the combination), else the master's slot ``slot``."""

    def __init__(self, master: DQN, slot: int, n: int, features: np.ndarray | None = None,
                 visits: list[int] | None = None):
        import torch

        self.master, self.slot = master, slot
        self.params, self.device = master.params, master.device
        self.n_states, self.n_actions = n, master.n_actions
        if features is None:
            part = slice(slot * n, (slot + 1) * n)
            features, table, visits = master.features[part], master._F[part], master.visits[part]
            small = master._small
        else:
            table, small = torch.from_numpy(features).to(master.device), n <= TABLE_LIMIT
        self.features = features
        self.steps = master.steps
        self.visits = visits
        self.meta = dict(master.meta, n_states=n, features=feature_digest(self.features),
                         slot=slot)
        self._block = master._block
        all_idx = torch.arange(n, device=master.device) if small else None
        self._values = ValueCache(master.net.layers, table, n, self.n_actions,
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
    pass for every combination. A slotted master (beyond ``EAGER_LIMIT`` combinations):
    ``policies`` is a sequence of views made when asked for (:func:`slot_view`), and
    :meth:`values` / :attr:`visits` answer up to ``VALUES_LIMIT`` combinations.
    ``seen``: the combinations pre-training told the network, in the order met."""

    def __init__(self, space, action_names, master: DQN, n_states: int,
                 meta: dict[str, Any] | None = None, outcomes=None,
                 seen: Sequence[int] | None = None):
        self.master, self.n_states = master, n_states
        self.seen = None if seen is None else [int(c) for c in seen]
        """Combinations pre-training told the network (``None``: a bank saved without)."""
        slots = space.n_combinations
        if master._row_source is None:
            super().__init__(space, action_names,
                             [ConditionedView(master, c, n_states) for c in range(slots)],
                             ConditionedView(master, slots, n_states), meta, outcomes)
            return
        # a policy per combination, made on demand: the base class is given none, then
        # answers every combination by index through the lazy sequence
        super().__init__(space, action_names, [], slot_view(master, slots, n_states, space.k),
                         meta, outcomes, combinations=())
        self.combinations = self._slot = None
        self._views: dict[int, ConditionedView] = {}
        self.policies = _Views(self)

    @property
    def slotted(self) -> bool:
        return self.master._row_source is not None

    def view(self, c: int) -> ConditionedView:
        """The view of combination ``c`` (a slotted bank makes it, and keeps the latest
        ``VIEW_CACHE``)."""
        if not self.slotted:
            return self.policies[c]
        v = self._views.get(c)
        if v is None:
            if len(self._views) >= VIEW_CACHE:
                self._views.clear()
            v = self._views[c] = slot_view(self.master, c, self.n_states, self.space.k)
        return v

    def _every(self, what: str) -> None:
        n, k = self.space.n_combinations, self.space.k
        if self.slotted and n > VALUES_LIMIT:
            raise ValueError(
                f"{what} of every combination: 2**{k} = {n:,} combinations at k = {k}, more "
                f"than the {VALUES_LIMIT} a conditioned bank answers at once; ask one "
                "combination at a time (policy_of(c), greedy_action(c, s)). Evidence that "
                f"scores every combination's policy (the policy source) is for k <= "
                f"{VALUES_LIMIT.bit_length() - 1}")

    @property
    def tabular(self) -> None:
        return None  # views, not tables

    @property
    def visits(self) -> np.ndarray | None:
        self._every("the pre-training visits")
        return super().visits

    def values(self, observations: Sequence) -> np.ndarray:
        self._every("the action values")
        if self.slotted:
            return np.stack([self.view(c).batch_action_values(observations)
                             for c in range(self.space.n_combinations)])
        obs = np.asarray(observations, dtype=np.intp)
        slots = self.space.n_combinations
        idx = (np.arange(slots)[:, None] * self.n_states + obs[None, :]).ravel()
        return self.master.batch_action_values(idx).reshape(slots, len(obs), self.n_actions)

    def values_of(self, combinations, observations: Sequence) -> np.ndarray:
        """A few combinations' action values (``(m,)``, or ``(m, len(observations))``: one
        per observation), one forward pass of ``Q(s, c)`` at any ``k``."""
        obs = np.asarray(observations, dtype=np.intp)
        combos = np.asarray(combinations, dtype=np.int64)
        combos = np.broadcast_to(combos[:, None] if combos.ndim == 1 else combos,
                                 (len(combos), len(obs)))
        if not self.slotted:
            idx = (combos * self.n_states + obs[None, :]).ravel()
            return self.master.batch_action_values(idx).reshape(*combos.shape, self.n_actions)
        return coded_values(self.master.net.layers, self.master._row_source.base, combos,
                            obs, self.master.device)

    def save(self, path: str | Path) -> Path:
        meta = dict(self.meta)
        meta.update(capabilities=list(self.space.names), actions=list(self.action_names),
                    learner="DQN", bank="conditioned")
        arrays = {f"conditioned.{k}": v for k, v in self.master.state_dict().items()}
        if self.slotted:
            meta["conditioned_slots"] = self.master._row_source.capacity
        if self.seen is not None:
            arrays["pretrain_seen"] = np.array(self.seen, dtype=np.int64)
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
        seen = arrays.get("pretrain_seen")
        seen = None if seen is None else [int(c) for c in seen]
        if space.n_combinations <= EAGER_LIMIT:
            master, n = conditioned_master(params, task)
        else:
            if "conditioned_slots" not in meta or seen is None:
                raise CheckpointError(f"{path}: a slotted conditioned bank needs meta "
                                      "'conditioned_slots' and the array 'pretrain_seen'")
            master, n = slot_master(params, task, int(meta["conditioned_slots"]))
            for c in seen:
                master._row_source.slot_of(c)
        state = {k.removeprefix("conditioned."): v for k, v in arrays.items()
                 if k.startswith("conditioned.")}
        master.load_state_dict(state)
        return cls(space, action_names, master, n, meta, outcomes, seen)


class _Views(Sequence):
    """``policies`` of a slotted bank: ``2**k`` views, each made when indexed."""

    def __init__(self, bank: ConditionedBank):
        self.bank = bank

    def __len__(self) -> int:
        return self.bank.space.n_combinations

    def __getitem__(self, c):
        if isinstance(c, slice):
            raise TypeError("the views of a conditioned bank are indexed one combination at "
                            "a time")
        c = operator.index(c)
        n = len(self)
        if c < 0:
            c += n
        if not 0 <= c < n:
            raise IndexError(f"combination {c} out of range for {n} combinations")
        return self.bank.view(c)

    def __iter__(self):
        self.bank._every("a view")
        return (self[c] for c in range(len(self)))


class _ConditionedTask:
    """Pre-training adapter: the task's episodes with random persons, indices shifted to the
    slot of the person's combination (or the unknown slot with ``unknown_fraction``).
    ``slots``: a slotted master's :class:`~.slots.SlotRows` (else slot = combination).
    ``seen``: the combinations told the network, in the order met."""

    def __init__(self, task, fraction: float, rng: random.Random, slots: SlotRows | None = None):
        self.task, self.fraction, self.rng = task, fraction, rng
        self.n = task.n_discrete_states
        self.action_space = task.action_space
        self.has_action_validity = getattr(task, "has_action_validity", False)
        self.slots = slots
        self.unknown = task.capability_space.n_combinations if slots is None else 0
        self.offset = 0
        self.seen: list[int] = []
        self._seen: set[int] = set()
        self.told = self.untold = 0

    def valid_actions(self, state):
        return self.task.valid_actions(state % self.n)

    def reset_index(self, *, seed=None):
        s = self.task.reset_index(seed=seed)
        if self.rng.random() < self.fraction:
            slot = self.unknown
            self.untold += 1
        else:
            c = self.task.combination
            self.told += 1
            if c not in self._seen:
                self._seen.add(c)
                self.seen.append(c)
            slot = c if self.slots is None else self.slots.slot_of(c)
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
    def config_problems(cfg, space) -> list[str]:
        """What this bank cannot do for ``cfg`` at its ``k``: a source that scores every
        combination's policy beyond ``VALUES_LIMIT``, and an unbounded pre-training."""
        n, k, problems = space.n_combinations, space.k, []
        if n > VALUES_LIMIT:
            for i, c in enumerate(cfg.evidence):
                if c.enabled and needs_every_policy(c):
                    problems.append(
                        f"evidence[{i}] ({c.name}): scores every combination's policy, and "
                        f"dqn-conditioned answers every combination at once only up to "
                        f"{VALUES_LIMIT} (2**{k} = {n:,} at k = {k}); set combinations = "
                        "\"local\" on it, or leave it out")
        if not cfg.pretrain.random_episodes and cfg.pretrain.episodes * n > \
                PRETRAIN_EPISODE_LIMIT:
            problems.append(f"pretrain: episodes * 2**{k} = {cfg.pretrain.episodes * n:,} "
                            "episodes for dqn-conditioned; set pretrain.random_episodes (the "
                            "persons are then a sample of the combinations)")
        return problems

    @staticmethod
    def pretrain(cfg, workers=None) -> ConditionedBank:
        from capframe import seeding
        from capframe.agent import pretrain_policy
        from capframe.experiment import bank_meta, make_task

        task = make_task(cfg, capabilities=None)
        space = task.capability_space
        n_comb = space.n_combinations
        problems = ConditionedBankBuilder.config_problems(cfg, space)
        if problems:
            raise ConfigError(problems)
        episodes = cfg.pretrain.random_episodes or cfg.pretrain.episodes * n_comb
        task.reset_index(seed=seeding.int_seed(cfg.seed, seeding.PRETRAIN, n_comb, 0))
        if n_comb <= EAGER_LIMIT:
            master, n = conditioned_master(cfg.learner.params, task)
        else:
            master, n = slot_master(cfg.learner.params, task, min(n_comb, episodes) + 1)
        outcomes = OutcomeCounts(n_comb)
        adapter = _ConditionedTask(RecordingTask(task, outcomes),
                                   cfg.learner.params.unknown_fraction,
                                   seeding.python_rng(cfg.seed, seeding.PRETRAIN, n_comb, 2),
                                   master._row_source)
        pretrain_policy(adapter, master, cfg.pretrain, episodes,
                        seeding.python_rng(cfg.seed, seeding.PRETRAIN, n_comb, 1))
        meta = bank_meta(cfg)
        meta.update(pretrain=attrs.asdict(cfg.pretrain), seed=cfg.seed,
                    pretrain_env_steps=master.steps,
                    pretrain_seen=seen_summary(adapter.seen, n_comb, adapter.told,
                                               adapter.untold))
        bank = ConditionedBank(space, task.action_names, master, n, meta, outcomes,
                               adapter.seen)
        _bank_quality(cfg, bank)
        return bank

    @staticmethod
    def load(cfg, path) -> ConditionedBank:
        from capframe.experiment import bank_meta, make_task

        task = make_task(cfg)
        problems = ConditionedBankBuilder.config_problems(cfg, task.capability_space)
        if problems:
            raise ConfigError(problems)
        return ConditionedBank.load_for(path, task.capability_space, task.action_names,
                                        cfg.learner.params, task, expected_meta=bank_meta(cfg))


def quality_persons(bank: ConditionedBank) -> list[int]:
    """A slotted bank's persons for ``greedy_returns``: none, all and the first met."""
    n = bank.space.n_combinations
    out = [0, n - 1]
    for c in bank.seen or ():
        if len(out) >= QUALITY_PERSONS:
            break
        if c not in out:
            out.append(c)
    return sorted(out)


def _bank_quality(cfg, bank: ConditionedBank) -> None:
    from capframe.experiment import bank_quality

    space = bank.space
    if not bank.slotted:
        bank.meta["greedy_returns"] = bank_quality(cfg, space, bank.policies,
                                                   bank.random_policy)
        return
    combos = quality_persons(bank)
    bank.meta["greedy_returns"] = bank_quality(cfg, space, [bank.view(c) for c in combos],
                                               bank.random_policy, combos=combos)


def conditioned_learner(params: DQNParams, task) -> DQN:
    """A ``dqn-conditioned`` learner on its own: the network with an unknown person (the
    random-capability policy), an ordinary DQN over the task's state index."""
    space = task.capability_space
    if space.n_combinations > EAGER_LIMIT:
        master, n = slot_master(params, task, 1)
        return slot_view(master, space.n_combinations, n, space.k).copy()
    master, n = conditioned_master(params, task)
    return ConditionedView(master, space.n_combinations, n).copy()
