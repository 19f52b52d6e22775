"""The outcome source's model of every combination (or pattern) at every ``(s, a)``:
counts of each outcome, per column, and pooled (:mod:`capframe_plugins.evidence.outcome`)."""

from __future__ import annotations

import math

import numpy as np

from capframe.errors import ConfigError


class OutcomeTable:
    """The model of every combination at every ``(s, a)``: ``entries[s * A + a] = (columns,
    totals, pooled total)``, ``columns[outcome] = (counts per combination, pooled count)``."""

    def __init__(self, n_combinations: int, n_actions: int, key_kind: str):
        self.n_combinations = n_combinations
        self.n_actions = n_actions
        self.key_kind = key_kind
        """``"state-reward"`` (``(s', r, terminated)``), ``"state"`` (``(s', terminated)``)
        or ``"model"`` (``(s', False)``, or ``(-1, True)`` for every terminal step)."""
        self._entries: dict[int, tuple[dict, list[float], float]] | None = {}
        self.columns: dict | None = None
        """The frozen table as arrays (:func:`_columns`; from counts without
        ``pool_equal``): the lock-step engine reads these, ``entries`` is built from them
        when first read."""

    @property
    def entries(self) -> dict[int, tuple[dict, list[float], float]]:
        if self._entries is None:
            self._entries = _entries_of(self.columns, self.key_kind == "state-reward")
        return self._entries

    @entries.setter
    def entries(self, value) -> None:
        self._entries = value

    def key(self, next_state, reward, terminated):
        if self.key_kind == "model":
            return (-1, True) if terminated else (int(next_state), False)
        if self.key_kind == "state":
            return (int(next_state), bool(terminated))
        return (int(next_state), float(reward), bool(terminated))

    def add(self, combination: int, sa: int, key, weight: float) -> None:
        entry = self.entries.get(sa)
        if entry is None:
            entry = self.entries[sa] = ({}, [0.0] * self.n_combinations, [0.0])
        cols, totals, pooled = entry
        col = cols.get(key)
        if col is None:
            col = cols[key] = ([0.0] * self.n_combinations, [0.0])
        col[0][combination] += weight
        col[1][0] += weight
        totals[combination] += weight
        pooled[0] += weight

    def freeze(self) -> "OutcomeTable":
        """Plain tuples and floats, for the hot path."""
        self.entries = {
            sa: ({k: (tuple(v[0]), v[1][0]) for k, v in cols.items()}, tuple(totals), pooled[0])
            for sa, (cols, totals, pooled) in self.entries.items()}
        return self

    @classmethod
    def from_counts(cls, counts, n_actions: int, reward: bool, *, pool_equal: bool = False,
                    alpha: float = 1.0, beta: float = 1.0) -> "OutcomeTable":
        table = cls(counts.n_combinations, n_actions, "state-reward" if reward else "state")
        if not pool_equal:
            table.columns, table.entries = _columns(counts, n_actions, reward), None
            return table
        # sorted: the same table whether the counts were just recorded or loaded from a file
        for (c, s, a, s2, r, t), n in sorted(counts.counts.items()):
            table.add(c, s * n_actions + a, table.key(s2, r, t), float(n))
        table.merge_equal(alpha, beta)
        return table.freeze()

    def merge_equal(self, alpha: float, beta: float) -> None:
        """``pool_equal`` (see :class:`OutcomeEvidenceParams`), on the unfrozen table: at
        each ``(s, a)``, two combinations that differ in one capability are linked when one
        shared Dirichlet-multinomial explains their counts better than two (a Bayes factor
        above 1, the shared prior ``alpha * pool``); every connected group of combinations
        then predicts from its summed counts."""
        n_comb = self.n_combinations
        k = n_comb.bit_length() - 1
        lgamma = math.lgamma
        for cols, totals, pooled in self.entries.values():
            keys = list(cols)
            prior = [alpha * cols[o][1][0] / (pooled[0] + beta) for o in keys]
            a_sum = alpha * pooled[0] / (pooled[0] + beta)  # the novel mass has no counts

            def log_dm(vec):
                out = lgamma(a_sum) - lgamma(a_sum + sum(vec))
                for a_o, n_o in zip(prior, vec):
                    if n_o:
                        out += lgamma(a_o + n_o) - lgamma(a_o)
                return out

            vectors = [[cols[o][0][c] for o in keys] for c in range(n_comb)]
            alone = [log_dm(v) for v in vectors]
            group = list(range(n_comb))

            def root(c):
                while group[c] != c:
                    group[c] = group[group[c]]
                    c = group[c]
                return c

            for c0 in range(n_comb):
                for j in range(k):
                    c1 = c0 | 1 << j
                    if c1 == c0:
                        continue
                    merged = [x + y for x, y in zip(vectors[c0], vectors[c1])]
                    if log_dm(merged) > alone[c0] + alone[c1]:
                        group[root(c1)] = root(c0)
            members: dict[int, list[int]] = {}
            for c in range(n_comb):
                members.setdefault(root(c), []).append(c)
            for same in members.values():
                if len(same) < 2:
                    continue
                total = sum(totals[c] for c in same)
                for o in keys:
                    col = cols[o][0]
                    summed = sum(col[c] for c in same)
                    for c in same:
                        col[c] = summed
                for c in same:
                    totals[c] = total

    @classmethod
    def from_models(cls, models, n_actions: int, strength: float) -> "OutcomeTable":
        """``models[c]``: a :class:`capframe.planning.TabularModel` per combination."""
        table = cls(len(models), n_actions, "model")
        for c, model in enumerate(models):
            table.add_model(model, c, strength)
        return table.freeze()

    def add_model(self, model, column: int, strength: float, actions=None) -> None:
        """``model``'s outcomes (a :class:`capframe.planning.TabularModel`) as ``strength``
        pseudo-observations per ``(s, a)`` into ``column``; only ``actions`` if given."""
        probs = np.asarray(model.probs, dtype=np.float64)
        n, n_a, _ = probs.shape
        if n_a != self.n_actions:
            raise ConfigError(f"outcome evidence: the transition model has {n_a} actions, "
                              f"the task {self.n_actions}")
        if actions is not None:
            keep = np.zeros(n_a, dtype=bool)
            keep[list(actions)] = True
            probs = np.where(keep[None, :, None], probs, 0.0)
        s_idx, a_idx, s2_idx = np.nonzero(probs > 0)
        for s, a, s2 in zip(s_idx.tolist(), a_idx.tolist(), s2_idx.tolist()):
            self.add(column, s * n_a + a, (s2, False), strength * float(probs[s, a, s2]))
        end = 1.0 - probs.sum(axis=2)
        if actions is not None:
            end[:, ~keep] = 0.0
        for s, a in zip(*np.nonzero(end > 1e-12)):
            self.add(column, int(s) * n_a + int(a), (-1, True), strength * float(end[s, a]))


def _columns(counts, n_actions: int, reward: bool) -> dict:
    """The frozen table of ``from_counts`` without ``pool_equal``, computed with numpy: per
    column (an outcome at an ``(s, a)``, in the order ``entries`` lists them: the ``(s,
    a)`` as first seen in sorted counts, then their outcomes as first seen) ``sa``, ``s2``,
    ``r``, ``t``, ``first`` (its first row), ``per_c`` ``(columns, 2**k)`` and ``pooled``;
    per ``(s, a)`` ``totals`` ``(sa, 2**k)`` and ``sa_pooled``. Sums of whole numbers:
    exact in any order, the loop's ``add`` sums."""
    keys, rewards, n = counts.sorted_arrays()
    n_comb, rows = counts.n_combinations, np.arange(len(keys))
    sa = keys[:, 1] * n_actions + keys[:, 2]
    r = rewards if reward else np.zeros(len(keys))
    order = np.lexsort((keys[:, 4], r, keys[:, 3], sa))  # one column's rows together
    o_sa, o_s2, o_r, o_t = sa[order], keys[order, 3], r[order], keys[order, 4]
    new = np.ones(len(order), bool)
    new[1:] = (o_sa[1:] != o_sa[:-1]) | (o_s2[1:] != o_s2[:-1]) | (o_r[1:] != o_r[:-1]) | \
        (o_t[1:] != o_t[:-1])
    col_of = np.empty(len(order), np.int64)
    col_of[order] = np.cumsum(new) - 1
    first = np.full(int(new.sum()), len(keys), np.int64)
    np.minimum.at(first, col_of, rows)
    per_c = np.zeros((len(first), n_comb))
    np.add.at(per_c, (col_of, keys[:, 0]), n.astype(np.float64))
    sa_first = np.full(int(sa.max(initial=0)) + 1, len(keys), np.int64)
    np.minimum.at(sa_first, sa, rows)
    walk = np.lexsort((first, sa_first[sa[first]]))  # entries, then columns, as first seen
    first, per_c = first[walk], per_c[walk]
    totals = np.zeros((len(sa_first), n_comb))
    np.add.at(totals, (sa, keys[:, 0]), n.astype(np.float64))
    return {"sa": sa[first], "s2": keys[first, 3], "r": rewards[first], "t": keys[first, 4],
            "first": first, "per_c": per_c, "pooled": per_c.sum(axis=1), "totals": totals,
            "sa_pooled": totals.sum(axis=1)}


def _entries_of(columns: dict, reward: bool) -> dict:
    """``entries`` of the frozen table :func:`_columns` holds as arrays."""
    entries: dict = {}
    rows, pooled = columns["per_c"].tolist(), columns["pooled"].tolist()
    for sa, s2, r, t, row, m in zip(columns["sa"].tolist(), columns["s2"].tolist(),
                                    columns["r"].tolist(), columns["t"].tolist(), rows, pooled):
        cols = entries.get(sa)
        if cols is None:
            cols = entries[sa] = {}
        cols[(s2, r, bool(t)) if reward else (s2, bool(t))] = (tuple(row), m)
    totals, sa_pooled = columns["totals"], columns["sa_pooled"]
    return {sa: (cols, tuple(totals[sa].tolist()), float(sa_pooled[sa]))
            for sa, cols in entries.items()}
