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

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from capframe.capabilities import CapabilitySpace, enabled_from_marginals
from capframe.errors import ConfigError, EvidenceError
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


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _index(value: Any, name: str, n: int) -> None:
    """Raise the :class:`EvidenceError` for ``value``, which failed the fast check for an
    index in ``0..n - 1``; return if it is valid after all (a numpy integer)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise EvidenceError(f"observe: {name} must be an integer index in 0..{n - 1}, got "
                            f"{_short(value)} ({type(value).__name__})")
    if not 0 <= value < n:
        raise EvidenceError(f"observe: {name} {value!r} is out of range; valid: 0..{n - 1}")


def _flags(**flags: Any) -> None:
    for name, value in flags.items():
        if not isinstance(value, (bool, np.bool_)):
            raise EvidenceError(f"observe: {name} must be a bool (True or False), got "
                                f"{_short(value)} ({type(value).__name__})")


def _real(value: Any) -> None:
    ok = not isinstance(value, (bool, np.bool_)) and \
        isinstance(value, (int, float, np.integer, np.floating))
    if ok:
        try:
            ok = math.isfinite(float(value))
        except OverflowError:  # an int beyond the float range
            ok = False
    if not ok:
        raise EvidenceError(f"observe: reward must be a finite real number, got "
                            f"{_short(value)} ({type(value).__name__})")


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
        self.sources = list(sources)
        self.weights = _weights(weights, len(self.sources))
        """Tempering per source: ``log post = log prior + sum_s w_s L_s``."""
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
                                      requirements=self.requirements)
        for src in self.sources:
            src.bind(context)
        self.n_states = _n_states(n_states, context)
        """Observations (and next observations) must be integer state indices in
        ``0..n_states - 1``; 0: observations of any kind, unchecked. Default: the task's
        ``n_discrete_states`` (with :meth:`from_task`), else 0."""
        self._clear_pending()
        self.n_evidence = 0
        """Non-exploratory pairs used as evidence so far (Alg. 1's ``j``)."""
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
                              simulator=simulator, initial_policy=initial_policy)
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
            row = self._as_row(enabled)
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

    def _as_row(self, enabled) -> np.ndarray:
        """``enabled`` (action indices or a bool mask) as a new bool row, checked."""
        n = self.n_actions
        if type(enabled) is list:  # the usual case: Python ints in range
            for a in enabled:
                if type(a) is not int or not 0 <= a < n:
                    break
            else:
                row = np.zeros(n, dtype=bool)
                row[enabled] = True
                return row
        what = (f"observe: enabled must be a sequence of integer action indices in "
                f"0..{n - 1} or a bool mask of length {n}")
        if isinstance(enabled, (str, bytes)) or not isinstance(enabled, (Sequence, np.ndarray)):
            raise EvidenceError(f"{what}, got {type(enabled).__name__} {_short(enabled)}")
        if not isinstance(enabled, np.ndarray):
            bools = [isinstance(a, (bool, np.bool_)) for a in enabled]
            if any(bools) and not all(bools):
                raise EvidenceError(f"{what}, got a mix of bools and integers: "
                                    f"{_short(enabled)}")
        try:
            arr = np.asarray(enabled)
        except (ValueError, TypeError) as exc:  # ragged
            raise EvidenceError(f"{what}, got {_short(enabled)} ({exc})") from None
        if arr.ndim != 1:
            raise EvidenceError(f"{what} (1-d), got shape {arr.shape}")
        if arr.dtype == bool:
            if len(arr) != n:
                raise EvidenceError(f"observe: enabled is a bool mask of length {len(arr)}; "
                                    f"expected length {n} (one entry per action)")
            return arr.copy()
        if arr.size == 0:
            return np.zeros(n, dtype=bool)
        if arr.dtype.kind not in "iu":
            raise EvidenceError(f"{what}; got dtype {arr.dtype}: {_short(enabled)} (a float "
                                "index is never rounded)")
        bad = arr[(arr < 0) | (arr >= n)]
        if bad.size:
            raise EvidenceError(f"observe: enabled holds action index {bad[0].item()!r}, out "
                                f"of range; valid: 0..{n - 1}")
        row = np.zeros(n, dtype=bool)
        row[arr] = True
        return row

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
                              self._extras, exploratory=explored, **outcomes)
        self._clear_pending()
        greedy = None
        total = np.zeros(self.space.n_combinations)
        parts = []
        for i, src in enumerate(self.sources):
            if "exploratory" in self._reads[i]:
                view = batch
            else:  # Alg. 1: the non-exploratory pairs only
                if greedy is None:
                    greedy = batch.greedy()
                view = greedy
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
