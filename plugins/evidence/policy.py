"""Policy evidence (paper Eq. 4): how likely each combination's pre-trained policy makes the
non-exploratory actions the online learner chose.

``L[c] = sum_i log pi*(a_i | s_i, c)``, where ``pi*`` is derived from the pre-trained action
values ``Q*(s, . | c)`` by a strictly positive *likelihood model*, so that one off-policy
action never zeroes a hypothesis:

* ``boltzmann`` (default): ``pi* = (1 - epsilon) softmax(Q*/temperature) + epsilon/|A|``.
* ``epsilon-greedy``: ``pi* = (1 - epsilon) [a in argmax Q*]/|argmax| + epsilon/|A|``.
  With ``tolerance`` > 0 every action within ``tolerance`` of the best counts as greedy
  (near-ties carry no evidence: only actions clearly worse under a combination do).

Defaults: ``temperature = 1`` (in reward units: an action worth one step less is e times
less likely) and ``epsilon = 0.05``.

Two variants of the action set ``A``:

* ``mask_aware = false`` (the paper's, the reproduction setting): ``pi*`` over *all*
  actions. Once an action is masked, the learner picks among fewer, and scoring that choice
  against a policy that would have taken the masked action confirms the mask (DESIGN.md §1).
* ``mask_aware = true``: ``pi*`` renormalised over the actions that were enabled when the
  choice was made.
"""

from __future__ import annotations

import attrs
import numpy as np

import capframe
from capframe.errors import ConfigError
from capframe.interfaces import EvidenceBatch, EvidenceSource
from capframe.registry import ComponentSpec
from capframe.validators import non_negative, open_unit_interval, positive

LIKELIHOODS = ("boltzmann", "epsilon-greedy")


def _likelihood(instance, attribute, value):
    if value not in LIKELIHOODS:
        raise ValueError(f"likelihood must be one of {list(LIKELIHOODS)}, got {value!r}")


@attrs.frozen
class PolicyEvidenceParams:
    """Likelihood model of the pre-trained policies."""

    likelihood: str = attrs.field(default="boltzmann", validator=_likelihood)
    """``boltzmann`` or ``epsilon-greedy``."""
    temperature: float = attrs.field(default=1.0, validator=positive)
    """Boltzmann temperature, in reward units."""
    epsilon: float = attrs.field(default=0.05, validator=open_unit_interval)
    """Weight of the uniform mixture; keeps every action's probability above epsilon/|A|."""
    tolerance: float = attrs.field(default=0.0, validator=non_negative)
    """``epsilon-greedy`` only: actions within this many reward units of the best are all
    greedy."""
    mask_aware: bool = False
    """Renormalise over the actions enabled at choice time (see module docstring)."""
    weight: float = attrs.field(default=1.0, validator=positive)
    """Tempering: the log-likelihood is multiplied by this."""
    min_state_visits: int = attrs.field(default=0, validator=non_negative)
    """Score a pair only where every pre-trained policy was updated at least this many
    times in that state (tabular banks that record visits); elsewhere the pre-trained
    values are partly initial values, and their Boltzmann policy is confidently arbitrary.
    0 (default, the paper) scores every pair."""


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
    probs = (1.0 - p.epsilon) * core + p.epsilon / n
    with np.errstate(divide="ignore"):
        return np.where(enabled, np.log(probs), -np.inf)


class PolicyEvidence(EvidenceSource):
    """Eq. 4 scored against the bank's policies."""

    name = "policy"

    def __init__(self, params: PolicyEvidenceParams | None = None):
        self.params = params or PolicyEvidenceParams()
        self._tables: dict[bytes, np.ndarray] = {}
        self._reliable_states: np.ndarray | None = None

    def bind(self, context) -> None:
        if context.bank is None:
            raise ConfigError("the 'policy' evidence source needs a policy bank (pre-training)")
        super().bind(context)
        self._tables = {}
        self._reliable_states = None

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

    def log_likelihood(self, batch: EvidenceBatch) -> np.ndarray:
        actions = batch.actions
        if self.context.bank.tabular is not None:
            states = np.asarray(batch.observations, dtype=np.intp)
            reliable = self._reliable()
            if reliable is not None:
                keep = reliable[states]
                if not keep.all():
                    states, actions = states[keep], actions[keep]
                    batch = EvidenceBatch(observations=states, actions=actions,
                                          enabled=batch.enabled[keep], step=batch.step)
                    if len(actions) == 0:
                        return np.zeros(self.context.bank.space.n_combinations)
            if not self.params.mask_aware:
                picked = self._table(None)[:, states, actions]
            else:
                enabled = batch.enabled
                if enabled.strides[0] == 0 or (enabled == enabled[0]).all():
                    picked = self._table(np.ascontiguousarray(enabled[0]))[:, states, actions]
                    return self.params.weight * picked.sum(axis=1)
                picked = np.empty((self.context.bank.space.n_combinations, len(actions)))
                masks, inverse = np.unique(enabled, axis=0, return_inverse=True)
                for m, mask in enumerate(masks):
                    rows = np.flatnonzero(inverse.ravel() == m)
                    picked[:, rows] = self._table(mask)[:, states[rows], actions[rows]]
            return self.params.weight * picked.sum(axis=1)
        q = self.context.bank.values(batch.observations)  # (C, l, A)
        enabled = batch.enabled[None, :, :] if self.params.mask_aware else None
        logp = policy_log_probs(q, enabled, self.params)
        picked = logp[:, np.arange(len(actions)), actions]  # (C, l)
        return self.params.weight * picked.sum(axis=1)


def _factory(params: PolicyEvidenceParams) -> PolicyEvidence:
    return PolicyEvidence(params)


@capframe.hookimpl
def capframe_register_evidence_sources():
    return [ComponentSpec(name="policy", kind="evidence", factory=_factory,
                          params=PolicyEvidenceParams,
                          description="paper Eq. 4: greedy actions scored by pre-trained policies")]
