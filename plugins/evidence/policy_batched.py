"""The policy source's batched form for the lock-step engine
(:meth:`PolicyEvidence.batched`): Eq. 4's terms (``repeats = "every"``, variant ``paper``)
or the learned-choice preferences (``repeats = "learned"``) for many runs at once."""

from __future__ import annotations

import numpy as np

from capframe_plugins.evidence.policy import policy_log_probs, preference_log_probs


class PolicyArrays:
    """A policy source over a tabular bank: ``repeats`` ``every`` (variant ``paper``) or
    ``learned`` (variants ``paper`` and ``masked-combination``)."""

    def __init__(self, source, bank, initial_table, requirements, runs: int, n_states: int):
        p = source.params
        self.p, self.repeats, self.variant = p, p.repeats, p.variant
        self.q = bank.tabular  # (C, S, A)
        self.n_comb = self.q.shape[0]
        if self.repeats == "every":
            self.table = policy_log_probs(self.q, None, p)
        self.q0 = initial_table
        self.req = np.asarray(requirements, dtype=bool)
        self.last = np.full((runs, n_states), -1, dtype=np.intp)

    def terms(self, runs, s, a, enabled, s2=None, r=None, t=None) -> np.ndarray:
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
        ll = preference_log_probs(self.q[:, su, au], self.q[:, su, a0u], self.p)  # (C, u)
        if self.variant == "masked-combination":
            en = enabled[use]
            blocked = self.req.any(axis=0) & ~(self.req[None] & en[:, :, None]).any(axis=1)
            avail = (~blocked * (1 << np.arange(self.req.shape[1]))).sum(axis=1)
            idx = np.arange(self.n_comb)[:, None] & avail[None, :]
            ll = ll[idx, np.arange(len(use))[None, :]]
        out[use] = ll.T
        return out

    kernel_kind = "policy"
    """Which term of :mod:`capframe.lockstep.kernel` this form feeds."""

    def kernel_args(self) -> tuple:
        """The tables as the compiled kernel's ``_policy`` takes them."""
        mode = 0 if self.repeats == "every" else \
            (2 if self.variant == "masked-combination" else 1)
        table = self.table if mode == 0 else np.zeros((1, 1, 1))
        return (mode, np.ascontiguousarray(table), np.ascontiguousarray(self.q),
                np.ascontiguousarray(self.q0), float(self.p.temperature),
                float(self.p.mixture))
