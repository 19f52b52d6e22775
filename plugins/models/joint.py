"""The exact joint capability model: a log-probability vector over all ``2**k`` combinations.

``log post = log prior + sum(L_source)``, normalised with log-sum-exp (paper Eq. 4 in log
space). Never multiplies raw probabilities, so long runs of evidence do not underflow. The
one exception, for ``k > 6`` with a change rate and no forgetting: the change step mixes a
floor into every combination the prior allows, and the belief is kept as scaled
probabilities (:mod:`capframe_plugins.models.joint_dense`, exact to rounding).
"""

from __future__ import annotations

import math

import attrs
import numpy as np

import capframe
from capframe.capabilities import MAX_EXACT_CAPABILITIES, CapabilitySpace
from capframe.errors import EvidenceError
from capframe.interfaces import CapabilityModel
from capframe.registry import ComponentSpec
from capframe_plugins.models.joint_dense import DenseJoint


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


VECTORS_PER_BELIEF = 11
"""Peak float64 vectors of length ``2**k`` one joint model holds while updating (11.1
measured with tracemalloc at k = 16, change_rate 1e-4)."""

SMALL_LIMIT = 64
"""Up to this many combinations (k <= 6): the pure-Python and plain numpy paths; beyond it the
preallocated numpy path of :class:`~capframe_plugins.models.joint_dense.DenseJoint`."""

FAST_PATH_LIMIT = 1e300
"""Evidence values beyond this magnitude (and NaN, infinities) take the numpy path, which
shifts by the finite maximum before exponentiating; the pure-Python path does not."""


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

    def config_problems(self, task) -> list[str]:
        """Refuses a ``k`` whose ``2**k`` combinations it cannot hold, with the memory."""
        k = task.capability_space.k
        if k <= MAX_EXACT_CAPABILITIES:
            return []
        need = VECTORS_PER_BELIEF * 8 * (1 << k)
        return [f"the exact joint over k = {k} capabilities holds 2**{k} = {1 << k:,} "
                f"combinations, about {VECTORS_PER_BELIEF} float64 vectors of that length per "
                f"online run: {need / 2**30:,.1f} GiB each (it stops at k = "
                f"{MAX_EXACT_CAPABILITIES}). Use capability_model name = \"factored\", "
                "which holds k numbers plus its blocks"]


class JointCapabilityModel(CapabilityModel):
    """Exact posterior over combinations. ``O(2**k)`` per update; fine to ``k = 16``."""

    def __init__(self, space: CapabilitySpace, log_prior: np.ndarray | None = None,
                 forgetting: float = 0.0, change_rate: float = 0.0):
        if space.k > MAX_EXACT_CAPABILITIES:
            raise EvidenceError(f"the exact joint stops at k = {MAX_EXACT_CAPABILITIES} "
                                f"capabilities, got {space.k}; use the factored model")
        if not 0.0 <= forgetting < 1.0:
            raise EvidenceError(f"forgetting must lie in [0, 1), got {forgetting!r}")
        if not 0.0 <= change_rate < 0.5:
            raise EvidenceError(f"change_rate must lie in [0, 0.5), got {change_rate!r}")
        self.forgetting = float(forgetting)
        self.change_rate = float(change_rate)
        self.space = space
        self._small = space.n_combinations <= SMALL_LIMIT
        self._dense = None if self._small else DenseJoint(space.k)
        """Beyond ``SMALL_LIMIT`` combinations: the preallocated numpy path."""
        if self._dense is not None:
            self.update = self._dense.update  # its own method: one Python call less per update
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
            self._stationary = self._dense.marginals().tolist()  # the prior's marginals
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
        if self._dense is not None:
            return self._dense.marginals()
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
