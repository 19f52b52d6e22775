"""Evidence as factors: log-likelihood terms that each touch a few capabilities.

The designer declares ``C(a)``, so what follows action ``a`` depends only on the
capabilities in ``C(a)``: the evidence of one step is a table over the ``2**|C(a)|``
patterns of those capabilities, not a vector over all ``2**k`` combinations. A source that
knows this returns, from :meth:`~capframe.interfaces.EvidenceSource.log_likelihood_factors`,
a list of factors ``(scope, table)``:

* ``scope``: a tuple of distinct capability indices, increasing;
* ``table``: ``2**len(scope)`` log-likelihoods (finite, or ``-inf`` to rule a pattern
  out); bit ``b`` of the table index is capability ``scope[b]``, the same convention as a
  combination index (bit ``j`` is capability ``j``).

The joint of all factors is ``L[c] = sum_f table_f[c restricted to scope_f]``
(:func:`expand`). A factored capability model (``factored``) takes the factors as they are
and never holds ``2**k`` numbers; the exact joint takes their expansion.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np

from capframe.errors import EvidenceError

Factor = tuple[tuple[int, ...], np.ndarray]
"""One log-likelihood term: ``(scope, table)``."""

DENSE_LIMIT = 20
"""Largest scope (and largest ``k`` for :func:`expand`) held as a dense table: ``2**20``
float64 are 8 MiB."""


@functools.lru_cache(maxsize=4096)
def projection(scope: tuple[int, ...], sub: tuple[int, ...]) -> np.ndarray:
    """For every pattern of ``scope`` (``2**len(scope)`` indices), the index of its
    restriction to ``sub`` (a subset of ``scope``), as an int array (read-only)."""
    where = [scope.index(j) for j in sub]
    idx = np.arange(1 << len(scope))
    out = np.zeros(len(idx), dtype=np.intp)
    for b, pos in enumerate(where):
        out |= ((idx >> pos) & 1) << b
    out.flags.writeable = False
    return out


def expand(factors: Sequence[Factor], k: int) -> np.ndarray:
    """The dense log-likelihood over ``2**k`` combinations that ``factors`` stand for."""
    if k > DENSE_LIMIT:
        raise EvidenceError(f"cannot expand factors over k = {k} capabilities into 2**{k} "
                            f"numbers (at most k = {DENSE_LIMIT}); use the factored "
                            "capability model")
    full = tuple(range(k))
    total = np.zeros(1 << k)
    for scope, table in factors:
        total += np.asarray(table, dtype=np.float64)[projection(full, tuple(scope))]
    return total


def check_factors(factors, k: int, source: str, step: int = 0) -> list[Factor]:
    """``factors`` as a list of ``(scope, float64 table)``, checked: each scope distinct
    increasing capability indices in ``0..k - 1`` (a tuple or list of Python or numpy
    integers), each table ``2**len(scope)`` values, finite or ``-inf``; a factor with an
    empty scope is a constant and is dropped (refused if it is ``-inf``). Raises
    :class:`EvidenceError` naming the source, the step and what is wrong."""
    where = f"evidence source {source!r} at step {step}"
    if isinstance(factors, np.ndarray) or not isinstance(factors, (list, tuple)):
        raise EvidenceError(f"{where}: log_likelihood_factors must return a list of "
                            f"(scope, table) pairs, got {type(factors).__name__}")
    out = []
    for i, item in enumerate(factors):
        if not isinstance(item, tuple) or len(item) != 2:
            raise EvidenceError(f"{where}: factor {i} is not a (scope, table) pair: "
                                f"{str(item)[:60]}")
        scope, table = item
        if isinstance(scope, (tuple, list)) and all(
                isinstance(j, (int, np.integer)) and not isinstance(j, (bool, np.bool_))
                for j in scope):
            scope = tuple(int(j) for j in scope)
        if not isinstance(scope, tuple) or not all(
                type(j) is int and 0 <= j < k for j in scope) or \
                any(a >= b for a, b in zip(scope, scope[1:])):
            raise EvidenceError(f"{where}: factor {i} has scope {scope!r}; a scope is a tuple "
                                f"of increasing capability indices in 0..{k - 1}")
        if len(scope) > DENSE_LIMIT:
            raise EvidenceError(f"{where}: factor {i} spans {len(scope)} capabilities; at "
                                f"most {DENSE_LIMIT}")
        arr = np.asarray(table)
        if arr.dtype.kind not in "iuf" or arr.shape != (1 << len(scope),):
            raise EvidenceError(f"{where}: factor {i} over {len(scope)} capabilities needs "
                                f"{1 << len(scope)} real numbers, got dtype {arr.dtype}, "
                                f"shape {arr.shape}")
        arr = arr.astype(np.float64)
        if not np.isfinite(arr).all() and (np.isnan(arr).any() or (arr == np.inf).any()):
            raise EvidenceError(f"{where}: factor {i} holds NaN or +inf; only finite values "
                                "and -inf (ruled out) are valid")
        if not scope:  # a constant: the same for every combination
            if arr[0] == -np.inf:
                raise EvidenceError(f"{where}: factor {i} has an empty scope and -inf: it "
                                    "rules out every combination")
            continue
        out.append((scope, arr))
    return out


def with_pattern(scope: Sequence[int], pattern: int, k: int) -> int:
    """The combination with ``pattern`` on ``scope`` (bit ``b`` of ``pattern`` is
    ``scope[b]``) and every other capability present."""
    c = (1 << k) - 1
    for b, j in enumerate(scope):
        if not pattern >> b & 1:
            c &= ~(1 << j)
    return c


def gives_factors(source) -> bool:
    """Whether ``source`` (an evidence source or its class) overrides
    :meth:`~capframe.interfaces.EvidenceSource.log_likelihood_factors`, and, for an
    instance whose factors depend on its parameters, says so with a bool attribute
    ``gives_factors`` (the policy source: ``combinations = "local"`` only)."""
    from capframe.interfaces import EvidenceSource

    cls = source if isinstance(source, type) else type(source)
    method = getattr(cls, "log_likelihood_factors", None)
    if method is None or method is EvidenceSource.log_likelihood_factors:
        return False
    declared = getattr(source, "gives_factors", True)  # on a class: the property itself
    return declared if isinstance(declared, bool) else True
