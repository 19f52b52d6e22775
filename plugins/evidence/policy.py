"""Policy evidence (paper Eq. 4): how likely each combination's pre-trained policy makes the
non-exploratory actions the online learner chose.

``L[c] = sum_i log pi*(a_i | s_i, c)``, where ``pi*`` is derived from the pre-trained action
values ``Q*(s, . | c)`` by a strictly positive *likelihood model*, so that one off-policy
action never zeroes a hypothesis:

* ``boltzmann`` (default): ``pi* = (1 - mixture) softmax(Q*/temperature) + mixture/|A|``.
* ``epsilon-greedy``: ``pi* = (1 - mixture) [a in argmax Q*]/|argmax| + mixture/|A|``.
  With ``tolerance`` > 0 every action within ``tolerance`` of the best counts as greedy
  (near-ties carry no evidence: only actions clearly worse under a combination do).

Defaults: ``temperature = 1`` (in reward units: an action worth one step less is e times
less likely) and ``mixture = 0.05`` (its old name ``epsilon`` is still accepted; it is not
the agent's exploration rate).

Which pairs count (``repeats``): ``every`` (default, Eq. 4), ``once`` (a state's choice
once until it changes) or ``learned`` (only choices that differ from the initial policy's,
scored as a preference over the inherited choice; capframe's recommended estimator, see
:class:`PolicyEvidenceParams`).

Three variants (``variant``) of what a combination predicts once actions are masked:

* ``paper`` (the reproduction setting): ``pi*(. | s, c)`` over *all* actions. Once an
  action is masked the learner picks among fewer, and scoring that choice against a policy
  that would have taken the masked action confirms the mask (the self-confirming mask).
* ``renormalised``: ``pi*(. | s, c)`` renormalised over the actions enabled when the choice
  was made.
* ``masked-combination``: a robot that may not use the masked actions behaves, under
  hypothesis ``c``, like the robot pre-trained for ``c`` without the masked capabilities;
  the prediction is ``pi*(. | s, c & E)`` over the enabled actions, ``E`` being the
  capabilities that are not masked: all but those that some action requires and that no
  enabled action requires. A masked capability then gets no evidence either way (it is
  neither confirmed nor refuted by behaviour that cannot show it). Where an action requires
  several capabilities (manipulation: ``ask_swap_red_orange`` needs ``swap`` and ``color``),
  masking it for one of them leaves the others in ``E`` as long as another enabled action
  still requires them.
"""

from __future__ import annotations

import attrs
import numpy as np

import capframe
from capframe.errors import ConfigError
from capframe.interfaces import EvidenceBatch, EvidenceSource
from capframe.registry import ComponentSpec
from capframe.factors import expand
from capframe.validators import non_negative, one_of, open_unit_interval, positive
from capframe_plugins.evidence.policy_local import AROUND, local_factors

LIKELIHOODS = ("boltzmann", "epsilon-greedy")
VARIANTS = ("paper", "renormalised", "masked-combination")
REPEATS = ("every", "once", "learned")
COMBINATIONS = ("all", "local")


@attrs.frozen(init=False)
class PolicyEvidenceParams:
    """Likelihood model of the pre-trained policies."""

    renamed_keys = {"epsilon": "mixture"}
    """Old config keys, still accepted: ``epsilon`` clashed with the agent's exploration."""

    likelihood: str = attrs.field(default="boltzmann", validator=one_of(LIKELIHOODS))
    """``boltzmann`` or ``epsilon-greedy``."""
    temperature: float = attrs.field(default=1.0, validator=positive)
    """Boltzmann temperature, in reward units."""
    mixture: float = attrs.field(default=0.05, validator=open_unit_interval)
    """Weight of the uniform mixture; keeps every action's probability above mixture/|A|.
    (Formerly ``epsilon``.)"""
    tolerance: float = attrs.field(default=0.0, validator=non_negative)
    """``epsilon-greedy`` only: actions within this many reward units of the best are all
    greedy."""
    variant: str = attrs.field(default="paper", validator=one_of(VARIANTS))
    """``paper``, ``renormalised`` or ``masked-combination`` (see the module docstring)."""
    repeats: str = attrs.field(default="every", validator=one_of(REPEATS))
    """``every`` (default, the paper's Eq. 4): every non-exploratory pair counts. ``once``:
    a greedy choice counts when the learner makes it in a state
    for the first time, and again only after its choice there has changed. The learner's
    greedy action is a function of its table, so fifty visits to a state with the same
    choice are one observation, not fifty independent ones. ``learned`` (the recommended
    estimator's): only a choice the learner has *learned*
    from this person counts, one that differs from the choice of the policy it started from
    (``context.initial_policy``) among the same enabled actions, and once per change; it is
    scored as a preference, ``P(a over a0 | s, c) = (1 - mixture) sigmoid((Q*(s, a | c) -
    Q*(s, a0 | c)) / temperature) + mixture / 2``, with ``a0`` the inherited choice, under
    the ``variant``'s combination (``masked-combination``: ``c & E``). A choice kept from
    the initial policy says nothing about the person, however often it is made. Needs
    hashable observations (state indices)."""
    min_state_visits: int = attrs.field(default=0, validator=non_negative)
    """Score a pair only where every pre-trained policy was updated at least this many
    times in that state (policies that record ``visits`` per discrete state, as tabular-q
    does; other banks are refused with a ConfigError); elsewhere the pre-trained
    values are partly initial values, and their Boltzmann policy is confidently arbitrary.
    0 (default, the paper) scores every pair."""
    combinations: str = attrs.field(default="all", validator=one_of(COMBINATIONS))
    """Whose policies are scored. ``all`` (default, the paper): every combination's, a
    vector over ``2**k`` (up to k = 20, and a bank with a policy per combination). ``local``:
    ``k + 1`` of them, a reference combination and its ``k`` one-capability flips, given as
    ``k`` one-capability factors, at any ``k`` and with any bank
    (:mod:`capframe_plugins.evidence.policy_local`: a coordinate-wise approximation)."""
    around: str = attrs.field(default="auto", validator=one_of(AROUND))
    """``combinations = "local"`` only: the reference. ``map``: the current estimate (each
    capability present where its marginal is above 0.5); ``all-present``: every capability
    present; ``auto``: ``map`` with a bank that has every combination's policy,
    ``all-present`` with a designed bank."""

    def __attrs_post_init__(self):
        if self.combinations == "all" and self.around != "auto":
            raise ValueError(f"around = {self.around!r} is read with combinations = "
                             "\"local\" only")
        if self.combinations == "local" and self.min_state_visits:
            raise ValueError("min_state_visits needs every combination's visit counts: give "
                             "it with combinations = \"all\", not \"local\"")

    @property
    def needs_every_policy(self) -> bool:
        """Whether every combination's policy is scored (refused with a designed bank)."""
        return self.combinations == "all"

    @property
    def gives_factors(self) -> bool:
        """Whether the source gives factors (:mod:`capframe.factors`): ``local`` only."""
        return self.combinations == "local"


    def __init__(self, *args, epsilon: float | None = None, **kwargs):
        if epsilon is not None:  # the old name of mixture
            if "mixture" in kwargs:
                raise TypeError("give mixture or its old name epsilon, not both")
            kwargs["mixture"] = epsilon
        self.__attrs_init__(*args, **kwargs)

    @property
    def epsilon(self) -> float:
        """The old name of :attr:`mixture`."""
        return self.mixture


def policy_log_probs(q: np.ndarray, enabled: np.ndarray | None, p: PolicyEvidenceParams
                     ) -> np.ndarray:
    """``log pi*(. | s, c)`` from values ``q`` of shape ``(..., n_actions)``; ``enabled`` (bool,
    broadcastable) restricts and renormalises over the enabled actions."""
    q = np.asarray(q, dtype=np.float64)
    if enabled is None:
        enabled = np.ones(q.shape[-1], dtype=bool)
    enabled = np.broadcast_to(enabled, q.shape)
    n = enabled.sum(axis=-1, keepdims=True)
    if p.likelihood == "boltzmann":
        z = np.where(enabled, q / p.temperature, -np.inf)
        z = z - z.max(axis=-1, keepdims=True)
        e = np.exp(z)
        core = e / e.sum(axis=-1, keepdims=True)
    else:
        qm = np.where(enabled, q, -np.inf)
        best = (qm >= qm.max(axis=-1, keepdims=True) - p.tolerance) & enabled
        core = best / best.sum(axis=-1, keepdims=True)
    probs = (1.0 - p.mixture) * core + p.mixture / n
    with np.errstate(divide="ignore"):
        return np.where(enabled, np.log(probs), -np.inf)


def preference_log_probs(q_chosen: np.ndarray, q_inherited: np.ndarray,
                         p: PolicyEvidenceParams) -> np.ndarray:
    """``repeats = learned``: ``log P(a over a0 | s, c) = log((1 - mixture) sigmoid((Q*(s, a |
    c) - Q*(s, a0 | c)) / temperature) + mixture / 2)``, elementwise."""
    diff = (q_chosen - q_inherited) / p.temperature
    sigmoid = 0.5 * (1.0 + np.tanh(0.5 * diff))  # 1 / (1 + exp(-diff)), no overflow
    return np.log((1.0 - p.mixture) * sigmoid + p.mixture / 2.0)


class PolicyEvidence(EvidenceSource):
    """Eq. 4 scored against the bank's policies."""

    name = "policy"

    def __init__(self, params: PolicyEvidenceParams | None = None):
        self.params = params or PolicyEvidenceParams()
        self._tables: dict[bytes, np.ndarray] = {}
        self._reliable_states: np.ndarray | None = None
        self._last: dict = {}

    def bind(self, context) -> None:
        if context.bank is None:
            raise ConfigError("the 'policy' evidence source needs a policy bank (pre-training)")
        super().bind(context)
        self._tables = {}
        self._reliable_states = None
        self._last: dict = {}

    def _new_choices(self, batch: EvidenceBatch) -> EvidenceBatch | None:
        """``repeats = once``: the pairs whose action differs from the last one counted in
        their state (None: no such pair)."""
        keep = list(self._changed_choices(batch))
        if not keep:
            return None
        return batch if len(keep) == len(batch) else batch.subset(keep)

    def _changed_choices(self, batch: EvidenceBatch):
        """Indices of the pairs whose action differs from the last one seen in their state
        (each remembered as the state's latest choice)."""
        last = self._last
        for i, (s, a) in enumerate(zip(batch.observations, batch.actions.tolist())):
            key = int(s) if isinstance(s, (int, np.integer)) else s
            if last.get(key) != a:
                last[key] = a
                yield i

    def _table(self, mask: np.ndarray | None) -> np.ndarray | None:
        """For a tabular bank: ``log pi*`` for every state under one action mask, cached
        (there are at most as many masks as capability patterns)."""
        q = self.context.bank.tabular
        if q is None:
            return None
        key = b"all" if mask is None else mask.tobytes()
        t = self._tables.get(key)
        if t is None:
            t = policy_log_probs(q, mask, self.params)
            t.flags.writeable = False
            self._tables[key] = t
        return t

    def _reliable(self) -> np.ndarray | None:
        if self._reliable_states is None and self.params.min_state_visits > 0:
            visits = self.context.bank.visits
            if visits is None:
                raise ConfigError("policy evidence: min_state_visits needs a bank whose "
                                  "policies record visit counts (tabular-q does)")
            self._reliable_states = visits.min(axis=0) >= self.params.min_state_visits
        return self._reliable_states

    def _available(self, mask: np.ndarray) -> int:
        """Bits of the capabilities not masked under ``mask``: all but those that some action
        requires and no enabled action does."""
        req = self.context.requirements
        if req is None:
            raise ConfigError("policy evidence variant 'masked-combination' needs the task's "
                              "action requirements in the evidence context")
        req = np.asarray(req, dtype=bool)
        blocked = req.any(axis=0) & ~(req & mask[:, None]).any(axis=0)
        return sum(1 << j for j, b in enumerate(blocked) if not b)

    def _learned_rows(self, batch: EvidenceBatch) -> tuple[list[int], list[int]]:
        """``repeats = learned``: the pairs that count (a learned choice, once per change)
        and the initial policy's choice in each."""
        init = self.context.initial_policy
        if init is None:
            raise ConfigError("policy evidence repeats = \"learned\" needs the learner's "
                              "initial policy (EvidenceContext.initial_policy; "
                              "Session.from_task(..., initial_policy=...))")
        rows, refs = [], []
        for i in self._changed_choices(batch):
            a = int(batch.actions[i])
            a0 = init.greedy_action(batch.observations[i],
                                    np.flatnonzero(batch.enabled[i]).tolist())
            if a0 != a:
                rows.append(i)
                refs.append(a0)
        return rows, refs

    def _learned(self, batch: EvidenceBatch) -> np.ndarray:
        """``repeats = learned`` (see :class:`PolicyEvidenceParams`)."""
        bank = self.context.bank
        n_comb = bank.space.n_combinations
        rows, refs = self._learned_rows(batch)
        if not rows:
            return np.zeros(n_comb)
        obs = [batch.observations[i] for i in rows]
        q = bank.values(obs)  # (C, r, A)
        r = np.arange(len(rows))
        acts = batch.actions[rows]
        ll = preference_log_probs(q[:, r, acts], q[:, r, np.array(refs)], self.params)
        if self.params.variant == "masked-combination":
            avail = np.array([self._available(batch.enabled[i]) for i in rows])
            idx = np.arange(n_comb)[:, None] & avail[None, :]
            ll = ll[idx, r[None, :]]
        return ll.sum(axis=1)

    def batched(self, runs: int, *, n_states: int, bank, initial_table, requirements,
                **context):
        """This source for ``runs`` runs of the lock-step engine (a tabular bank)."""
        from capframe_plugins.evidence.policy_batched import PolicyArrays

        return PolicyArrays(self, bank, initial_table, requirements, runs, n_states)

    @property
    def gives_factors(self) -> bool:
        """``combinations = "local"``: the session asks for :meth:`log_likelihood_factors`;
        ``all``: for the dense vector, as before factors existed."""
        return self.params.gives_factors

    def log_likelihood_factors(self, batch: EvidenceBatch) -> list:
        """``combinations = "local"``: ``k`` one-capability factors around a reference
        combination (:func:`~capframe_plugins.evidence.policy_local.local_factors`)."""
        if not self.params.gives_factors:
            raise NotImplementedError("combinations = \"all\" gives the dense vector")
        return local_factors(self, batch)

    def log_likelihood(self, batch: EvidenceBatch) -> np.ndarray:
        p = self.params
        if p.gives_factors:  # local factors, expanded for a dense capability model
            return expand(local_factors(self, batch), self.context.capability_space.k)
        if p.repeats == "learned":
            return self._learned(batch)
        if p.repeats == "once":
            batch = self._new_choices(batch)
            if batch is None:
                return np.zeros(self.context.bank.space.n_combinations)
        if p.variant == "paper" and p.min_state_visits == 0:
            table = self._table(None)
            if table is not None:  # the hot path: one gather and a sum
                states = np.asarray(batch.observations, dtype=np.intp)
                return table[:, states, batch.actions].sum(axis=1)
        bank = self.context.bank
        n_comb = bank.space.n_combinations
        actions = batch.actions
        enabled = batch.enabled
        observations = batch.observations
        tabular = bank.tabular is not None
        reliable = self._reliable()  # raises if min_state_visits > 0 and no visit counts
        if tabular or reliable is not None:  # discrete state indices
            observations = np.asarray(observations, dtype=np.intp)
        if reliable is not None:
            keep = reliable[observations]
            if not keep.all():
                observations, actions, enabled = (observations[keep], actions[keep],
                                                  enabled[keep])
                if len(actions) == 0:
                    return np.zeros(n_comb)
        variant = self.params.variant
        if variant == "paper":
            groups = [(None, np.arange(len(actions)))]
        elif enabled.strides[0] == 0 or (enabled == enabled[0]).all():
            groups = [(np.ascontiguousarray(enabled[0]), np.arange(len(actions)))]
        else:
            masks, inverse = np.unique(enabled, axis=0, return_inverse=True)
            groups = [(m, np.flatnonzero(inverse.ravel() == i)) for i, m in enumerate(masks)]
        combos = np.arange(n_comb)
        total = np.zeros(n_comb)
        for mask, rows in groups:
            if tabular:
                table = self._table(mask)  # (C, S, A)
                picked = table[:, observations[rows], actions[rows]]  # (C, r)
            else:
                obs = [observations[i] for i in rows]
                q = bank.values(obs)
                logp = policy_log_probs(q, None if mask is None else mask[None, None, :],
                                        self.params)
                picked = logp[:, np.arange(len(rows)), actions[rows]]
            if variant == "masked-combination":
                picked = picked[combos & self._available(mask)]
            total += picked.sum(axis=1)
        return total


@capframe.hookimpl
def capframe_register_evidence_sources():
    return [ComponentSpec(name="policy", kind="evidence", factory=PolicyEvidence,
                          params=PolicyEvidenceParams,
                          description="paper Eq. 4: greedy actions scored by pre-trained policies")]
