"""The online estimator a robot embeds (paper Alg. 1).

A :class:`Session` knows nothing about Q-learning: it collects non-exploratory
state-action pairs, scores each full batch of ``l`` with every evidence source, updates the
capability model (the posterior becomes the next prior) and masks the actions whose required
capabilities have a marginal below the threshold ``d``.

    session = Session.from_task(task, model, [policy_source], threshold=0.5, batch_length=10)
    while running:
        a = choose(s, session.enabled_actions)          # only enabled actions
        session.observe(s, a, exploratory=was_random)   # returns True after an update
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import numpy as np

from capframe.capabilities import CapabilitySpace, enabled_from_marginals
from capframe.errors import ConfigError, EvidenceError
from capframe.factors import DENSE_LIMIT, check_factors, expand, gives_factors
from capframe.session_inputs import _flags, _index, _real, _short, as_row
from capframe.interfaces import CapabilityModel, EvidenceBatch, EvidenceContext, EvidenceSource


def _reads(source: EvidenceSource) -> frozenset[str]:
    """What ``source`` declares it reads (``reads``, and the older ``uses_extras``)."""
    from capframe.interfaces.evidence import READS

    declared = getattr(source, "reads", frozenset())
    if isinstance(declared, str):
        declared = (declared,)
    declared = frozenset(declared)
    unknown = declared - set(READS)
    if unknown:
        raise ConfigError(f"evidence source {getattr(source, 'name', type(source).__name__)!r}"
                          f" declares reads {sorted(unknown)}; valid: {', '.join(READS)}")
    if getattr(source, "uses_extras", False):
        declared |= {"extras"}
    return declared


def _check_scale(sources, k: int) -> None:
    """Beyond ``DENSE_LIMIT`` capabilities every source must give factors."""
    dense = [getattr(s, "name", type(s).__name__) for s in sources if not gives_factors(s)]
    if dense and k > DENSE_LIMIT:
        raise ConfigError(
            f"evidence source(s) {dense} score all 2**{k} combinations (log_likelihood), "
            f"too many at k = {k} (at most {DENSE_LIMIT}); with capability_model = "
            "\"factored\" use sources that give factors over C(a) (log_likelihood_factors), "
            "such as \"outcome\"")


def _weights(weights: Sequence[float] | None, n_sources: int) -> list[float]:
    weights = [1.0] * n_sources if weights is None else [float(w) for w in weights]
    if len(weights) != n_sources or not all(np.isfinite(w) and w > 0 for w in weights):
        raise ConfigError(f"weights must be one positive, finite number per evidence source "
                          f"({n_sources}), got {weights!r}")
    return weights


def _n_states(n_states, context: EvidenceContext) -> int:
    if n_states is None:  # observations are state indices where the task has them
        n_states = int(getattr(context.task, "n_discrete_states", 0) or 0)
    if isinstance(n_states, bool) or not isinstance(n_states, (int, np.integer)) or \
            n_states < 0:
        raise ConfigError(f"n_states must be a non-negative integer (0: observations are "
                          f"not state indices), got {n_states!r}")
    return int(n_states)


class Session:
    """Capability estimation alongside any learner."""

    def __init__(self, space: CapabilitySpace, requirements: np.ndarray, model: CapabilityModel,
                 sources: Sequence[EvidenceSource] = (), *, threshold: float = 0.5,
                 batch_length: int = 10, context: EvidenceContext | None = None,
                 record_contributions: bool = False, weights: Sequence[float] | None = None,
                 n_states: int | None = None):
        if not 0.0 <= threshold <= 1.0:
            raise ConfigError(f"threshold d must lie in [0, 1], got {threshold!r}")
        if not isinstance(batch_length, int) or batch_length < 1:
            raise ConfigError(f"batch_length l must be a positive integer, got {batch_length!r}")
        self.space = space
        self.requirements = np.asarray(requirements, dtype=bool)
        if self.requirements.ndim != 2 or self.requirements.shape[1] != space.k:
            raise ConfigError(f"requirements must be (n_actions, {space.k}), "
                              f"got {self.requirements.shape}")
        self.n_actions = self.requirements.shape[0]
        self.model = model
        self.factored = bool(getattr(model, "factored", False))
        """Whether the model takes factors (:mod:`capframe.factors`), asked of each source."""
        self.sources = list(sources)
        _check_scale(self.sources, space.k)
        self.weights = _weights(weights, len(self.sources))  # log post = log prior + sum w_s L_s
        self._weighted = any(w != 1.0 for w in self.weights)
        self._reads = [_reads(src) for src in self.sources]
        self._informative = [src.informativeness for src in self.sources
                             if callable(getattr(src, "informativeness", None))]
        self.wants_extras = any("extras" in r for r in self._reads)
        """Whether a source reads ``batch.extras`` (then pass the task's cues to observe)."""
        self.wants_outcomes = any("outcomes" in r for r in self._reads)
        """Whether a source reads what followed each action (then pass ``next_observation``,
        ``reward``, ``terminated`` and ``truncated`` to :meth:`observe`)."""
        self.wants_exploratory = any("exploratory" in r for r in self._reads)
        """Whether a source reads exploratory steps too: then every step is recorded and a
        batch completes after ``l`` steps; otherwise after ``l`` non-exploratory pairs."""
        self.threshold = float(threshold)
        self.batch_length = batch_length
        self.record_contributions = record_contributions
        if context is None:  # sources still learn the spaces (and fail early if they need more)
            context = EvidenceContext(capability_space=space, n_actions=self.n_actions,
                                      requirements=self.requirements, factored=self.factored)
        for src in self.sources:
            src.bind(context)
        self.n_states = _n_states(n_states, context)
        """Observations (and next observations) must be integer state indices in
        ``0..n_states - 1``; 0: observations of any kind, unchecked. Default: the task's
        ``n_discrete_states`` (with :meth:`from_task`), else 0."""
        self._clear_pending()
        self.n_evidence = 0  # non-exploratory pairs used as evidence so far (Alg. 1's j)
        self.n_steps = 0
        """Steps recorded so far (with a source that reads exploratory steps: every step;
        otherwise equal to :attr:`n_evidence`)."""
        self.n_updates = 0
        self.contributions: list[dict[str, Any]] = []
        """With ``record_contributions``: per update and source, ``step``, ``source``, its
        weighted vector ``L``, the marginals ``before`` the update, ``alone`` (Bayes on the
        belief before the update with this source's term only; a capability model that does
        more than Bayes, e.g. forgetting, is not replayed) and ``after`` (the model's update
        with all sources)."""
        self._by_pattern: dict[int, tuple[np.ndarray, list[int]]] = {}
        self._greedy = None
        self._refresh_mask()

    @classmethod
    def from_task(cls, task, model: CapabilityModel, sources: Sequence[EvidenceSource] = (),
                  *, bank=None, rng=None, simulator=None, initial_policy=None,
                  **kwargs) -> "Session":
        """A session for ``task``'s spaces; ``rng`` (a numpy Generator) reaches the sources
        as ``context.rng``, ``simulator`` (``combination -> Task``, pre-training's
        simulated person) as ``context.simulator``, ``initial_policy`` (the learner's
        starting values, a copy) as ``context.initial_policy``."""
        ctx = EvidenceContext(capability_space=task.capability_space,
                              n_actions=task.action_space.n, bank=bank, task=task,
                              requirements=task.requirement_matrix, rng=rng,
                              simulator=simulator, initial_policy=initial_policy,
                              factored=bool(getattr(model, "factored", False)))
        return cls(task.capability_space, task.requirement_matrix, model, sources,
                   context=ctx, **kwargs)

    # -- the mask -------------------------------------------------------------------------
    def _refresh_mask(self) -> None:
        self._marginals = self.model.marginals
        est = 0
        for j, m in enumerate(self._marginals.tolist()):
            if m >= self.threshold:
                est |= 1 << j
        self.estimate = est
        """The combination with each capability present iff its marginal >= d."""
        cached = self._by_pattern.get(est)
        if cached is None:  # the mask depends only on which marginals reach d
            mask = enabled_from_marginals(self._marginals, self.requirements, self.threshold)
            mask.flags.writeable = False
            cached = (mask, [int(a) for a in np.flatnonzero(mask)])
            self._by_pattern[est] = cached
        self.enabled_mask, self.enabled_actions = cached
        """``enabled_mask``: bool vector over actions; ``enabled_actions``: their indices
        (the learner chooses only among these). Treat both as read-only."""

    @property
    def marginals(self) -> np.ndarray:
        return self._marginals.copy()

    @property
    def probabilities(self) -> np.ndarray:
        return self.model.probabilities

    def marginal_dict(self) -> dict[str, float]:
        return dict(zip(self.space.names, (float(m) for m in self._marginals)))

    def informativeness(self, state, action: int) -> float:
        """How much trying ``action`` in ``state`` can tell about the person: the largest
        ``informativeness(state, action)`` among the sources that define it (the outcome
        source: how much the simulated persons' outcomes differ there), 1 when none does."""
        values = [f(state, action) for f in self._informative]
        return max(values) if values else 1.0

    # -- evidence -------------------------------------------------------------------------
    def observe(self, observation, action: int, exploratory: bool,
                enabled: Sequence[int] | np.ndarray | None = None, extra: Any = None, *,
                next_observation: Any = None, reward: float | None = None,
                terminated: bool = False, truncated: bool = False) -> bool:
        """Record one step (Alg. 1 lines 4-13). ``enabled``: the actions enabled at choice
        time (indices or a bool mask; default: the current mask; copied, so the caller may
        reuse its list). With a source that reads outcomes (:attr:`wants_outcomes`), pass
        what followed: ``next_observation``, ``reward``, ``terminated``, ``truncated``.
        Exploratory steps are dropped unless a source reads them
        (:attr:`wants_exploratory`). Returns True when this step completed a batch and the
        posterior was updated.

        Every argument is checked first, and a bad one raises :class:`EvidenceError` naming
        it, its value and what is valid, with the pending batch unchanged: ``action`` an
        integer in ``0..n_actions - 1`` (Python or numpy, never a bool or float);
        ``observation`` (and ``next_observation``) the same in ``0..n_states - 1`` when
        :attr:`n_states` is set; ``enabled`` indices in range or a bool mask of length
        ``n_actions``; ``exploratory`` a bool; with :attr:`wants_outcomes`, ``reward`` a
        finite real number and ``terminated`` and ``truncated`` bools (without it they are
        not used, and not checked)."""
        n = self.n_actions
        if type(action) is not int or not 0 <= action < n:
            _index(action, "action", n)
        ns = self.n_states
        if ns and (type(observation) is not int or not 0 <= observation < ns):
            _index(observation, "observation", ns)
        if type(exploratory) is not bool:
            _flags(exploratory=exploratory)
        outcomes = self.wants_outcomes
        # what followed is checked where a source reads it (else unused)
        if outcomes and not self._outcome_ok(exploratory, next_observation, reward,
                                             terminated, truncated):
            return False  # a step that is dropped needs no outcome
        if enabled is None or enabled is self.enabled_actions:
            row = self.enabled_mask  # shared, read-only bool row
        else:
            row = as_row(enabled, self.n_actions)
        if exploratory and not self.wants_exploratory:
            return False
        if outcomes:
            self._next.append(next_observation)
            self._rewards.append(reward)
            self._terminated.append(terminated)
            self._truncated.append(truncated)
        self._obs.append(observation)
        self._actions.append(action)
        self._enabled.append(row)
        self._extras.append(extra)
        self._explored.append(bool(exploratory))
        self.n_steps += 1
        if not exploratory:
            self.n_evidence += 1
            self._pending_greedy += 1
        pending = len(self._actions) if self.wants_exploratory else self._pending_greedy
        if pending >= self.batch_length:
            self.flush()
            return True
        return False

    def _outcome_ok(self, exploratory, next_observation, reward, terminated, truncated
                    ) -> bool:
        """Check what followed a step (see :meth:`observe`); False for a step without one
        that is dropped anyway (exploratory, and no source reads those)."""
        if next_observation is None or reward is None:
            if exploratory and not self.wants_exploratory:
                return False
            names = [getattr(s, "name", type(s).__name__)
                     for s, r in zip(self.sources, self._reads) if "outcomes" in r]
            raise EvidenceError(
                f"evidence source(s) {names} read what followed each action: call "
                "observe(..., next_observation=..., reward=..., terminated=..., "
                "truncated=...)")
        ns = self.n_states
        if ns and (type(next_observation) is not int or not 0 <= next_observation < ns):
            _index(next_observation, "next_observation", ns)
        # x - x is 0.0 for a finite float, NaN for NaN and the infinities
        if type(reward) is not float or reward - reward != 0.0:
            _real(reward)
        if type(terminated) is not bool or type(truncated) is not bool:
            _flags(terminated=terminated, truncated=truncated)
        return True

    def _mask_rows(self) -> np.ndarray:
        first = self._enabled[0]
        if all(e is first for e in self._enabled):
            return np.broadcast_to(first, (len(self._enabled), self.n_actions))
        return np.stack(self._enabled)

    def _clear_pending(self) -> None:
        """A new, empty batch (the lists of the one just scored stay with it)."""
        self._obs: list = []
        self._actions: list[int] = []
        self._enabled: list = []
        self._extras: list = []
        self._next: list = []
        self._rewards: list[float] = []
        self._terminated: list[bool] = []
        self._truncated: list[bool] = []
        self._explored: list[bool] = []
        self._pending_greedy = 0

    def flush(self) -> None:
        """Score the pending pairs now (even if fewer than ``l``) and update."""
        if not self._actions:
            return
        explored = np.array(self._explored, dtype=bool) if self.wants_exploratory else None
        outcomes = {}
        if self.wants_outcomes:
            outcomes = dict(next_observations=tuple(self._next),
                            rewards=np.array(self._rewards, dtype=np.float64),
                            terminated=np.array(self._terminated, dtype=bool),
                            truncated=np.array(self._truncated, dtype=bool))
        batch = EvidenceBatch(self._obs, np.array(self._actions, dtype=np.intp),
                              self._mask_rows(), self.n_evidence - self._pending_greedy,
                              self._extras, exploratory=explored, marginals=self._marginals,
                              **outcomes)
        self._clear_pending()
        if self.factored:
            self._flush_factored(batch)
            return
        total = np.zeros(self.space.n_combinations)
        parts = []
        for i, src in enumerate(self.sources):
            view = self._view(i, batch)
            if len(view) == 0:  # nothing this source reads: no evidence from it
                parts.append((src, np.zeros(self.space.n_combinations)))
                continue
            ll = np.asarray(src.log_likelihood(view), dtype=np.float64)
            self._check(ll, getattr(src, "name", type(src).__name__))
            if self._weighted and self.weights[i] != 1.0:
                ll = self.weights[i] * ll
            total = total + ll
            parts.append((src, ll))
        before = self._marginals if self.record_contributions else None
        log_prior = self.model.log_probabilities if self.record_contributions else None
        self._apply(total, "+".join(getattr(s, "name", "?") for s in self.sources))
        if self.record_contributions:
            after = self._marginals
            for src, ll in parts:
                self.contributions.append({
                    "step": self.n_evidence, "source": getattr(src, "name", "?"), "L": ll,
                    "before": before, "alone": self._marginals_of(log_prior + ll),
                    "after": after})

    def _view(self, i: int, batch: EvidenceBatch) -> EvidenceBatch:
        """What source ``i`` reads of ``batch``: all of it, or (Alg. 1) the
        non-exploratory pairs only."""
        if "exploratory" in self._reads[i]:
            return batch
        if self._greedy is None or self._greedy[0] is not batch:
            self._greedy = (batch, batch.greedy())
        return self._greedy[1]

    def _flush_factored(self, batch: EvidenceBatch) -> None:
        """The factored model's update: every source's factors (a source without
        ``log_likelihood_factors`` gives its dense vector as one factor over every
        capability, small k only), tempered, in one :meth:`update_factors`."""
        k = self.space.k
        every = tuple(range(k))
        factors, parts = [], []
        for i, src in enumerate(self.sources):
            view = self._view(i, batch)
            name = getattr(src, "name", type(src).__name__)
            if len(view) == 0:
                parts.append((src, []))
                continue
            if gives_factors(src):
                got = check_factors(src.log_likelihood_factors(view), k, name, self.n_evidence)
            else:
                ll = np.asarray(src.log_likelihood(view), dtype=np.float64)
                self._check(ll, name)
                got = [(every, ll)]
            if self._weighted and self.weights[i] != 1.0:
                got = [(scope, self.weights[i] * t) for scope, t in got]
            factors.extend(got)
            parts.append((src, got))
        before = self._marginals if self.record_contributions else None
        snapshot = copy.deepcopy(self.model) if self.record_contributions else None
        names = "+".join(getattr(s, "name", "?") for s in self.sources)
        self.add_factors(factors, names, checked=True)
        if self.record_contributions:
            for src, got in parts:
                alone = copy.deepcopy(snapshot)
                alone.update_factors(got)
                self.contributions.append({
                    "step": self.n_evidence, "source": getattr(src, "name", "?"),
                    "L": got, "before": before, "alone": alone.marginals,
                    "after": self._marginals})

    def add_factors(self, factors, source: str = "external", *, checked: bool = False
                    ) -> None:
        """Add evidence as factors ``(scope, table)`` (:mod:`capframe.factors`), checked
        (unless ``checked``: they were), immediately: multiplied into a factored model as
        they are, expanded into ``2**k`` numbers for a dense one."""
        if not checked:
            factors = check_factors(factors, self.space.k, source, self.n_evidence)
        try:
            if self.factored:
                self.model.update_factors(factors)
            else:
                self.model.update(expand(factors, self.space.k))
        except EvidenceError as exc:
            raise EvidenceError(f"evidence from {source!r} at step {self.n_evidence}: {exc}"
                                ) from None
        self.n_updates += 1
        self._refresh_mask()

    def _marginals_of(self, log_p: np.ndarray) -> np.ndarray:
        """Marginals of an unnormalised log belief (what one source alone would make)."""
        top = log_p.max()
        if not np.isfinite(top):
            return np.full(self.space.k, np.nan)
        p = np.exp(log_p - top)
        return p @ self.space.bits / p.sum()

    def add_evidence(self, log_likelihood: np.ndarray, source: str = "external") -> None:
        """Add a log-likelihood vector from outside (e.g. a detector), immediately: one real
        number per combination (float or integer dtype; finite, or ``-inf`` to rule a
        combination out; NaN and ``+inf`` are refused, as are strings, bools and complex
        numbers, never parsed). The pending batch is not touched."""
        if not isinstance(source, str):
            raise EvidenceError(f"add_evidence: source must be a name (str), got "
                                f"{_short(source)}")
        try:
            arr = np.asarray(log_likelihood)
        except (ValueError, TypeError) as exc:  # ragged
            raise EvidenceError(f"add_evidence from {source!r}: log_likelihood must be "
                                f"{self.space.n_combinations} real numbers, got "
                                f"{_short(log_likelihood)} ({exc})") from None
        if arr.dtype.kind not in "iuf":
            raise EvidenceError(f"add_evidence from {source!r}: log_likelihood must hold real "
                                f"numbers (a float or integer dtype), got dtype {arr.dtype}: "
                                f"{_short(log_likelihood)}")
        ll = arr.astype(np.float64)
        self._check(ll, source)
        self._apply(ll, source)

    def _check(self, ll: np.ndarray, source: str) -> None:
        n = self.space.n_combinations
        if ll.shape != (n,):
            raise EvidenceError(f"evidence source {source!r} at step {self.n_evidence} returned "
                                f"shape {ll.shape}, expected ({n},)")
        if not np.isfinite(ll).all():  # -inf alone is allowed
            if np.isnan(ll).any() or (ll == np.inf).any():
                raise EvidenceError(f"evidence source {source!r} at step {self.n_evidence} "
                                    "returned NaN or +inf; the posterior is unchanged")

    def _apply(self, ll: np.ndarray, source: str) -> None:
        try:
            self.model.update(ll)
        except EvidenceError as exc:
            raise EvidenceError(f"evidence from {source!r} at step {self.n_evidence}: {exc}"
                                ) from None
        self.n_updates += 1
        self._refresh_mask()
