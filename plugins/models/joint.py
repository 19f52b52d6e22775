"""The exact joint capability model: a log-probability vector over all ``2**k`` combinations.

``log post = log prior + sum(L_source)``, normalised with log-sum-exp (paper Eq. 4 in log
space). Never multiplies raw probabilities, so long runs of evidence do not underflow.
"""

from __future__ import annotations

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


@attrs.frozen
class JointParams:
    """The joint model has no tunable parameters beyond the prior given by the session."""


class JointCapabilityModel(CapabilityModel):
    """Exact posterior over combinations. ``O(2**k)`` per update; fine to ``k = 16``."""

    def __init__(self, space: CapabilitySpace, log_prior: np.ndarray | None = None):
        self.space = space
        self._prior = self._normalise(self._check_prior(log_prior))
        self._log = self._prior.copy()
        self._marg: np.ndarray | None = None
        self._bits = space.bits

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
        self._log = self._prior.copy()
        self._marg = None

    def update(self, log_likelihood: np.ndarray) -> None:
        ll = np.asarray(log_likelihood, dtype=np.float64)
        n = self.space.n_combinations
        if ll.shape != (n,):
            raise EvidenceError(f"log-likelihood has shape {ll.shape}, expected ({n},)")
        with np.errstate(invalid="ignore", over="ignore"):
            total = ll.sum()  # NaN or +inf anywhere shows here (inf - inf gives NaN)
        if (total != total or total == np.inf) and (np.isnan(ll).any() or (ll == np.inf).any()):
            raise EvidenceError("log-likelihood contains NaN or +inf; only finite values and "
                                "-inf (ruled out) are valid")
        # shift L by its finite max first: a huge common offset (1e17, 1e300) would
        # otherwise swamp the log-sum-exp correction and leave the posterior unnormalised
        finite = ll[np.isfinite(ll)]
        if finite.size:
            ll = ll - finite.max()
        new = self._log + ll
        z = logsumexp(new)
        if not np.isfinite(z):
            raise EvidenceError("this evidence rules out every combination that the current "
                                "belief allows; the belief is unchanged")
        self._log = new - z
        self._marg = None

    @property
    def log_probabilities(self) -> np.ndarray:
        return self._log.copy()

    @property
    def marginals(self) -> np.ndarray:
        if self._marg is None:
            self._marg = np.exp(self._log) @ self._bits
        return self._marg.copy()


def _factory(params: JointParams, space: CapabilitySpace, log_prior=None) -> JointCapabilityModel:
    return JointCapabilityModel(space, log_prior)


@capframe.hookimpl
def capframe_register_capability_models():
    return [ComponentSpec(name="joint", kind="capability-model", factory=_factory,
                          params=JointParams,
                          description="exact posterior over all 2^k combinations (log space)")]
