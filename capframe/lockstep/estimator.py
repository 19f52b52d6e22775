"""Many sessions as arrays: the recommended estimator (outcome evidence at every step,
policy evidence from learned choices) and the paper's (policy evidence at every greedy
pair), with the exact joint posterior, for ``R`` runs at once.

Each run is the same computation as one :class:`~capframe.session.Session` with those
sources (see :mod:`plugins.evidence.outcome`, :mod:`plugins.evidence.policy` and
:mod:`plugins.models.joint`): its batch of ``l`` steps, its sources' log-likelihoods summed
in the same step order, the update of ``(R, 2**k)`` log posteriors, the marginals and the
masks. Only the floating-point rounding can differ (numpy's ``log`` and sums instead of
the scalar path's ``math.log`` and ``math.fsum``).
"""

from __future__ import annotations

import numpy as np

from capframe.session import Session


class OutcomeArrays:
    """An outcome source's table (:class:`plugins.evidence.outcome.OutcomeTable`) as dense
    arrays, with each run's online counts."""

    def __init__(self, source, n_states: int, n_actions: int, runs: int):
        table, p = source.table, source.params
        self.alpha, self.lapse, self.adapt = p.alpha, p.lapse, p.adapt
        self.keep = 1.0 - p.lapse
        self.kind = table.key_kind
        n_comb = table.n_combinations
        rewards = sorted({k[1] for cols, _, _ in table.entries.values() for k in cols}
                         ) if self.kind == "state-reward" else []
        self.rewards = np.array(rewards, dtype=np.float64)
        self.n_codes = (n_states + 1) * 2 * max(1, len(rewards))
        n_sa = n_states * n_actions
        self.totals = np.zeros((n_sa, n_comb))
        self.has = np.zeros(n_sa, dtype=bool)
        self.novel_pool = np.zeros(n_sa)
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
        self.seen_sa = np.zeros((runs, n_sa))
        self.novel: dict = {}  # (run, code) -> online count of an outcome not in the table
        self.n_actions = n_actions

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

    def terms(self, runs, s, a, s2, r, t) -> np.ndarray:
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

    def informativeness(self, source, n_states: int) -> np.ndarray:
        """``(n_states, n_actions)``: the source's own :meth:`informativeness` everywhere."""
        return np.array([[source.informativeness(s, a) for a in range(self.n_actions)]
                         for s in range(n_states)])


class PolicyArrays:
    """A policy source over a tabular bank: ``repeats`` ``every`` (variant ``paper``) or
    ``learned`` (variants ``paper`` and ``masked-combination``)."""

    def __init__(self, source, bank, initial_table, requirements, runs: int, n_states: int):
        from capframe_plugins.evidence.policy import policy_log_probs

        p = source.params
        self.p, self.repeats, self.variant = p, p.repeats, p.variant
        self.q = bank.tabular  # (C, S, A)
        self.n_comb = self.q.shape[0]
        if self.repeats == "every":
            self.table = policy_log_probs(self.q, None, p)
        self.q0 = initial_table
        self.req = np.asarray(requirements, dtype=bool)
        self.last = np.full((runs, n_states), -1, dtype=np.intp)

    def terms(self, runs, s, a, enabled) -> np.ndarray | None:
        """Each greedy pair's log-likelihood ``(len, 2**k)`` (rows that say nothing: 0)."""
        if self.repeats == "every":
            return self.table[:, s, a].T
        changed = self.last[runs, s] != a
        self.last[runs, s] = a
        q0 = np.where(enabled, self.q0[s], -np.inf)
        a0 = q0.argmax(axis=1)  # the initial policy's choice among the same actions
        use = np.flatnonzero(changed & (a0 != a))
        out = np.zeros((len(runs), self.n_comb))
        if not len(use):
            return out
        su, au, a0u = s[use], a[use], a0[use]
        diff = (self.q[:, su, au] - self.q[:, su, a0u]) / self.p.temperature
        sigmoid = 0.5 * (1.0 + np.tanh(0.5 * diff))
        ll = np.log((1.0 - self.p.mixture) * sigmoid + self.p.mixture / 2.0)  # (C, u)
        if self.variant == "masked-combination":
            en = enabled[use]
            blocked = self.req.any(axis=0) & ~(self.req[None] & en[:, :, None]).any(axis=1)
            avail = (~blocked * (1 << np.arange(self.req.shape[1]))).sum(axis=1)
            idx = np.arange(self.n_comb)[:, None] & avail[None, :]
            ll = ll[idx, np.arange(len(use))[None, :]]
        out[use] = ll.T
        return out


class BatchedSessions:
    """``R`` sessions configured like ``template`` (a bound :class:`Session`, each run's
    the same sources, weights, model, prior, threshold and ``l``), one row per run."""

    def __init__(self, template: Session, bank, runs: int, n_states: int, initial_table):
        from capframe_plugins.evidence.outcome import OutcomeEvidence
        from capframe_plugins.evidence.policy import PolicyEvidence

        ts = template
        self.runs, self.l, self.d = runs, ts.batch_length, ts.threshold
        self.req = ts.requirements  # (A, k)
        self.bits = np.asarray(ts.space.bits, dtype=np.float64)  # (C, k)
        self.n_comb, self.k = self.bits.shape
        self.observe_all = ts.wants_exploratory
        self.parts = []  # (kind, arrays, weight, reads exploratory)
        self.info = None
        for src, w, reads in zip(ts.sources, ts.weights, ts._reads):
            weight = w if ts._weighted and w != 1.0 else None
            if isinstance(src, OutcomeEvidence):
                arrays = OutcomeArrays(src, n_states, ts.n_actions, runs)
                self.info = arrays.informativeness(src, n_states)
                self.parts.append(("outcome", arrays, weight, "exploratory" in reads))
            elif isinstance(src, PolicyEvidence):
                arrays = PolicyArrays(src, bank, initial_table, self.req, runs,
                                      n_states)
                self.parts.append(("policy", arrays, weight, "exploratory" in reads))
        model = ts.model
        self.h = model.change_rate
        self.stationary = np.asarray(model._stationary)
        self.logp = np.tile(model.log_probabilities, (runs, 1))
        self.acc = np.zeros((len(self.parts), runs, self.n_comb))
        self.seen = np.zeros((len(self.parts), runs), dtype=bool)  # a view is non-empty
        self.pending = np.zeros(runs, dtype=np.intp)
        self.n_evidence = np.zeros(runs, dtype=np.intp)
        self.n_updates = np.zeros(runs, dtype=np.intp)
        self.marginals = np.tile(np.asarray(ts.marginals), (runs, 1))
        self.enabled = np.tile(ts.enabled_mask, (runs, 1))
        self.estimate = np.full(runs, ts.estimate, dtype=np.intp)

    def observe(self, runs, s, a, explored, enabled, s2, r, t) -> np.ndarray:
        """One step of each run in ``runs`` (arrays, one entry each; ``enabled`` the mask
        at choice time). Returns the runs whose posterior was updated (their
        :attr:`enabled`, :attr:`marginals`, :attr:`estimate` are new)."""
        greedy = ~explored
        if not self.observe_all:
            keep = np.flatnonzero(greedy)
            runs, s, a, s2, r, t, enabled, greedy = (x[keep] for x in
                                                     (runs, s, a, s2, r, t, enabled, greedy))
        if not len(runs):
            return runs
        for i, (kind, arrays, _, reads_all) in enumerate(self.parts):
            sel = np.arange(len(runs)) if reads_all else np.flatnonzero(greedy)
            if not len(sel):
                continue
            rs = runs[sel]
            if kind == "outcome":
                terms = arrays.terms(rs, s[sel], a[sel], s2[sel], r[sel], t[sel])
            else:
                terms = arrays.terms(rs, s[sel], a[sel], enabled[sel])
            self.acc[i, rs] += terms
            self.seen[i, rs] = True
        self.n_evidence[runs] += greedy
        self.pending[runs] += 1 if self.observe_all else greedy
        full = runs[self.pending[runs] >= self.l]
        if len(full):
            self._flush(full)
        return full

    def _flush(self, rows) -> None:
        total = np.zeros((len(rows), self.n_comb))
        for i, (_, _, weight, _) in enumerate(self.parts):
            ll = self.acc[i, rows]
            if weight is not None:
                ll = weight * ll
            total = np.where(self.seen[i, rows][:, None], total + ll, total)
        self.acc[:, rows] = 0.0
        self.seen[:, rows] = False
        self.pending[rows] = 0
        self._update(rows, total)

    def _update(self, rows, ll) -> None:
        """The joint model's update (``_update_small``): the change step, then Bayes."""
        base = self.logp[rows]
        if self.h > 0.0:
            base = self._predict(base)
        new = base + (ll - ll.max(axis=1, keepdims=True))
        shifted = new - new.max(axis=1, keepdims=True)
        logp = shifted - np.log(np.exp(shifted).sum(axis=1, keepdims=True))
        self.logp[rows] = logp
        marg = np.exp(logp) @ self.bits
        self.marginals[rows] = marg
        on = marg >= self.d
        self.estimate[rows] = (on * (1 << np.arange(self.k))).sum(axis=1)
        self.enabled[rows] = ~(self.req[None] & ~on[:, None, :]).any(axis=2)
        self.n_updates[rows] += 1

    def _predict(self, base):
        h = self.h
        top = base.max(axis=1, keepdims=True)
        p = np.exp(base - top)
        idx = np.arange(self.n_comb)
        for j, pi in enumerate(self.stationary.tolist()):
            bit = 1 << j
            rate = np.where(idx & bit, h * pi, h * (1.0 - pi))
            p = (1.0 - h) * p + rate * (p + p[:, idx ^ bit])
        return np.log(p) + top
