"""numba kernels for :class:`~capframe_plugins.models.joint_dense.DenseJoint` at small ``k``.

At ``k = 8`` an update of the dense numpy path is about ten numpy calls on 256 floats, and
their fixed costs (about 1 µs each on this machine class) are the whole update. Each kernel
here is one call that does the same arithmetic in one pass: the evidence check, the change
step, ``exp`` and the bit sums. Imported only where numba is (the optional ``fast`` extra);
without it the numpy path runs, unchanged.

Same results as the numpy path up to the order of the sums (tested to 1e-12): the bit sums
fold the belief in halves (``W[j]`` is the sum over combinations with bit ``j`` set, ``W[k]``
the total) instead of a matrix product, and the change step mixes one capability at a time
instead of a Kronecker product. The fast-math flags allow reordering sums only; NaN and
infinities keep their meaning, so the checks below still see them.
"""

from __future__ import annotations

import math

import numba as nb

_FLAGS = {"reassoc", "contract", "nsz", "arcp"}  # never "nnan" / "ninf"


@nb.njit(cache=True, nogil=True, fastmath=_FLAGS)
def bit_sums(e, W, k, fold):
    """``W[j]`` = the sum of ``e[i]`` over the ``i`` with bit ``j`` set, ``W[k]`` = the sum
    of ``e``; returns ``W[k]``. ``fold`` is scratch of ``len(e) // 2`` floats."""
    src = e
    m = e.shape[0]
    for j in range(k - 1, -1, -1):
        h = m >> 1
        s = 0.0
        for i in range(h):
            s += src[h + i]
        W[j] = s
        for i in range(h):
            fold[i] = src[i] + src[h + i]
        src = fold
        m = h
    W[k] = src[0]
    return W[k]


@nb.njit(cache=True, nogil=True, fastmath=_FLAGS)
def log_update(base, ll, w, e, W, fold, k, lift):
    """The log representation's update: ``w = base + ll``, ``e = exp(w)`` and its bit sums
    into ``W``; returns the total, or -1 (nothing written) where an entry of ``ll`` is above
    ``lift``, NaN or ``+inf`` (the caller's careful path)."""
    n = base.shape[0]
    for i in range(n):
        if not ll[i] <= lift:
            return -1.0
    for i in range(n):
        x = base[i] + ll[i]
        w[i] = x
        e[i] = math.exp(x)
    return bit_sums(e, W, k, fold)


@nb.njit(cache=True, nogil=True, fastmath=_FLAGS)
def change(e, pred, rates, keep):
    """``pred = K e``, the change step on scaled probabilities: per capability ``j`` a
    combination without it gains it with probability ``rates[0, j]`` (``h pi_j``), one with
    it loses it with ``rates[1, j]`` (``h (1 - pi_j)``); then ``pred *= keep``
    (combinations the prior rules out stay out) unless ``keep`` is empty."""
    n = e.shape[0]
    for i in range(n):
        pred[i] = e[i]
    for j in range(rates.shape[1]):
        bit = 1 << j
        a, b = rates[0, j], rates[1, j]
        for start in range(0, n, 2 * bit):  # runs of ``bit`` without it, then with it
            for i in range(start, start + bit):
                x0, x1 = pred[i], pred[i + bit]
                pred[i] = (1.0 - a) * x0 + b * x1
                pred[i + bit] = a * x0 + (1.0 - b) * x1
    if keep.shape[0] == n:
        for i in range(n):
            pred[i] *= keep[i]


@nb.njit(cache=True, nogil=True, fastmath=_FLAGS)
def linear_update(e, ll, pred, llc, e2, W, fold, rates, keep, clip, lift):
    """The linear representation's update: ``pred = K e`` (:func:`change`), the evidence
    copied into ``llc`` (clipped at ``lift`` where ``clip``, NaN kept), ``e2 = pred *
    exp(llc)`` and its bit sums into ``W``; returns the total. Without ``clip`` an entry
    above ``lift`` (NaN, ``+inf``) returns -1 with only ``pred`` written."""
    n = e.shape[0]
    change(e, pred, rates, keep)
    if clip:
        for i in range(n):
            v = ll[i]
            llc[i] = lift if v > lift else v
    else:
        for i in range(n):
            if not ll[i] <= lift:
                return -1.0
        for i in range(n):
            llc[i] = ll[i]
    for i in range(n):
        e2[i] = pred[i] * math.exp(llc[i])
    return bit_sums(e2, W, rates.shape[1], fold)
