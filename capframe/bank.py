"""The policy bank: one pre-trained learner per capability combination, plus one trained
over uniformly random combinations (paper §V-B, §V-C)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from capframe.capabilities import CapabilitySpace
from capframe.checkpoint import ArraySpec, load_arrays, prefixed, save_arrays
from capframe.errors import CheckpointError
from capframe.factors import with_pattern
from capframe.interfaces import Learner
from capframe.outcomes import FORMAT as OUTCOME_FORMAT
from capframe.outcomes import OutcomeCounts


COMBINATION_SETS = ("auto", "all", "designed")
"""``[pretrain] combinations``: which persons get a policy of their own."""

AUTO_ALL_LIMIT = 64
"""``combinations = "auto"``: every combination up to this many (k <= 6), else designed."""


def designed_combinations(requirements: np.ndarray) -> list[int]:
    """Persons that cover every action's requirement patterns, not every combination: for
    each distinct requirement set ``R`` and each pattern of ``R``, the person with that
    pattern on ``R`` and every other capability present; plus the person with none.
    ``sum_R 2**|R| + 1`` at most (``k + 2`` when every action needs one capability)."""
    req = np.asarray(requirements, dtype=bool)
    k = req.shape[1]
    full = (1 << k) - 1
    out = {full, 0}
    for row in {tuple(np.flatnonzero(r).tolist()) for r in req}:
        out.update(with_pattern(row, pattern, k) for pattern in range(1 << len(row)))
    return sorted(out)


def bank_combinations(choice: str, space: CapabilitySpace, requirements) -> list[int] | None:
    """The combinations pre-training gives a policy (``None``: all ``2**k``)."""
    if choice == "all" or (choice == "auto" and space.n_combinations <= AUTO_ALL_LIMIT):
        return None
    return designed_combinations(requirements)


class PolicyBank:
    """``policies[i]`` was trained with a simulated person who has exactly combination ``i``
    (or, for a designed bank, ``combinations[i]``); ``random_policy`` with a fresh random
    combination each episode.

    A designed bank (``combinations`` given: a set that covers each action's requirement
    patterns, :func:`designed_combinations`) answers for a combination it holds no policy of
    with the policy of the nearest one it holds: fewest capabilities that differ, ties to
    the one with fewer capabilities (the advice assumes no more than it must)."""

    def __init__(self, space: CapabilitySpace, action_names: Sequence[str],
                 policies: Sequence[Learner], random_policy: Learner,
                 meta: dict[str, Any] | None = None, outcomes: OutcomeCounts | None = None,
                 combinations: Sequence[int] | None = None):
        self.combinations = None if combinations is None else [int(c) for c in combinations]
        """The combinations with a policy of their own (``None``: all, by index)."""
        want = space.n_combinations if combinations is None else len(self.combinations)
        if len(policies) != want:
            raise ValueError(f"{len(policies)} policies for {want} combinations")
        self._slot = None if combinations is None else \
            {c: i for i, c in enumerate(self.combinations)}
        self.space = space
        self.action_names = tuple(action_names)
        self.policies = list(policies)
        self.random_policy = random_policy
        self.meta = dict(meta or {})
        self._stacked: np.ndarray | None = None
        self.outcomes = outcomes
        """What the simulated persons did in pre-training (:class:`OutcomeCounts`), or
        ``None`` for a bank saved before capframe recorded it."""
        self.cache: dict = {}
        """Per-process memo for evidence sources (tables built once per bank, not once per
        session)."""

    @property
    def n_actions(self) -> int:
        return len(self.action_names)

    def policy_of(self, combination: int) -> Learner:
        """The policy for ``combination``: its own, or (designed bank) the nearest's."""
        return self.policies[self._index(combination)]

    def _index(self, combination: int) -> int:
        """Where in ``policies`` :meth:`policy_of` finds ``combination``'s policy."""
        if self._slot is None:
            return combination
        i = self._slot.get(combination)
        if i is None:
            i = min(range(len(self.combinations)), key=lambda n: (
                (self.combinations[n] ^ combination).bit_count(),
                self.combinations[n].bit_count()))
            self._slot[combination] = i
        return i

    def _complete(self, what: str) -> None:
        if self.combinations is not None:
            raise ValueError(f"{what} needs a policy per combination; this bank is designed "
                             f"({len(self.combinations)} policies for 2**{self.space.k} "
                             "combinations)")

    @property
    def tabular(self) -> np.ndarray | None:
        """``(2**k, n_states, n_actions)`` stacked Q-tables when every policy is tabular
        (has ``.table``), else ``None``. Lets evidence sources precompute per state."""
        self._complete("the stacked Q-tables")
        if self._stacked is None and all(hasattr(p, "table") for p in self.policies):
            self._stacked = np.stack([p.table for p in self.policies])
            self._stacked.flags.writeable = False
        return self._stacked

    @property
    def visits(self) -> np.ndarray | None:
        """``(2**k, n_states)`` pre-training update counts per state, when every policy
        records them (``.visits``), else ``None``."""
        self._complete("every combination's visit counts")
        if all(hasattr(p, "visits") for p in self.policies):
            return np.array([p.visits for p in self.policies])
        return None

    def values(self, observations: Sequence) -> np.ndarray:
        """``(2**k, len(observations), n_actions)`` pre-trained action values."""
        self._complete("every combination's action values")
        table = self.tabular
        if table is not None:
            return table[:, np.asarray(observations, dtype=np.intp)]
        return np.stack([p.batch_action_values(observations) for p in self.policies])

    def values_of(self, combinations, observations: Sequence) -> np.ndarray:
        """``(m, len(observations), n_actions)`` pre-trained action values of a few
        combinations (:meth:`policy_of`: a designed bank's nearest policy): ``combinations``
        ``(m,)``, or ``(m, len(observations))``, one combination per observation."""
        combos = np.asarray(combinations, dtype=np.int64)
        r = np.arange(len(observations))[None, :]
        stacked = self.cache.get("values_of")  # the policies' tables (they never change)
        if stacked is None:
            tabular = all(hasattr(p, "table") for p in self.policies)
            stacked = self.cache["values_of"] = \
                np.stack([p.table for p in self.policies]) if tabular else False
        if stacked is not False:
            flat = combos.ravel().tolist()
            index = {c: self._index(c) for c in set(flat)}
            slots = np.array([index[c] for c in flat], dtype=np.intp).reshape(combos.shape)
            obs = np.asarray(observations, dtype=np.intp)[None, :]
            return stacked[slots[:, None] if slots.ndim == 1 else slots, obs]
        unique, inverse = np.unique(combos, return_inverse=True)
        values = np.stack([np.asarray(self.policy_of(c).batch_action_values(observations),
                                      dtype=np.float64) for c in unique.tolist()])
        inverse = inverse.reshape(combos.shape)
        return values[inverse] if combos.ndim == 1 else values[inverse, r]

    def greedy_action(self, combination: int, observation, enabled=None) -> int:
        """``argmax_a q*(s, a | c)`` among enabled actions (paper Alg. 2, line 6)."""
        return self.policy_of(combination).greedy_action(observation, enabled)

    def initial_policy(self, init: str) -> Learner:
        """A fresh copy of the policy that initialises online learning: ``"random"`` (paper
        Fig. 2b) or ``"all-capable"`` (Fig. 2a), or a combination name."""
        if init == "random":
            return self.random_policy.copy()
        if init == "all-capable":
            return self.policy_of(self.space.n_combinations - 1).copy()
        return self.policy_of(self.space.combination_index(init)).copy()

    # -- files --------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        arrays = {}
        for i, p in zip(self.combinations or range(len(self.policies)), self.policies):
            for k, v in p.state_dict().items():
                arrays[f"combination{i}.{k}"] = v
        for k, v in self.random_policy.state_dict().items():
            arrays[f"random.{k}"] = v
        meta = dict(self.meta)
        meta.update(capabilities=list(self.space.names), actions=list(self.action_names),
                    learner=type(self.random_policy).__name__)
        if self.combinations is not None:
            meta["policy_combinations"] = list(self.combinations)
        add_outcomes(arrays, meta, self.outcomes)
        return save_arrays(path, arrays, meta)

    @classmethod
    def load(cls, path: str | Path, space: CapabilitySpace, action_names: Sequence[str],
             make_learner: Callable[[], Learner], expected_meta: dict[str, Any] | None = None,
             combinations: Sequence[int] | None = None) -> "PolicyBank":
        """Load a bank, refusing one made for another task, capability set or learner, or
        whose arrays are not what the learner reads (its ``state_schema()``, when it
        declares one, for every policy; the outcome counts' schema). ``combinations``: a
        designed bank's (the file must hold exactly those)."""
        learner = make_learner()
        expected = {"capabilities": list(space.names), "actions": list(action_names),
                    "learner": type(learner).__name__}
        if combinations is not None:
            expected["policy_combinations"] = [int(c) for c in combinations]
        expected.update(expected_meta or {})
        slots = list(range(space.n_combinations)) if combinations is None else \
            expected["policy_combinations"]
        schema = outcome_schema()
        own = learner_schema(learner)
        if own:
            for i in slots:
                schema.update(prefixed(own, f"combination{i}."))
            schema.update(prefixed(own, "random."))
        arrays, meta = load_arrays(path, expected_meta=expected, schema=schema)
        outcomes = read_outcomes(arrays, meta, path)

        def part(prefix: str) -> dict[str, np.ndarray]:
            got = {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)}
            if not got:
                raise CheckpointError(f"{path}: no arrays for {prefix.rstrip('.')}")
            return got

        policies = []
        for i in slots:
            p = make_learner()
            p.load_state_dict(part(f"combination{i}."))
            policies.append(p)
        rp = make_learner()
        rp.load_state_dict(part("random."))
        return cls(space, action_names, policies, rp, meta, outcomes, combinations)


def learner_schema(learner: Learner) -> dict[str, ArraySpec]:
    """The arrays ``learner.load_state_dict`` accepts, as it declares them
    (``state_schema()``, e.g. :class:`~capframe_plugins.learners.tabular_q.TabularQ`'s);
    empty for a learner that declares none."""
    declare = getattr(learner, "state_schema", None)
    return dict(declare()) if callable(declare) else {}


def outcome_schema(prefix: str = "outcomes.") -> dict[str, ArraySpec]:
    """The outcome counts' arrays in a bank file (optional: a bank saved before capframe
    recorded them has none; :func:`read_outcomes` checks they come together)."""
    return {k: dataclasses.replace(v, required=False)
            for k, v in OutcomeCounts.schema(prefix).items()}


def add_outcomes(arrays: dict, meta: dict, outcomes: OutcomeCounts | None) -> None:
    """Put a bank's outcome counts into the arrays and meta of its file."""
    if outcomes is not None:
        arrays.update(outcomes.arrays("outcomes."))
        meta["outcome_counts"] = OUTCOME_FORMAT


def read_outcomes(arrays: dict, meta: dict, path) -> OutcomeCounts | None:
    """A bank file's outcome counts; ``None`` for a bank saved before they were recorded
    (the outcome source then refuses it with a message, unless the task has a model)."""
    version = meta.get("outcome_counts")
    if version is None:
        if any(k.startswith("outcomes.") for k in arrays):
            raise CheckpointError(f"{path}: outcome arrays without meta 'outcome_counts'")
        return None
    if version != OUTCOME_FORMAT:
        raise CheckpointError(f"{path}: outcome counts format: saved {version!r}, expected "
                              f"{OUTCOME_FORMAT}")
    return OutcomeCounts.from_arrays(arrays, "outcomes.", where=str(path))


class BankBuilder(Protocol):
    """A learner's own kind of policy bank, returned by the ``capframe_policy_bank`` hook
    (:mod:`capframe.hookspecs`) for learners whose bank is not one pre-trained learner per
    combination (e.g. one capability-conditioned network)."""

    def pretrain(self, cfg, workers: int | None = None) -> PolicyBank:
        """Pre-train the bank of experiment config ``cfg``."""

    def load(self, cfg, path) -> PolicyBank:
        """Load a bank :meth:`pretrain` made and saved, checked against ``cfg``."""
