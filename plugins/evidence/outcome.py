r"""Outcome evidence: what followed each action, compared with what each combination's
simulated person does.

The paper's Eq. 2 keeps the transition term ``P(s_i | s_{i-1}, a_i, c)``; its Eq. 3 drops
it as if capabilities did not change what happens. In every task here they do: a person who
can open, opens when asked; a slow person falls behind after a fast move. This source puts
the term back, for every step, exploratory ones included (Alg. 1 drops exploratory
*choices*; what followed them is untainted evidence)::

    L[c] = sum_steps log P_c(o_i | s_i, a_i)        o = (s', r, terminated)

**Where P_c comes from** (``model``):

* ``task``: the task's own :meth:`~capframe.interfaces.Task.transition_model` for each
  combination's simulated person (the parameters pre-training used), as ``strength``
  pseudo-observations per ``(s, a)``. The outcome is ``(s', terminated)``: the model gives
  expected rewards, not their distribution.
* ``counts``: what the simulated persons did in pre-training (the bank records every
  transition of every combination, :mod:`capframe.outcomes`, whatever learner it holds).
  The outcome is ``(s', r, terminated)`` (``reward = false``: ``(s', terminated)``).
* ``auto`` (default): ``task`` when the task declares a model (and it returns one for
  these parameters), else ``counts``.

**The predictive** is a Dirichlet-multinomial per ``(s, a)`` and combination, with a prior
shared across combinations (the pooled counts), and updated by the online person's own
outcomes so far at that ``(s, a)``:

.. code-block:: text

    pool(o)  = M(o) / (M + beta)          (novel o: beta / (M + beta))   M: all combinations
    DM_c(o)  = (N_c(o) + n(o) + alpha pool(o)) / (N_c + n + alpha)       n: online, this (s, a)
    P_c(o)   = (1 - lapse) DM_c(o) + lapse pool(o)

* A rarely seen ``(s, a)`` gives little evidence: with few counts every combination's
  predictive is close to the shared pool.
* Folding in the online outcomes (``adapt``, default on) makes ``L`` the exact sequential
  marginal likelihood of the online data under each hypothesis. Repeating an ``(s, a)``
  where the combinations differ only by the sampling noise of their counts then adds a
  bounded amount of evidence instead of the same biased log-ratio at every visit (which
  grows without bound over a long run), and a person whose rates differ from the
  simulator's (more refusals, more slow steps) moves every hypothesis's predictive towards
  what they really do.
* ``lapse`` mixes in the pool, so one outcome can move the log-odds by at most about
  ``log(1 / lapse)`` and an outcome no simulated person produced (probability 0 under every
  combination) is *smoothed*: it has the same probability under every combination that
  never showed it, and the posterior never empties.

The source needs discrete state indices (the task's ``n_discrete_states``; every learner
in capframe acts on them): a task without them is refused at configuration time.
"""

from __future__ import annotations

import copy
import math

import attrs
import numpy as np

import capframe
from capframe.capabilities import MAX_EXACT_CAPABILITIES
from capframe.errors import ConfigError
from capframe.factors import expand
from capframe.interfaces import EvidenceBatch, EvidenceSource
from capframe.registry import ComponentSpec
from capframe.validators import one_of, positive
from capframe_plugins.evidence.outcome_table import OutcomeTable

__all__ = ["MODELS", "OutcomeEvidence", "OutcomeEvidenceParams", "OutcomeTable"]

MODELS = ("auto", "task", "counts")


def _lapse(instance, attribute, value):
    if not 0.0 < value < 1.0:
        raise ValueError(f"lapse must lie in (0, 1), got {value!r}")


@attrs.frozen
class OutcomeEvidenceParams:
    """Where the outcome model comes from, and its Dirichlet prior."""

    model: str = attrs.field(default="auto", validator=one_of(MODELS))
    """``task`` (the task's transition model), ``counts`` (pre-training counts) or ``auto``
    (``task`` when the task declares a model, else ``counts``)."""
    alpha: float = attrs.field(default=1.0, validator=positive)
    """Strength of the shared prior in each combination's Dirichlet (pseudo-observations)."""
    beta: float = attrs.field(default=1.0, validator=positive)
    """Pseudo-observations of an outcome never seen in pre-training, in the shared pool."""
    lapse: float = attrs.field(default=0.05, validator=_lapse)
    """Weight of the shared pool mixed into every combination's predictive: bounds what one
    outcome can do, and smooths outcomes no simulated person produced."""
    strength: float = attrs.field(default=100.0, validator=positive)
    """``model = task`` only: pseudo-observations per ``(s, a)`` the model stands for."""
    adapt: bool = True
    """Update each ``(s, a)``'s predictive with the online outcomes seen there (the
    sequential marginal likelihood; see the module docstring)."""
    reward: bool = True
    """``model = counts`` only: the reward is part of the outcome."""
    pool_equal: bool = False
    """``model = counts`` only: per ``(s, a)`` and capability, merge the counts of every two
    combinations that differ only in that capability when a Dirichlet-multinomial Bayes
    factor finds one shared outcome distribution likelier than two. Combinations that
    behave alike then predict alike, so the sampling noise of their counts is no evidence;
    a capability that no outcome depends on stays at its prior instead of drifting with
    that noise (off by default: docs/estimator.md measures it)."""

    tables: str = attrs.field(default="auto", validator=one_of(("auto", "combination",
                                                                "pattern")))
    """``combination``: a predictive per combination (``2**k`` columns per ``(s, a)``);
    ``pattern``: one per pattern of ``C(a)`` (``2**|C(a)|``; combinations that agree on
    ``C(a)`` predict alike, as the declared ``C(a)`` says they act alike), expanded to
    ``2**k`` for a dense model; ``auto``: ``pattern`` under a factored capability model,
    else ``combination``."""

    def config_problems(self, task) -> list[str]:
        """What this configuration needs of ``task`` and it lacks (checked before anything
        runs)."""
        problems = []
        if not getattr(task, "n_discrete_states", 0):
            problems.append(f"outcome evidence needs a task with discrete state indices "
                            f"(n_discrete_states > 0); {type(task).__name__} has none")
        if self.model == "task" and not _declares_model(task):
            problems.append(f"model = \"task\" needs the task's transition_model(); "
                            f"{type(task).__name__} declares none (use \"counts\" or \"auto\")")
        k = task.capability_space.k
        if self.tables == "combination" and k > MAX_EXACT_CAPABILITIES:
            problems.append(f"tables = \"combination\" keeps 2**{k} columns per state and "
                            f"action at k = {k} (at most k = {MAX_EXACT_CAPABILITIES}); use "
                            "\"pattern\" or \"auto\" with a task that declares "
                            "has_factored_outcomes")
        return problems

    def designed_bank_problems(self, task) -> list[str]:
        """With a designed bank, pre-training counted only its persons: counts per
        combination would leave every other combination at the shared pool. Counts per
        pattern of ``C(a)`` (a task with ``has_factored_outcomes``) cover them all."""
        counts = self.model == "counts" or (self.model == "auto" and not _declares_model(task))
        if not counts:
            return []
        if self.tables == "combination" or not getattr(task, "has_factored_outcomes", False):
            return ["outcome counts from a designed bank cover only its persons, not every "
                    "combination: give the task has_factored_outcomes (counts per pattern "
                    "of C(a)) or a transition_model(), or set pretrain.combinations = "
                    "\"all\""]
        return []


class OutcomeEvidence(EvidenceSource):
    """``log P_c(s', r, done | s, a)`` for every step (see the module docstring)."""

    name = "outcome"
    reads = frozenset({"outcomes", "exploratory"})

    def __init__(self, params: OutcomeEvidenceParams | None = None):
        self.params = params or OutcomeEvidenceParams()
        self.table: OutcomeTable | None = None
        self._online: dict = {}
        self._scopes = None
        """Bound for a factored model: per action, ``C(a)``'s capability indices."""

    # -- binding --------------------------------------------------------------------------
    def bind(self, context) -> None:
        super().bind(context)
        self._scopes = None
        tables = self.params.tables
        designed = getattr(context.bank, "combinations", None) is not None and \
            self._model_kind(context) == "counts"  # counts of the designed persons only
        refused = self.params.designed_bank_problems(context.task) if designed else []
        if refused:
            raise ConfigError(f"evidence 'outcome': {refused[0]}")
        if tables == "pattern" or (tables == "auto" and (
                getattr(context, "factored", False) or designed)):
            from capframe_plugins.evidence.outcome_factored import pattern_table

            self.table, self._scopes = pattern_table(self, context)
        else:
            self.table = self._table_for(context)
        self._online = {}
        self._info = {}
        self._n = context.capability_space.n_combinations

    def _model_kind(self, context) -> str:
        task = context.task
        kind = self.params.model
        if kind == "auto":
            kind = "task" if task is not None and _declares_model(task) else "counts"
        return kind

    def _table_for(self, context) -> OutcomeTable:
        task = needs_states(context)
        kind = self._model_kind(context)
        p = self.params
        if context.capability_space.k > MAX_EXACT_CAPABILITIES:  # 2**k simulated persons
            raise ConfigError(f"evidence 'outcome': a table per combination at k = "
                              f"{context.capability_space.k}; use tables = \"pattern\"")
        cache_key = ("outcome-table", kind, p.strength, p.reward, p.pool_equal, p.alpha,
                     p.beta)
        bank = context.bank
        cache = getattr(bank, "cache", None) if bank is not None else None
        if cache is not None and cache_key in cache:
            return cache[cache_key]
        n_actions = context.n_actions
        table = None
        if kind == "task":
            if not _declares_model(task):
                raise ConfigError(
                    f"evidence 'outcome' with model = \"task\" needs the task's "
                    f"transition_model(); {type(task).__name__} declares none. Use "
                    "model = \"counts\" (pre-training counts) or \"auto\"")
            space = context.capability_space
            models = []
            for c in range(space.n_combinations):
                model = _simulated_person(context, c).transition_model()
                if model is None:
                    if p.model == "auto":  # declared but not for these parameters: counts
                        models = None
                        break
                    raise ConfigError(
                        f"evidence 'outcome' with model = \"task\": "
                        f"{type(task).__name__}.transition_model() returned None for "
                        f"{space.combination_name(c)!r}; use model = \"counts\" or \"auto\"")
                models.append(model)
            if models is not None:
                table = OutcomeTable.from_models(models, n_actions, p.strength)
        if table is None:
            counts = getattr(bank, "outcomes", None) if bank is not None else None
            if counts is None:
                where = "no policy bank" if bank is None else "a policy bank without outcome " \
                    "counts (saved before capframe recorded them, or built by hand)"
                raise ConfigError(
                    f"evidence 'outcome' with model = \"counts\" needs the pre-training "
                    f"counts of a policy bank; this session has {where}. Pre-train again "
                    f"(capframe pretrain / run without --bank), or use model = \"task\" "
                    f"with a task that declares transition_model()")
            if counts.n_combinations != context.capability_space.n_combinations:
                raise ConfigError(f"outcome counts cover {counts.n_combinations} "
                                  f"combinations, the task "
                                  f"{context.capability_space.n_combinations}")
            table = OutcomeTable.from_counts(counts, n_actions, p.reward,
                                             pool_equal=p.pool_equal, alpha=p.alpha,
                                             beta=p.beta)
        if cache is not None:
            cache[cache_key] = table
        return table

    def informativeness(self, state, action: int) -> float:
        """How much the simulated persons' outcomes of ``action`` in ``state`` differ: ``1 -
        sum_o min_c P_c(o)`` under the pre-training predictives (0: every combination does
        the same there, so trying it tells nothing; near 1: they never agree). Where the
        agent probes a masked action (``agent.probe``), it probes where this is high."""
        memo = self._info
        sa = int(state) * self.table.n_actions + int(action)
        v = memo.get(sa)
        if v is None:
            entry = self.table.entries.get(sa)
            if entry is None:
                v = 0.0
            else:
                cols, totals, pooled = entry
                alpha, beta = self.params.alpha, self.params.beta
                width = len(totals) if self._scopes is None else \
                    1 << len(self._scopes[int(action)])
                shared = 0.0
                for counts, m in cols.values():
                    pool = m / (pooled + beta)
                    shared += min((n + alpha * pool) / (t + alpha)
                                  for n, t in zip(counts[:width], totals[:width]))
                v = max(0.0, 1.0 - shared)
            memo[sa] = v
        return v

    def batched(self, runs: int, *, n_states: int, **context):
        """This source for ``runs`` runs of the lock-step engine (unbound state cleared)."""
        from capframe_plugins.evidence.outcome_batched import OutcomeArrays

        return OutcomeArrays(self, n_states, self.table.n_actions, runs)

    # -- scoring --------------------------------------------------------------------------
    def _steps(self, batch: EvidenceBatch):
        """Per step with a model entry: ``(action, counts, totals, prior, floor, n)``, the
        terms of ``P_c(o) = keep (counts[c] + prior) / (totals[c] + n + alpha) + floor``
        for its outcome ``o``; the online counts are updated after each yield
        (``adapt``)."""
        table = self.table
        if table is None:
            raise ConfigError("evidence 'outcome' was not bound to a task (Session binds it)")
        if not batch.has_outcomes:
            raise ConfigError("evidence 'outcome' needs batches with next states and rewards "
                              "(Session.observe(..., next_observation=..., reward=...))")
        p = self.params
        alpha, beta, lapse, adapt = p.alpha, p.beta, p.lapse, p.adapt
        entries, n_actions, key_of = table.entries, table.n_actions, table.key
        online = self._online
        zeros = (0.0,) * table.n_combinations
        for s, a, s2, r, t in zip(batch.observations, batch.actions.tolist(),
                                  batch.next_observations, batch.rewards.tolist(),
                                  batch.terminated.tolist()):
            sa = int(s) * n_actions + a
            entry = entries.get(sa)
            if entry is None:  # no simulated person ever did this: the same for every c
                continue
            cols, totals, pooled = entry
            key = key_of(s2, r, t)
            col = cols.get(key)
            if col is None:
                counts, pool = zeros, beta / (pooled + beta)
            else:
                counts, pool = col[0], col[1] / (pooled + beta)
            seen = online.get(sa)
            if seen is None:
                n_o = n = 0.0
            else:
                n_o, n = seen[0].get(key, 0.0), seen[1]
            yield a, counts, totals, alpha * pool + n_o, lapse * pool, n
            if adapt:
                if seen is None:
                    seen = online[sa] = [{}, 0.0]
                seen[0][key] = n_o + 1.0
                seen[1] = n + 1.0

    def log_likelihood(self, batch: EvidenceBatch) -> np.ndarray:
        if self._scopes is not None:  # bound for a factored model: tables per pattern
            return expand(self.log_likelihood_factors(batch), self.context.capability_space.k)
        keep, alpha = 1.0 - self.params.lapse, self.params.alpha
        n_comb = self._n
        total = [0.0] * n_comb
        log = math.log
        for _a, counts, totals, prior, floor, n in self._steps(batch):
            for c in range(n_comb):
                total[c] += log(keep * (counts[c] + prior) / (totals[c] + n + alpha) + floor)
        return np.array(total)

    def log_likelihood_factors(self, batch: EvidenceBatch) -> list:
        """One factor per requirement set ``C(a)`` met in the batch, over its patterns
        (a step of an action that requires nothing is the same for every person); with
        ``tables = "combination"``, the dense vector as one factor."""
        if self._scopes is None:  # tables per combination: one factor over every capability
            k = self.context.capability_space.k
            return [(tuple(range(k)), self.log_likelihood(batch))]
        keep, alpha = 1.0 - self.params.lapse, self.params.alpha
        scopes = self._scopes
        out: dict[tuple, list[float]] = {}
        log = math.log
        for a, counts, totals, prior, floor, n in self._steps(batch):
            scope = scopes[a]
            if not scope:
                continue
            acc = out.get(scope)
            if acc is None:
                acc = out[scope] = [0.0] * (1 << len(scope))
            for c in range(len(acc)):
                acc[c] += log(keep * (counts[c] + prior) / (totals[c] + n + alpha) + floor)
        return [(scope, np.array(v)) for scope, v in out.items()]


def needs_states(context):
    """The context's task, which must have discrete state indices."""
    task = context.task
    if task is None or not getattr(task, "n_discrete_states", 0):
        raise ConfigError(
            "evidence 'outcome' needs a task with discrete state indices "
            f"(n_discrete_states > 0); {type(task).__name__ if task else 'no task'} has "
            "none")
    return task


def _declares_model(task) -> bool:
    """Whether the task overrides :meth:`Task.transition_model`."""
    from capframe.interfaces import Task

    method = getattr(type(task), "transition_model", None)
    return method is not None and method is not Task.transition_model


def _simulated_person(context, combination: int):
    """The pre-training simulator's task with a fixed person of ``combination``."""
    if context.simulator is not None:
        task = context.simulator(combination)
    else:  # outside an experiment: the session's task, with that person
        task = copy.deepcopy(context.task)
        task.set_capabilities(combination)
    task.reset_index(seed=0)  # the person's combination takes effect at a reset
    return task


@capframe.hookimpl
def capframe_register_evidence_sources():
    return [ComponentSpec(name="outcome", kind="evidence", factory=OutcomeEvidence,
                          params=OutcomeEvidenceParams,
                          description="what followed each action, against each combination's "
                                      "simulated person (pre-training counts or the task's "
                                      "model)")]
