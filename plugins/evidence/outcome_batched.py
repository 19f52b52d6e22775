"""The outcome source's batched form for the lock-step engine
(:meth:`OutcomeEvidence.batched`): the same predictive as
:meth:`OutcomeEvidence.log_likelihood`, step by step, for many runs at once."""

from __future__ import annotations

import numpy as np


class OutcomeArrays:
    """An outcome source's table (:class:`plugins.evidence.outcome.OutcomeTable`) as dense
    arrays, with each run's online counts."""

    def __init__(self, source, n_states: int, n_actions: int, runs: int):
        table, p = source.table, source.params
        self.source, self.n_states = source, n_states
        self.alpha, self.lapse, self.adapt = p.alpha, p.lapse, p.adapt
        self.keep = 1.0 - p.lapse
        self.kind = table.key_kind
        n_comb = table.n_combinations
        n_sa = n_states * n_actions
        self.totals = np.zeros((n_sa, n_comb))
        self.has = np.zeros(n_sa, dtype=bool)
        self.novel_pool = np.zeros(n_sa)
        self.n_actions = n_actions
        self.seen_sa = np.zeros((runs, n_sa))
        self.novel: dict = {}  # (run, code) -> online count of an outcome not in the table
        if table.columns is not None and self.kind != "model":
            self._from_columns(table.columns, p.beta, runs)
            return
        rewards = sorted({k[1] for cols, _, _ in table.entries.values() for k in cols}
                         ) if self.kind == "state-reward" else []
        self.rewards = np.array(rewards, dtype=np.float64)
        self.n_codes = (n_states + 1) * 2 * max(1, len(rewards))
        codes, counts, pools = [], [], []
        for sa, (cols, totals, pooled) in table.entries.items():
            self.has[sa] = True
            self.totals[sa] = totals
            self.novel_pool[sa] = p.beta / (pooled + p.beta)
            for key, (col_counts, m) in cols.items():
                codes.append(sa * self.n_codes + self._code_of(key))
                counts.append(col_counts)
                pools.append(m / (pooled + p.beta))
        order = np.argsort(codes, kind="stable")
        self.codes = np.array(codes, dtype=np.int64)[order]
        self.counts = np.array(counts, dtype=np.float64).reshape(-1, n_comb)[order]
        self.pools = np.array(pools, dtype=np.float64)[order]
        self.seen = np.zeros((runs, len(self.codes)))  # online counts per column

    def _from_columns(self, cols: dict, beta: float, runs: int) -> None:
        """The same arrays from the table's numpy form (``OutcomeTable.columns``): each
        column's code, counts and pool, sorted by code (codes are distinct)."""
        sa, has = cols["sa"], np.unique(cols["sa"])
        self.rewards = np.unique(cols["r"]) if self.kind == "state-reward" else np.zeros(0)
        self.n_codes = (self.n_states + 1) * 2 * max(1, len(self.rewards))
        code = cols["s2"] * 2 + cols["t"]
        if self.kind == "state-reward":
            code = code * len(self.rewards) + np.searchsorted(self.rewards, cols["r"])
        self.has[has] = True
        self.totals[has] = cols["totals"][has]
        self.novel_pool[has] = beta / (cols["sa_pooled"][has] + beta)
        codes = sa * self.n_codes + code
        order = np.argsort(codes, kind="stable")
        self.codes = codes[order].astype(np.int64)
        self.counts = np.ascontiguousarray(cols["per_c"][order])
        self.pools = (cols["pooled"] / (cols["sa_pooled"][sa] + beta))[order]
        self.seen = np.zeros((runs, len(self.codes)))

    def _code_of(self, key) -> int:
        if self.kind == "model":
            s2, _ = key
            return (s2 if s2 >= 0 else self.n_codes // 2 - 1) * 2
        if self.kind == "state":
            return key[0] * 2 + int(key[1])
        r = int(np.searchsorted(self.rewards, key[1]))
        return (key[0] * 2 + int(key[2])) * len(self.rewards) + r

    def _codes(self, s2, r, t):
        if self.kind == "model":
            return np.where(t, self.n_codes // 2 - 1, s2) * 2, None
        if self.kind == "state":
            return s2 * 2 + t, None
        j = np.minimum(np.searchsorted(self.rewards, r), max(0, len(self.rewards) - 1))
        known = self.rewards[j] == r if len(self.rewards) else np.zeros(len(r), dtype=bool)
        return (s2 * 2 + t) * len(self.rewards) + j, known

    def terms(self, runs, s, a, enabled, s2, r, t) -> np.ndarray:
        """``log P_c(o | s, a)`` of one step of each run in ``runs`` ``(len, 2**k)``; with
        ``adapt``, the step then joins the run's online counts."""
        sa = s * self.n_actions + a
        code, known = self._codes(s2, r, t)
        full = sa * self.n_codes + code
        j = np.minimum(np.searchsorted(self.codes, full), len(self.codes) - 1)
        hit = self.codes[j] == full
        if known is not None:
            hit &= known
        n_comb = self.totals.shape[1]
        out = np.zeros((len(runs), n_comb))
        live = np.flatnonzero(self.has[sa])  # elsewhere: the same for every c (0 added)
        if not len(live):
            return out
        runs_l, sa_l, hit_l, j_l = runs[live], sa[live], hit[live], j[live]
        pool = np.where(hit_l, self.pools[j_l], self.novel_pool[sa_l])
        counts = np.where(hit_l[:, None], self.counts[j_l], 0.0)
        n_o = np.where(hit_l, self.seen[runs_l, j_l], 0.0)
        miss = np.flatnonzero(~hit_l)
        keys = [(int(runs_l[i]), int(full[live[i]])) for i in miss]
        for i, key in zip(miss, keys):
            n_o[i] = self.novel.get(key, 0.0)
        n = self.seen_sa[runs_l, sa_l]
        prior = self.alpha * pool + n_o
        floor = self.lapse * pool
        out[live] = np.log(self.keep * (counts + prior[:, None])
                           / (self.totals[sa_l] + n[:, None] + self.alpha) + floor[:, None])
        if self.adapt:
            self.seen[runs_l[hit_l], j_l[hit_l]] = n_o[hit_l] + 1.0
            for i, key in zip(miss, keys):
                self.novel[key] = n_o[i] + 1.0
            self.seen_sa[runs_l, sa_l] = n + 1.0
        return out

    def informativeness_table(self) -> np.ndarray:
        """``(n_states, n_actions)``: the source's own :meth:`informativeness` everywhere."""
        src = self.source
        cols = src.table.columns
        if cols is not None and src._scopes is None:  # the same arithmetic, as arrays
            alpha, beta = src.params.alpha, src.params.beta
            sa = cols["sa"]
            pool = cols["pooled"] / (cols["sa_pooled"][sa] + beta)
            least = ((cols["per_c"] + (alpha * pool)[:, None])
                     / (cols["totals"][sa] + alpha)).min(axis=1)
            shared = np.zeros(self.n_states * self.n_actions)
            walk = np.lexsort((cols["first"], sa))  # each (s, a)'s outcomes in table order
            np.add.at(shared, sa[walk], least[walk])  # in order, as the loop adds them
            out = np.where(self.has, np.maximum(0.0, 1.0 - shared), 0.0)
            return out.reshape(self.n_states, self.n_actions)
        return np.array([[src.informativeness(s, a) for a in range(self.n_actions)]
                         for s in range(self.n_states)])

    kernel_kind = "outcome"
    """Which term of :mod:`capframe.lockstep.kernel` this form feeds."""

    def kernel_args(self) -> tuple:
        """The tables as the compiled kernel's ``_outcome`` takes them."""
        kind = {"model": 0, "state": 1, "state-reward": 2}[self.kind]
        return (kind, self.n_codes, self.codes, self.counts, self.pools, self.totals,
                self.has, self.novel_pool, self.rewards, self.alpha, self.lapse, self.keep,
                bool(self.adapt), self.n_actions)
