"""The joint model's exact posterior for ``k > 6`` on preallocated numpy buffers.

Two representations of the same belief, chosen once per :meth:`DenseJoint.restart`:

* **log** (exact Bayes, ``change_rate = 0``, and every configuration with forgetting): the
  log belief ``lp`` (up to the constant ``log s``) is the state; an update is one add, one
  ``exp`` and the bit sums. ``exp(lp)`` may underflow, ``lp`` keeps every combination's
  log probability exactly.
* **linear** (``change_rate > 0``, no forgetting): the scaled probabilities ``e`` are the
  state. The change step is linear in them and Bayes multiplies, so an update is the change
  step, one ``exp`` of the evidence, one multiply and the bit sums (no ``log``, no shift).
  The change step mixes at least ``h**k prod_j min(pi_j, 1 - pi_j)`` of the total into
  every combination the prior allows, so nothing the log state would keep is lost; the
  representation is used only where that floor is at least ``_FLOOR``. The log
  probabilities are read from the last step's ``log(prediction) + evidence - const``.

``s`` (the sum of ``e``) stays within ``1e+-22``; ``W`` holds the bit sums of ``e``
(marginals times ``s``). NaN, ``+inf``, evidence above ``_LIFT`` and new sums out of
``(1e-100, 1e100)`` (linear: ``(1e-100, 1e80)``) take the careful path, which shifts by the
maxima first. Every product is small enough to run on one thread (see ``_SLAB``).
"""

from __future__ import annotations

import math

import numpy as np

from capframe.errors import EvidenceError

_LIFT = 600.0
"""Evidence whose maximum is at most this is used as it is (the belief's log-sum stays
within +-50, so ``exp`` never overflows); beyond it, and for NaN and infinities, the
careful path shifts by the evidence's maximum first."""
_FLOOR = 1e-150
"""The least share of the total the change step must mix into every allowed combination
for the linear representation (else: the log one)."""
_F64 = np.dtype(np.float64)
_max = np.maximum.reduce
_MNK = 1 << 18
"""The largest product (rows x inner x columns) OpenBLAS runs on one thread."""
GEMV_K = 9
"""Up to this ``k`` the bit sums are one product with a ``(k + 1, 2**k)`` table; beyond it
two small products over ``e`` seen as a ``(2**hi, 2**lo)`` matrix (no ``(2**k, k)`` table)."""
CLIP_K = 14
"""Up to this ``k`` the linear update copies the evidence clipped (one pass); beyond it the
maximum and a copy are cheaper than numpy's ``minimum`` over that many entries."""
PAIR_K = 11
"""Up to this ``k`` the change step is ``K_high @ E @ K_low.T``; beyond it 4 bits at a time."""
_SLAB = 256
"""The change step's 4-bit products are cut into slabs of at most this many rows or columns
(a batched ``matmul``), the bit sums likewise below ``_MNK``: each product then runs on one
thread and never waits for an OpenBLAS worker (on a busy machine such a wait costs
milliseconds)."""


COMPILED_K = 9
"""Up to this ``k``, where numba is installed, an update is one compiled call
(:mod:`~capframe_plugins.models.joint_compiled`); chosen by ``benchmarks/bench_posterior.py``
(beyond it numpy's vectorised ``exp`` and products over ``2**k`` entries are as fast)."""


def _kernels():
    """The compiled kernels, or None where numba is not installed."""
    try:
        from capframe_plugins.models import joint_compiled
    except ImportError:
        return None
    return joint_compiled


def _bit_table(count: int, width: int) -> np.ndarray:
    """``(count, width)`` floats: entry ``[i, j]`` is bit ``j`` of ``i``."""
    return ((np.arange(count)[:, None] >> np.arange(width)[None, :]) & 1).astype(np.float64)


def _kron_of(mats) -> np.ndarray:
    """``kron(M_last, ..., M_first)``: the first matrix acts on the lowest bit."""
    out = np.ones((1, 1))
    for m in mats:
        out = np.kron(m, out)
    return out


class _Change:
    """The change step on scaled probabilities: per capability ``[[1 - h pi, h (1 - pi)],
    [h pi, 1 - h (1 - pi)]]`` (column: from off / on), their Kronecker product applied as
    a few dense products, never fancy indexing."""

    def __init__(self, k: int, pi, h: float):
        ms = [np.array([[1.0 - h * p, h * (1.0 - p)], [h * p, 1.0 - h * (1.0 - p)]])
              for p in pi]
        self.pair = None
        if k <= PAIR_K:  # e as a matrix: K_high @ E @ K_low.T
            lo = k // 2
            self.pair = (_kron_of(ms[lo:]), np.ascontiguousarray(_kron_of(ms[:lo]).T),
                         (1 << (k - lo), 1 << lo))
            return
        self.groups = []  # 4 bits at a time: e as (above, 16, below), those bits in the middle
        for s in range(0, k, 4):
            g = min(4, k - s)
            above, size, below = 1 << (k - s - g), 1 << g, 1 << s
            kg = _kron_of(ms[s:s + g])
            if s == 0:  # rows of 16 (the lowest bits) times the group's matrix transposed
                rows = min(above, _SLAB)
                self.groups.append((np.ascontiguousarray(kg.T), (above // rows, rows, size),
                                    None))
            else:
                w = min(below, _SLAB)
                self.groups.append((kg, (above, size, below // w, w), (0, 2, 1, 3)))

    def apply(self, e: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``K e`` into ``a`` or ``b`` (the other one: scratch); returns that buffer."""
        if self.pair is not None:
            k_hi, k_lo_t, shape = self.pair
            half = b.reshape(shape)
            k_hi.dot(e.reshape(shape), out=half)
            half.dot(k_lo_t, out=a.reshape(shape))
            return a
        cur = e
        for i, (kg, view, axes) in enumerate(self.groups):
            out = (a, b)[i & 1]
            if axes is None:
                np.matmul(cur.reshape(view), kg, out=out.reshape(view))
            else:  # slabs of (16, w): small products, each on one thread
                np.matmul(kg, cur.reshape(view).transpose(axes),
                          out=out.reshape(view).transpose(axes))
            cur = out
        return cur


class DenseJoint:
    """The exact joint posterior over ``2**k`` combinations (see the module docstring)."""

    def __init__(self, k: int, compiled: bool = True):
        n = 1 << k
        self.k, self.n, self.dims = k, n, (n,)
        self.lp, self.w, self.e, self.e2 = (np.empty(n) for _ in range(4))
        self.kernels = _kernels() if compiled and k <= COMPILED_K else None
        """numba's one-call updates (None: the numpy path)."""
        self.flat = k <= GEMV_K or self.kernels is not None
        """``W`` is ``(k + 1,)``: the bit sums, then the total."""
        self.table = None
        if self.flat:
            if self.kernels is None:
                self.table = np.vstack([_bit_table(n, k).T, np.ones((1, n))])  # (k + 1, n)
            self.fold = np.empty(max(1, n // 2))
            self.W, self.W2 = np.empty(k + 1), np.empty(k + 1)
            self.total = k
        else:
            self.table = None
            lo = k // 2
            hi = k - lo
            rows = 1 << hi
            while rows > 1 and rows * (lo + 1) << lo > _MNK:
                rows >>= 1
            self.shape = ((1 << hi) // rows, rows, 1 << lo)  # slabs, as in _Change
            if rows == 1 << hi:
                self.shape = self.shape[1:]  # one slab: a plain product
            self.b_lo = np.hstack([_bit_table(1 << lo, lo), np.ones((1 << lo, 1))])
            self.b_hi = np.vstack([np.ones((1, 1 << hi)), _bit_table(1 << hi, hi).T])
            self.pick = np.array([*range(lo), *((1 + j) * (lo + 1) + lo for j in range(hi))])
            self.t = np.empty((*self.shape[:-1], lo + 1))
            self.W, self.W2 = np.empty((hi + 1, lo + 1)), np.empty((hi + 1, lo + 1))
            self.total = lo
        self.pool = None
        self.s = 1.0

    def __getstate__(self) -> dict:  # a module does not pickle: the kernels are loaded again
        return {**self.__dict__, "kernels": self.kernels is not None}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.kernels = _kernels() if state["kernels"] else None
        if state["kernels"] and self.kernels is None:  # unpickled where numba is not
            self.table = np.vstack([_bit_table(self.n, self.k).T, np.ones((1, self.n))])

    def restart(self, prior: np.ndarray, forgetting: float, change_rate: float) -> None:
        self.f, self.h = forgetting, change_rate
        self.moves = forgetting > 0.0 or change_rate > 0.0
        ruled = np.isneginf(prior)
        self.ruled = np.where(ruled, -np.inf, 0.0) if ruled.any() else None
        self.keep = (~ruled).astype(np.float64) if ruled.any() else None
        self.f_prior = forgetting * prior if forgetting > 0.0 else None
        np.copyto(self.lp, prior)
        self.change, self.linear, self.lazy = None, False, None
        self.s = self._sums(self.lp, self.e, self.W)
        self._rescale()
        if self.moves and self.pool is None:
            self.pool = [np.empty(self.n) for _ in range(5)]
        if change_rate > 0.0:
            pi = self.marginals().tolist()
            self.change = _Change(self.k, pi, change_rate)
            floor = change_rate ** self.k * math.prod(min(p, 1.0 - p) for p in pi)
            self.linear = forgetting == 0.0 and floor >= _FLOOR
            self.free = (self.pool[0], self.pool[1])
            self.held, self.llc = self.pool[2], (self.pool[3], self.pool[4])
            self.clip = None
            if self.linear and self.k <= CLIP_K and self.keep is None:
                self.clip = np.full(self.n, _LIFT)
            self.rates = np.array([[change_rate * p for p in pi],
                                   [change_rate * (1.0 - p) for p in pi]])
            self.kept = self.keep if self.keep is not None else np.empty(0)

    def _sums(self, w: np.ndarray, e: np.ndarray, W: np.ndarray) -> float:
        """``e = exp(w)``, its bit sums in ``W``; returns their total."""
        np.exp(w, out=e)
        return self._bits(e, W)

    def _bits(self, e: np.ndarray, W: np.ndarray) -> float:
        if self.kernels is not None:
            return self.kernels.bit_sums(e, W, self.k, self.fold)
        if self.table is not None:
            self.table.dot(e, out=W)
        else:
            t = self.t
            if t.ndim == 2:
                np.dot(e.reshape(self.shape), self.b_lo, out=t)
            else:
                np.matmul(e.reshape(self.shape), self.b_lo, out=t)
                t = t.reshape(-1, t.shape[2])
            np.dot(self.b_hi, t, out=W)
        return W.item(self.total)

    def _rescale(self) -> None:
        """Keep the log-sum within +-50: ``exp(lp + ll)`` (or ``e * exp(ll)``) cannot
        overflow."""
        s = self.s
        if not 1e-22 < s < 1e22:
            if self.lazy is None:
                self.lp -= math.log(s)
            self.e *= 1.0 / s
            self.W *= 1.0 / s
            self.s = 1.0

    def _evidence(self, ll) -> np.ndarray:
        ll = np.asarray(ll, dtype=np.float64)
        if ll.shape != self.dims:
            raise EvidenceError(f"log-likelihood has shape {ll.shape}, expected ({self.n},)")
        return ll

    def update(self, ll) -> None:
        if type(ll) is not np.ndarray or ll.dtype != _F64 or ll.shape != self.dims:
            ll = self._evidence(ll)
        if self.linear:
            self._update_linear(ll)
            return
        base = self._base() if self.moves else self.lp
        if self.kernels is not None:
            s = self.kernels.log_update(base, ll, self.w, self.e2, self.W2, self.fold,
                                        self.k, _LIFT)
            if 1e-100 < s < 1e100:
                self.lp, self.w = self.w, self.lp
                self._commit(s)
            else:  # above _LIFT, NaN, +inf, or a sum out of range
                self._careful(base, ll, float(_max(ll)))
            return
        mx = _max(ll)
        if mx <= _LIFT:  # False for NaN and +inf too
            w, e2, W2 = self.w, self.e2, self.W2
            np.add(base, ll, out=w)
            np.exp(w, out=e2)
            if self.table is not None:
                self.table.dot(e2, out=W2)
                s = W2.item(self.total)
            else:
                s = self._bits(e2, W2)
            if 1e-100 < s < 1e100:
                self.lp, self.w = w, self.lp
                self._commit(s)
                return
        self._careful(base, ll, float(mx))

    def _commit(self, s: float) -> None:
        self.e, self.e2 = self.e2, self.e
        self.W, self.W2 = self.W2, self.W
        self.s = s
        if not 1e-22 < s < 1e22:
            self._rescale()

    def _update_linear(self, ll: np.ndarray) -> None:
        """One update of the linear representation: ``e <- (K e) exp(ll)``.

        Up to ``CLIP_K`` the evidence is copied clipped at ``_LIFT`` (no ``exp`` overflows;
        one pass instead of the maximum and a copy). A clipped entry (or ``+inf``) makes the
        sum at least ``_FLOOR * 1e-22 * e**600 > 1e88`` (the change step's floor): out of
        the accepted range, so the careful path sees the evidence as it is. Beyond
        ``CLIP_K``, and with combinations ruled out by the prior (they have no floor), the
        maximum is checked first instead."""
        a, b = self.free
        if self.kernels is not None:
            self._linear_compiled(ll, a, b)
            return
        pred = self.change.apply(self.e, a, b)
        scratch, llc = b if pred is a else a, self.llc[0]
        if self.keep is not None:
            np.multiply(pred, self.keep, out=pred)  # what the prior rules out stays out
        if self.clip is not None:
            np.minimum(ll, self.clip, out=llc)
        elif _max(ll) <= _LIFT:
            np.copyto(llc, ll)
        else:
            self._careful_linear(pred, scratch, ll)
            return
        np.exp(llc, out=self.w)
        np.multiply(pred, self.w, out=self.e2)
        s = self._after(self.e2)
        if 1e-100 < s < 1e80:
            self._hold(pred, scratch, llc, math.log(s))
            self._commit(s)
            return
        self._careful_linear(pred, scratch, ll)

    def _linear_compiled(self, ll: np.ndarray, pred: np.ndarray, scratch: np.ndarray
                         ) -> None:
        """:meth:`_update_linear` as one compiled call (the same checks and outcomes)."""
        llc = self.llc[0]
        s = self.kernels.linear_update(self.e, ll, pred, llc, self.e2, self.W2, self.fold,
                                       self.rates, self.kept, self.clip is not None, _LIFT)
        if 1e-100 < s < 1e80:
            self._hold(pred, scratch, llc, math.log(s))
            self._commit(s)
        else:
            self._careful_linear(pred, scratch, ll)

    def _after(self, e2: np.ndarray) -> float:
        """The new ``e``'s bit sums in ``W2``; returns its total."""
        if self.table is not None:
            self.table.dot(e2, out=self.W2)
            return self.W2.item(self.total)
        return self._bits(e2, self.W2)

    def _hold(self, pred, scratch, llc, c: float) -> None:
        """The new belief's log: ``log(pred) + llc - c``; its buffers are kept."""
        self.free = (self.held, scratch)
        self.held = pred
        self.llc = (self.llc[1], llc)
        self.lazy = (pred, llc, c)

    def _careful_linear(self, pred, scratch, ll) -> None:
        """The linear update shifted by the evidence's maximum and the new belief's."""
        mx = float(_max(ll))
        _refuse_bad(mx)
        w, llc = self.w, self.llc[0]
        with np.errstate(divide="ignore"):
            np.log(pred, out=w)
        m = _shift(w, ll, mx, llc)
        np.exp(w, out=self.e2)
        s = self._after(self.e2)
        self._hold(pred, scratch, llc, m + math.log(s))
        self._commit(s)

    def _base(self) -> np.ndarray:
        """The log belief the evidence is added to: after the change step and forgetting."""
        if self.h > 0.0:
            base = self.change.apply(self.e, self.pool[0], self.pool[1])
            np.maximum(base, 5e-324, out=base)  # no log(0) warning; -inf comes from ruled
            np.log(base, out=base)
            if self.ruled is not None:
                base += self.ruled  # what the prior rules out stays ruled out
        else:
            base = self.lp
        if self.f > 0.0:
            q = self.pool[2]
            np.multiply(base, 1.0 - self.f, out=q)
            q += self.f_prior
            base = q
        return base

    def _careful(self, base: np.ndarray, ll: np.ndarray, mx: float) -> None:
        """Shift by the evidence's maximum, then by the new belief's (exact for huge values)."""
        _refuse_bad(mx)
        w = self.w
        if base is not w:
            np.copyto(w, base)
        _shift(w, ll, mx, self.e2)
        s = self._sums(w, self.e2, self.W2)
        self.lp, self.w = w, self.lp
        self._commit(s)

    def log_probabilities(self) -> np.ndarray:
        if self.lazy is None:
            return self.lp - math.log(self.s)
        pred, llc, c = self.lazy
        with np.errstate(divide="ignore"):
            out = np.log(pred)
        out += llc
        out -= c
        return out

    def probabilities(self) -> np.ndarray:
        return self.e / self.s

    def marginals(self) -> np.ndarray:
        if self.flat:
            return self.W[:self.k] * (1.0 / self.s)
        return np.take(self.W, self.pick) / self.s


RULES_OUT = ("this evidence rules out every combination that the current belief allows; "
             "the belief is unchanged")


def _shift(w: np.ndarray, ll: np.ndarray, mx: float, tmp: np.ndarray) -> float:
    """``w += ll - mx`` (the shifted evidence left in ``tmp``), then ``w -= m``, its maximum;
    returns ``m``. Raises where nothing stays allowed (the caller has committed nothing)."""
    if mx > -math.inf:
        np.subtract(ll, mx, out=tmp)
        w += tmp
    m = float(w.max()) if mx > -math.inf else -math.inf
    if not m > -math.inf:
        raise EvidenceError(RULES_OUT)
    w -= m
    return m


def _refuse_bad(mx: float) -> None:
    if math.isnan(mx) or mx == math.inf:
        raise EvidenceError("log-likelihood contains NaN or +inf; only finite values and "
                            "-inf (ruled out) are valid")
