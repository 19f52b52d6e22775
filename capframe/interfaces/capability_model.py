"""The :class:`CapabilityModel` interface: a belief over capability combinations."""

from __future__ import annotations

import abc

import numpy as np


class CapabilityModel(abc.ABC):
    """A posterior over the ``2**k`` combinations, updated from log-likelihood vectors."""

    factored: bool = False
    """True for a model that takes evidence as factors (:meth:`update_factors`) and never
    holds ``2**k`` numbers: the session then asks every source for its factors."""

    def update_factors(self, factors) -> None:
        """Bayes with evidence as ``(scope, table)`` factors (:mod:`capframe.factors`),
        checked by the caller. Default: their expansion into ``2**k`` numbers."""
        from capframe.factors import expand

        self.update(expand(factors, len(self.marginals)))

    @abc.abstractmethod
    def reset(self, log_prior: np.ndarray | None = None) -> None:
        """Back to the prior (or to ``log_prior``, a length-``2**k`` vector)."""

    @abc.abstractmethod
    def update(self, log_likelihood: np.ndarray) -> None:
        """Bayes: ``log post = log prior + L``, normalised. Raises
        :class:`~capframe.errors.EvidenceError` and keeps the belief on bad input."""

    @property
    @abc.abstractmethod
    def log_probabilities(self) -> np.ndarray:
        """Normalised log probabilities over combinations."""

    @property
    def probabilities(self) -> np.ndarray:
        """Probabilities over combinations (sum to one)."""
        return np.exp(self.log_probabilities)

    @property
    @abc.abstractmethod
    def marginals(self) -> np.ndarray:
        """``P(c_j = 1)`` for each capability ``j``."""
