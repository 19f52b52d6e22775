"""Many sessions as arrays, for ``R`` runs at once, with the exact joint posterior.

Each source gives its batched form, ``source.batched(runs, n_states=, bank=,
initial_table=, requirements=)``: an object whose ``terms(runs, s, a, enabled, s2, r,
terminated)`` returns each listed run's log-likelihood terms of one step ``(len, 2**k)``
(and may offer ``informativeness_table()``, ``(n_states, n_actions)``, for probing). The
outcome and policy sources have one (``capframe_plugins.evidence.*_batched``). Each run is
then the computation of one :class:`~capframe.session.Session` with those sources: its
batch of ``l`` steps, its sources' terms summed in step order, the update of the ``(R,
2**k)`` log posteriors (the joint model's change step, then Bayes), the marginals and the
masks. Only the floating-point rounding differs (numpy's ``log`` and sums instead of the
scalar path's ``math.log`` and ``math.fsum``).
"""

from __future__ import annotations

import numpy as np

from capframe.session import Session


class BatchedSessions:
    """``R`` sessions configured like ``template`` (a bound :class:`Session`, each run's
    the same sources, weights, model, prior, threshold and ``l``), one row per run."""

    def __init__(self, template: Session, bank, runs: int, n_states: int, initial_table):
        ts = template
        self.runs, self.l, self.d = runs, ts.batch_length, ts.threshold
        self.req = ts.requirements  # (A, k)
        self.bits = np.asarray(ts.space.bits, dtype=np.float64)  # (C, k)
        self.n_comb, self.k = self.bits.shape
        self.observe_all = ts.wants_exploratory
        self.parts = []  # (batched form, weight or None, reads exploratory steps)
        self.info = None
        for src, w, reads in zip(ts.sources, ts.weights, ts._reads):
            weight = w if ts._weighted and w != 1.0 else None
            arrays = src.batched(runs, n_states=n_states, bank=bank,
                                 initial_table=initial_table, requirements=self.req)
            table = getattr(arrays, "informativeness_table", None)
            if table is not None:
                self.info = table() if self.info is None else np.maximum(self.info, table())
            self.parts.append((arrays, weight, "exploratory" in reads))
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
        for i, (arrays, _, reads_all) in enumerate(self.parts):
            sel = np.arange(len(runs)) if reads_all else np.flatnonzero(greedy)
            if not len(sel):
                continue
            rs = runs[sel]
            self.acc[i, rs] += arrays.terms(rs, s[sel], a[sel], enabled[sel], s2[sel], r[sel],
                                            t[sel])
            self.seen[i, rs] = True
        self.n_evidence[runs] += greedy
        self.pending[runs] += 1 if self.observe_all else greedy
        full = runs[self.pending[runs] >= self.l]
        if len(full):
            self._flush(full)
        return full

    def _flush(self, rows) -> None:
        total = np.zeros((len(rows), self.n_comb))
        for i, (_, weight, _) in enumerate(self.parts):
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
