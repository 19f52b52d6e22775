"""The outcome source's tables per pattern of ``C(a)``, for a factored capability model.

In a task that declares ``has_factored_outcomes``, what follows action ``a`` depends only
on the capabilities in ``C(a)`` (the task kit checks it), so the predictive of every combination with the same
pattern on ``C(a)`` is the same: one column per pattern, ``2**|C(a)|`` of them, instead of
one per combination. The columns come from:

* ``task``: the task's transition model of one simulated person per requirement set and
  pattern (the capabilities outside the set present): ``sum_R 2**|R|`` models over the
  distinct requirement sets ``R``, not ``2**k``;
* ``counts``: the pre-training counts of every simulated person, each added to the column
  of its pattern on ``C(a)`` (persons who differ only outside ``C(a)`` pool their counts;
  ``pool_equal`` has nothing left to merge).

A task that does not declare it (the paper's three: a slow person lags on every move) gets
one table over every capability per action: the combination tables again, and under the
factored model one exact block of all ``k`` (``k <= max_block``).
"""

from __future__ import annotations

import numpy as np

from capframe.errors import ConfigError
from capframe.factors import with_pattern


def _pattern(combination: int, scope: tuple[int, ...]) -> int:
    return sum(1 << b for b, j in enumerate(scope) if combination >> j & 1)


def outcome_scopes(task, requirements) -> list[tuple[int, ...]]:
    """Per action, the capabilities its outcome may depend on: ``C(a)`` for a task that
    declares ``has_factored_outcomes``, else every capability."""
    req = np.asarray(requirements, dtype=bool)
    if getattr(task, "has_factored_outcomes", False):
        return [tuple(np.flatnonzero(row).tolist()) for row in req]
    return [tuple(range(req.shape[1]))] * len(req)


def pattern_table(source, context):
    """``(OutcomeTable, scopes)``: the table whose column at ``(s, a)`` is a pattern of
    ``scopes[a]`` (the capability indices of ``C(a)``, increasing)."""
    from capframe_plugins.evidence.outcome import _simulated_person, needs_states
    from capframe_plugins.evidence.outcome_table import OutcomeTable

    task = needs_states(context)
    req = np.asarray(context.requirements, dtype=bool)
    k = req.shape[1]
    scopes = outcome_scopes(task, req)
    width = 1 << max(len(s) for s in scopes)
    kind, p = source._model_kind(context), source.params
    key = ("outcome-patterns", kind, p.strength, p.reward, p.alpha, p.beta)
    cache = getattr(context.bank, "cache", None) if context.bank is not None else None
    if cache is not None and key in cache:
        return cache[key], scopes
    table = None
    if kind == "task":
        table = OutcomeTable(width, context.n_actions, "model")
        for scope in sorted(set(scopes)):
            actions = [a for a, s in enumerate(scopes) if s == scope]
            for pattern in range(1 << len(scope)):
                model = _simulated_person(context, with_pattern(scope, pattern, k)
                                          ).transition_model()
                if model is None:
                    if p.model == "auto":
                        table = None
                        break
                    raise ConfigError(f"evidence 'outcome' with model = \"task\": "
                                      f"{type(task).__name__}.transition_model() returned "
                                      "None; use model = \"counts\" or \"auto\"")
                table.add_model(model, pattern, p.strength, actions)
            if table is None:
                break
    if table is None:
        table = _from_counts(context, scopes, width, p.reward)
    table.freeze()
    if cache is not None:
        cache[key] = table
    return table, scopes


def _from_counts(context, scopes, width: int, reward: bool):
    from capframe_plugins.evidence.outcome_table import OutcomeTable

    bank = context.bank
    counts = getattr(bank, "outcomes", None) if bank is not None else None
    if counts is None:
        raise ConfigError("evidence 'outcome' with model = \"counts\" needs the pre-training "
                          "counts of a policy bank; pre-train again, or use model = \"task\" "
                          "with a task that declares transition_model()")
    n_actions = context.n_actions
    table = OutcomeTable(width, n_actions, "state-reward" if reward else "state")
    for (c, s, a, s2, r, t), n in sorted(counts.counts.items()):
        table.add(_pattern(c, scopes[a]), s * n_actions + a, table.key(s2, r, t), float(n))
    return table
