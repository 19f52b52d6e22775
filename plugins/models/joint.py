"""The exact joint capability model: a log-probability vector over all ``2**k`` combinations.

``log post = log prior + sum(L_source)``, normalised with log-sum-exp (paper Eq. 4 in log
space). Never multiplies raw probabilities, so long runs of evidence do not underflow.
"""

from __future__ import annotations

import math

import attrs
import numpy as np

import capframe
from capframe.capabilities import CapabilitySpace
from capframe.errors import EvidenceError
from capframe.interfaces import CapabilityModel
from capframe.registry import ComponentSpec


def logsumexp(x: np.ndarray) -> float:
    m = x.max()
    if not np.isfinite(m):
        return float(m)
    return float(m + np.log(np.exp(x - m).sum()))


def _forgetting(instance, attribute, value):
    if not 0.0 <= value < 1.0:
        raise ValueError(f"forgetting must lie in [0, 1), got {value!r}")


def _change_rate(instance, attribute, value):
    if not 0.0 <= value < 0.5:
        raise ValueError(f"change_rate must lie in [0, 0.5), got {value!r}")


SMALL_LIMIT = 64
"""Up to this many combinations (k <= 6): the pure-Python and plain numpy paths; beyond it the
preallocated numpy path of :class:`_Dense`."""

FAST_PATH_LIMIT = 1e300
"""Evidence values beyond this magnitude (and NaN, infinities) take the numpy path, which
shifts by the finite maximum before exponentiating; the pure-Python path does not."""


_LIFT = 600.0
"""Evidence whose maximum is at most this is added to the log belief directly (the belief's
log-sum stays within +-50, so ``exp`` never overflows); beyond it, and for NaN and
infinities, the careful path shifts by the evidence's maximum first."""
_F64 = np.dtype(np.float64)


def _bit_table(count: int, width: int) -> np.ndarray:
    """``(count, width)`` floats: entry ``[i, j]`` is bit ``j`` of ``i``."""
    return ((np.arange(count)[:, None] >> np.arange(width)[None, :]) & 1).astype(np.float64)


def _kron_of(mats) -> np.ndarray:
    """``kron(M_last, ..., M_first)``: the first matrix acts on the lowest bit."""
    out = np.ones((1, 1))
    for m in mats:
        out = np.kron(m, out)
    return out


class _Dense:
    """The exact joint posterior for ``k > 6`` on preallocated numpy buffers.

    State: ``lp``, the log belief up to the constant ``log s``; ``e = exp(lp)`` with its sum
    ``s`` (kept within ``1e+-22``); and ``W``, the bit sums of ``e`` (``W[0, j]``, ``j < lo``,
    and ``W[1 + j, lo]``: the marginals times ``s``). ``e`` seen as a ``(2**hi, 2**lo)``
    matrix gives all of them in two small matrix products (``O(2**k (lo + 1))``, no
    ``(2**k, k)`` table). Exact Bayes is then one add, one exp and those two products; the
    change step is a Kronecker product of ``2 x 2`` matrices applied to ``e`` as a few dense
    products, never fancy indexing.
    """

    def __init__(self, k: int):
        n = 1 << k
        self.k, self.n = k, n
        self.lo = lo = k if k <= 9 else k // 2
        self.hi = hi = k - lo
        self.shape = (1 << hi, 1 << lo)
        self.b_lo = np.hstack([_bit_table(1 << lo, lo), np.ones((1 << lo, 1))])
        self.b_hi = np.vstack([np.ones((1, 1 << hi)), _bit_table(1 << hi, hi).T])
        self.pick = np.array([*range(lo), *((1 + j) * (lo + 1) + lo for j in range(hi))])
        self.lp, self.w, self.e, self.e2 = (np.empty(n) for _ in range(4))
        self.t = np.empty((1 << hi, lo + 1))
        wshape = (lo + 1,) if hi == 0 else (hi + 1, lo + 1)
        self.W, self.W2 = np.empty(wshape), np.empty(wshape)
        self.dims = (n,)
        self.q = self.q2 = None
        self.s = 1.0

    def restart(self, prior: np.ndarray, forgetting: float, change_rate: float) -> None:
        self.f, self.h = forgetting, change_rate
        self.moves = forgetting > 0.0 or change_rate > 0.0
        ruled = np.isneginf(prior)
        self.ruled = np.where(ruled, -np.inf, 0.0) if ruled.any() else None
        self.f_prior = forgetting * prior if forgetting > 0.0 else None
        if (forgetting > 0.0 or change_rate > 0.0) and self.q is None:
            self.q, self.q2 = np.empty(self.n), np.empty(self.n)
        np.copyto(self.w, prior)
        self._commit(self._sums(self.w))
        if change_rate > 0.0:
            self.kernels = self._kernels(self.marginals(), change_rate)

    def _kernels(self, pi: np.ndarray, h: float):
        """The change step's matrices: per capability ``[[1 - h pi, h (1 - pi)], [h pi,
        1 - h (1 - pi)]]`` (column: from off / on), grouped into Kronecker products."""
        ms = [np.array([[1.0 - h * p, h * (1.0 - p)], [h * p, 1.0 - h * (1.0 - p)]])
              for p in pi.tolist()]
        if self.k <= 12:  # e as a matrix: K_high @ E @ K_low.T
            lo = self.k // 2
            return (_kron_of(ms[lo:]), np.ascontiguousarray(_kron_of(ms[:lo]).T),
                    (1 << (self.k - lo), 1 << lo))
        return [_kron_of(ms[s:s + 4]) for s in range(0, self.k, 4)]

    def _predict(self) -> np.ndarray:
        """The log of the change step applied to ``e`` (its scale: ``s``), in a q buffer."""
        kern = self.kernels
        if isinstance(kern, tuple):
            k_hi, k_lo_t, shape = kern
            np.dot(k_hi, self.e.reshape(shape), out=self.q2.reshape(shape))
            np.dot(self.q2.reshape(shape), k_lo_t, out=self.q.reshape(shape))
            out = self.q
        else:  # 4 bits at a time, each product rotating those bits to the top
            cur, bufs = self.e, (self.q, self.q2)
            for i, kg in enumerate(kern):
                g, out = kg.shape[0], bufs[i & 1]
                np.matmul(kg, cur.reshape(-1, g).T, out=out.reshape(g, -1))
                cur = out
        np.maximum(out, 5e-324, out=out)  # no log(0) warning; -inf comes from ruled
        np.log(out, out=out)
        if self.ruled is not None:
            out += self.ruled  # what the prior rules out stays ruled out
        return out

    def _base(self) -> np.ndarray:
        """The log belief the evidence is added to: after the change step and forgetting."""
        base = self._predict() if self.h > 0.0 else self.lp
        if self.f > 0.0:
            q = self.q if base is not self.q2 else self.q2
            np.multiply(base, 1.0 - self.f, out=q)
            q += self.f_prior
            base = q
        return base

    def _sums(self, w: np.ndarray) -> float:
        """``e2 = exp(w)``, its bit sums in ``W2``; returns their total."""
        np.exp(w, out=self.e2)
        if self.hi == 0:
            np.dot(self.e2, self.b_lo, out=self.W2)
        else:
            np.dot(self.e2.reshape(self.shape), self.b_lo, out=self.t)
            np.dot(self.b_hi, self.t, out=self.W2)
        return float(self.W2.flat[self.lo])

    def _commit(self, s: float) -> None:
        self.lp, self.w = self.w, self.lp
        self.e, self.e2 = self.e2, self.e
        self.W, self.W2 = self.W2, self.W
        self.s = s
        if not 1e-22 < s < 1e22:  # keep the log-sum within +-50: exp(lp + ll) cannot overflow
            self.lp -= math.log(s)
            self.e *= 1.0 / s
            self.W *= 1.0 / s
            self.s = 1.0

    def update(self, ll) -> None:
        if type(ll) is not np.ndarray or ll.dtype != _F64 or ll.shape != self.dims:
            ll = np.asarray(ll, dtype=np.float64)
            if ll.shape != self.dims:
                raise EvidenceError(f"log-likelihood has shape {ll.shape}, expected "
                                    f"({self.n},)")
        mx = ll.max()
        base = self._base() if self.moves else self.lp
        if mx <= _LIFT:  # False for NaN and +inf too
            w, e2 = self.w, self.e2
            np.add(base, ll, out=w)
            np.exp(w, out=e2)
            if self.hi == 0:
                np.dot(e2, self.b_lo, out=self.W2)
            else:
                np.dot(e2.reshape(self.shape), self.b_lo, out=self.t)
                np.dot(self.b_hi, self.t, out=self.W2)
            s = float(self.W2.flat[self.lo])
            if 1e-100 < s < 1e100:
                self._commit(s)
                return
        self._careful(base, ll, float(mx))

    def _careful(self, base: np.ndarray, ll: np.ndarray, mx: float) -> None:
        """Shift by the evidence's maximum, then by the new belief's (exact for huge values)."""
        if math.isnan(mx) or mx == math.inf:
            raise EvidenceError("log-likelihood contains NaN or +inf; only finite values "
                                "and -inf (ruled out) are valid")
        w = self.w
        if mx > -math.inf:
            np.subtract(ll, mx, out=w)
            w += base
        m = float(w.max()) if mx > -math.inf else -math.inf
        if not m > -math.inf:
            raise EvidenceError("this evidence rules out every combination that the current "
                                "belief allows; the belief is unchanged")
        w -= m
        self._commit(self._sums(w))

    def log_probabilities(self) -> np.ndarray:
        return self.lp - math.log(self.s)

    def probabilities(self) -> np.ndarray:
        return self.e / self.s

    def marginals(self) -> np.ndarray:
        if self.hi == 0:
            return self.W[:self.k] / self.s
        return np.take(self.W, self.pick) / self.s



@attrs.frozen
class JointParams:
    """Parameters of the exact joint model (the prior comes from the agent's ``prior``)."""

    forgetting: float = attrs.field(default=0.0, validator=_forgetting)
    """Before each update the log posterior moves this fraction of the way back to the log
    prior: ``log p <- (1 - f) log p + f log prior`` (a discounted, "power prior" Bayes).
    0 (default) is the paper's exact Bayes. With f > 0 old evidence fades, so an estimate
    made while the learner was still adapting can recover; the posterior's confidence is
    bounded by about ``1/f`` batches of evidence."""
    change_rate: float = attrs.field(default=1e-4, validator=_change_rate)
    """The person may change (fatigue, an injury, a hearing aid put in): before each update
    each capability, independently, is drawn afresh from its prior with this probability
    (the prediction step of a hidden Markov model over combinations whose stationary belief
    is the prior; a combination the prior rules out stays ruled out). The estimate then
    follows a person who loses or gains a capability mid-run, its confidence is bounded
    (about ``log(1 / (change_rate (1 - prior)))`` nats of log-odds for a present capability,
    ``log(1 / (change_rate prior))`` for an absent one, plus one update's evidence), and a capability
    nothing tests any more drifts back towards the prior, where the robot tries it again.
    0: a person who never changes (the paper's exact Bayes)."""


class JointCapabilityModel(CapabilityModel):
    """Exact posterior over combinations. ``O(2**k)`` per update; fine to ``k = 16``."""

    def __init__(self, space: CapabilitySpace, log_prior: np.ndarray | None = None,
                 forgetting: float = 0.0, change_rate: float = 0.0):
        if not 0.0 <= forgetting < 1.0:
            raise EvidenceError(f"forgetting must lie in [0, 1), got {forgetting!r}")
        if not 0.0 <= change_rate < 0.5:
            raise EvidenceError(f"change_rate must lie in [0, 0.5), got {change_rate!r}")
        self.forgetting = float(forgetting)
        self.change_rate = float(change_rate)
        self.space = space
        self._small = space.n_combinations <= SMALL_LIMIT
        self._dense = None if self._small else _Dense(space.k)
        """Beyond ``SMALL_LIMIT`` combinations: the preallocated numpy path (:class:`_Dense`)."""
        if self._small:
            idx = np.arange(space.n_combinations)
            self._flips = [idx ^ (1 << j) for j in range(space.k)]
            self._bit_on = [(idx >> j & 1).astype(bool) for j in range(space.k)]
            self._bits = space.bits
        self._prior = self._normalise(self._check_prior(log_prior))
        self._restart()

    def _check_prior(self, log_prior):
        n = self.space.n_combinations
        if log_prior is None:
            return np.full(n, -np.log(n))
        lp = np.asarray(log_prior, dtype=np.float64)
        if lp.shape != (n,):
            raise EvidenceError(f"log prior has shape {lp.shape}, expected ({n},)")
        if np.any(np.isnan(lp)) or np.any(lp == np.inf) or not np.any(np.isfinite(lp)):
            raise EvidenceError("log prior must be finite or -inf, with one finite entry at least")
        return lp

    @staticmethod
    def _normalise(lp: np.ndarray) -> np.ndarray:
        return lp - logsumexp(lp)

    def reset(self, log_prior: np.ndarray | None = None) -> None:
        if log_prior is not None:
            self._prior = self._normalise(self._check_prior(log_prior))
        self._restart()

    def _restart(self) -> None:
        """Back to ``self._prior``."""
        if self._dense is not None:
            self._dense.restart(self._prior, self.forgetting, self.change_rate)
            return
        self._log = self._prior.copy()
        self._prior_ruled_out = np.isneginf(self._prior) if np.isneginf(self._prior).any() \
            else None
        self._stationary = (np.exp(self._prior) @ self.space.bits).tolist()
        self._any_ruled_out = bool(np.isneginf(self._log).any())
        self._log_list = self._log.tolist()
        self._prior_list = self._prior.tolist()
        self._marg = None

    def _update_small(self, ll: list[float]) -> bool:
        """Pure-Python update for small ``2**k`` with finite evidence and a finite belief
        (numpy's per-call overhead dominates on a handful of floats). False: not applicable."""
        if self._any_ruled_out:
            return False
        for v in ll:
            if not -FAST_PATH_LIMIT < v < FAST_PATH_LIMIT:  # NaN, inf or huge: careful path
                return False
        f = self.forgetting
        m_ll = max(ll)
        base = self._log_list
        if self.change_rate > 0.0:
            base = self._predict_small(base)
        if f > 0.0:
            g = 1.0 - f
            new = [g * b + f * p + (v - m_ll) for b, p, v in zip(base, self._prior_list, ll)]
        else:
            new = [b + (v - m_ll) for b, v in zip(base, ll)]
        m = max(new)
        if not m > -math.inf:
            return False
        # subtract the max first, then the (small, exact) log-sum: m + log(...) would lose
        # the log-sum when |m| is huge (1e17) and leave the posterior unnormalised
        shifted = [x - m for x in new]
        lse = math.log(math.fsum(math.exp(x) for x in shifted))
        self._log_list = [x - lse for x in shifted]
        self._log = np.array(self._log_list)
        self._marg = None
        return True

    def _predict_small(self, base: list[float]) -> list[float]:
        """:meth:`_predict` on a list (a finite belief, no combination ruled out)."""
        h = self.change_rate
        top = max(base)
        p = [math.exp(b - top) for b in base]
        keep = 1.0 - h
        for j, pi in enumerate(self._stationary):
            bit = 1 << j
            on, off = h * pi, h * (1.0 - pi)
            p = [keep * x + (on if i & bit else off) * (x + p[i ^ bit])
                 for i, x in enumerate(p)]
        return [math.log(x) + top for x in p]

    def _predict(self, base: np.ndarray) -> np.ndarray:
        """The change step: with probability ``change_rate`` each capability, independently,
        is drawn afresh from its prior marginal (so the prior is the stationary belief, and
        a capability nothing tests drifts back to it); combinations the prior rules out stay
        ruled out."""
        h = self.change_rate
        p = np.exp(base - base.max())
        for flip, on, pi in zip(self._flips, self._bit_on, self._stationary):
            rest = p + p[flip]  # the belief over the other capabilities
            p = (1.0 - h) * p + h * np.where(on, pi, 1.0 - pi) * rest
        if self._prior_ruled_out is not None:
            p[self._prior_ruled_out] = 0.0
        with np.errstate(divide="ignore"):
            return np.log(p)

    def update(self, log_likelihood: np.ndarray) -> None:
        if self._dense is not None:
            self._dense.update(log_likelihood)
            return
        if self._small and isinstance(log_likelihood, np.ndarray) and \
                log_likelihood.shape == self._log.shape:
            if self._update_small(log_likelihood.tolist()):
                return
        ll = np.asarray(log_likelihood, dtype=np.float64)
        n = self.space.n_combinations
        if ll.shape != (n,):
            raise EvidenceError(f"log-likelihood has shape {ll.shape}, expected ({n},)")
        finite = np.isfinite(ll)
        if finite.all():  # the common case: one check, then shift by the max
            ll = ll - ll.max()
        else:
            if np.isnan(ll).any() or (ll == np.inf).any():
                raise EvidenceError("log-likelihood contains NaN or +inf; only finite values "
                                    "and -inf (ruled out) are valid")
            # shift L by its finite max: a huge common offset (1e17, 1e300) would otherwise
            # swamp the log-sum-exp correction and leave the posterior unnormalised
            if finite.any():
                ll = ll - ll[finite].max()
        base = self._log
        if self.change_rate > 0.0:
            base = self._predict(base)
        if self.forgetting > 0.0:
            # fade towards the prior; -inf entries (ruled out) stay ruled out
            if self._any_ruled_out:
                faded = (1.0 - self.forgetting) * np.where(np.isneginf(base), 0.0, base) \
                    + self.forgetting * np.where(np.isneginf(self._prior), 0.0, self._prior)
                base = np.where(np.isneginf(base), -np.inf, faded)
            else:
                base = (1.0 - self.forgetting) * base + self.forgetting * self._prior
        new = base + ll
        m = new.max()
        if not m > -np.inf:
            raise EvidenceError("this evidence rules out every combination that the current "
                                "belief allows; the belief is unchanged")
        shifted = new - m  # max first, then the small log-sum (exact even for |m| ~ 1e17)
        self._log = shifted - np.log(np.exp(shifted).sum())
        self._log_list = self._log.tolist()
        self._any_ruled_out = bool(np.isneginf(self._log).any())
        self._marg = None

    @property
    def log_probabilities(self) -> np.ndarray:
        if self._dense is not None:
            return self._dense.log_probabilities()
        return self._log.copy()

    @property
    def probabilities(self) -> np.ndarray:
        if self._dense is not None:
            return self._dense.probabilities()
        return np.exp(self._log)

    @property
    def marginals(self) -> np.ndarray:
        d = self._dense
        if d is not None:
            return d.W[:d.k] / d.s if d.hi == 0 else d.marginals()
        if self._marg is None:
            self._marg = np.exp(self._log) @ self._bits
        return self._marg.copy()


def _factory(params: JointParams, space: CapabilitySpace, log_prior=None) -> JointCapabilityModel:
    return JointCapabilityModel(space, log_prior, forgetting=params.forgetting,
                                change_rate=params.change_rate)


@capframe.hookimpl
def capframe_register_capability_models():
    return [ComponentSpec(name="joint", kind="capability-model", factory=_factory,
                          params=JointParams,
                          description="exact posterior over all 2^k combinations (log space)")]
