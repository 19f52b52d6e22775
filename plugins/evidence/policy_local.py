"""The policy source at any ``k``: ``combinations = "local"`` (:class:`PolicyEvidenceParams`).

The dense policy evidence scores every combination's policy, ``L[c]`` for all ``2**k``
``c``. The local form scores ``k + 1`` of them: a reference combination ``r`` and its ``k``
one-capability flips ``r ^ (1 << j)``, and gives up to ``k`` factors, factor ``j`` over scope
``(j,)`` with table ``[L(r, c_j = 0) - L(r), L(r, c_j = 1) - L(r)]`` (one entry is 0: ``r``
itself; a flip that changes nothing gives no factor). Their joint is the coordinate-wise (pseudo-likelihood) expansion around ``r``:

    L(c) ~ L(r) + sum_j [L(r with c_j) - L(r)]

exact at ``r`` and at each flip, and for every ``c`` where the policies' evidence about one
capability does not depend on the others (no interactions); beyond one flip from ``r`` it is
an approximation. The reference (``around``):

* ``map``: the current estimate, each capability present where its marginal before this
  batch is above 0.5 (``batch.marginals``, set by the :class:`~capframe.Session`);
* ``all-present``: every capability present, the reference a designed bank's persons are
  built around (their flips are its own policies);
* ``auto`` (default): ``map`` where the bank has a policy for every combination (a complete
  bank, ``dqn-conditioned``), ``all-present`` with a designed bank, whose answer for a
  combination it holds no policy of is the nearest one's (often not a flip's own).

With ``variant = "masked-combination"`` a combination is scored as ``c & E``; where the mask
is the estimate's, ``map`` and ``all-present`` then score the same combinations, and with a
designed bank those may be stand-ins (the nearest policy) either way (docs/scaling.md).

The values come from ``bank.values_of(combinations, observations)``: the policies' tables
(tabular), or one forward pass of ``Q(s, c)`` for ``dqn-conditioned``. Everything else
(``repeats``, ``variant``, ``likelihood``, ``temperature``, ``mixture``, the fusion
``weight``) means what it means for the dense source: at the combinations scored, the
scores are the dense source's.
"""

from __future__ import annotations

import numpy as np

from capframe.errors import EvidenceError

AROUND = ("auto", "map", "all-present")


def reference(source, batch) -> int:
    """The combination the flips are taken around (see the module docstring)."""
    bank = source.context.bank
    k = bank.space.k
    around = source.params.around
    if around == "auto":
        around = "map" if bank.combinations is None else "all-present"
    if around == "all-present":
        return (1 << k) - 1
    m = batch.marginals
    if m is None or len(m) != k:
        raise EvidenceError("policy evidence combinations = \"local\" around the estimate "
                            "needs the belief's marginals in the batch (batch.marginals, "
                            "set by a Session); got none")
    return sum(1 << j for j, p in enumerate(np.asarray(m).tolist()) if p > 0.5)


def local_factors(source, batch) -> list:
    """``k`` one-capability factors around :func:`reference`, those that are not 0 (empty
    when no pair of the batch counts)."""
    k = source.context.bank.space.k
    ref = reference(source, batch)
    combos = np.array([ref] + [ref ^ (1 << j) for j in range(k)], dtype=np.int64)
    ll = combination_scores(source, batch, combos)
    if ll is None:
        return []
    out = []
    for j, d in enumerate((ll[1:] - ll[0]).tolist()):
        if d != 0.0:  # a flip that changes nothing (e.g. a masked capability) is no factor
            table = np.zeros(2)
            table[1 - (ref >> j & 1)] = d  # the flip's side; r's side is 0
            out.append(((j,), table))
    return out


def combination_scores(source, batch, combos: np.ndarray) -> np.ndarray | None:
    """The dense source's ``L[c]`` at the combinations ``combos`` only (``None``: no pair
    of the batch counts)."""
    p = source.params
    if p.repeats == "learned":
        rows, refs = source._learned_rows(batch)
    else:
        if p.repeats == "once":
            batch = source._new_choices(batch)
            if batch is None:
                return None
        rows, refs = list(range(len(batch))), None
    if not rows:
        return None
    obs = np.asarray([batch.observations[i] for i in rows])
    acts = batch.actions[rows]
    enabled = batch.enabled[rows]
    if p.variant == "masked-combination":
        avail = np.array([_available(source, e) for e in enabled], dtype=np.int64)
        q = source.context.bank.values_of(combos[:, None] & avail[None, :], obs)  # (m, r, A)
    else:
        q = source.context.bank.values_of(combos, obs)
    r = np.arange(len(rows))
    if refs is not None:
        from capframe_plugins.evidence.policy import preference_log_probs

        return preference_log_probs(q[:, r, acts], q[:, r, np.asarray(refs)], p).sum(axis=1)
    from capframe_plugins.evidence.policy import policy_log_probs

    mask = None if p.variant == "paper" else enabled[None]
    return policy_log_probs(q, mask, p)[:, r, acts].sum(axis=1)


def _available(source, mask: np.ndarray) -> int:
    """``source._available(mask)``, remembered per mask (there are few)."""
    memo = source.__dict__.setdefault("_available_memo", {})
    key = mask.tobytes()
    got = memo.get(key)
    if got is None:
        got = memo[key] = source._available(mask)
    return got
