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
        self.entries: dict[int, tuple[dict, list[float], float]] = {}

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
        # sorted: the same table whether the counts were just recorded or loaded from a file
        for (c, s, a, s2, r, t), n in sorted(counts.counts.items()):
            table.add(c, s * n_actions + a, table.key(s2, r, t), float(n))
        if pool_equal:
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
