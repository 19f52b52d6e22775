r"""The factored capability model: exact in blocks of capabilities, never ``2**k`` numbers.

The belief is a product over *blocks* of capabilities, ``q(c) = prod_B q_B(c_B)``:

* Every capability starts in a block of its own, at its prior (the prior is independent
  across capabilities, as the agent's ``prior`` is).
* A factor (:mod:`capframe.factors`) whose scope lies in one block is multiplied in
  exactly.
* A factor that spans several blocks merges them into one, exactly (their joint is the
  product of the blocks), as long as the merged block has at most ``max_block``
  capabilities.
* Only beyond that does the model approximate: the factor is multiplied into the product
  of the blocks' marginals over its scope, and each block is moved to its new marginal
  over its part of the scope (assumed-density filtering with a block projection, as in
  Boyen and Koller's method for dynamic Bayesian networks). Correlations that the factor
  creates *between* blocks are dropped; everything within a block is kept.
  :attr:`FactoredCapabilityModel.projections` counts those steps.

So the model is **exact** (equal to the exact joint, ``joint``, to rounding) whenever every
factor's scope, joined with the blocks it touches, fits in ``max_block`` capabilities:
always for outcome evidence in a task whose actions each require few capabilities that are
not chained across many actions. The change step (``change_rate``) and ``forgetting``
factorise over capabilities and blocks, so they keep it exact. An update costs about the
factors' ``2**|scope|`` plus, with ``change_rate``, one pass over the blocks; the memory is
``k`` numbers plus ``2**|B|`` per block.
"""

from __future__ import annotations

import attrs
import numpy as np

import capframe
from capframe.capabilities import CapabilitySpace
from capframe.errors import EvidenceError
from capframe.factors import DENSE_LIMIT, expand, projection
from capframe.interfaces import CapabilityModel
from capframe.registry import ComponentSpec
from capframe_plugins.models.joint import _change_rate, _forgetting


def _max_block(instance, attribute, value):
    if type(value) is not int or not 1 <= value <= DENSE_LIMIT:
        raise ValueError(f"max_block must be an integer in 1..{DENSE_LIMIT} (capabilities "
                         f"held exactly together; 2**max_block numbers), got {value!r}")


@attrs.frozen
class FactoredParams:
    """Parameters of the factored model (the prior comes from the agent's ``prior``)."""

    factored = True  # a class attribute, not a parameter: the factory takes ``prior=``

    forgetting: float = attrs.field(default=0.0, validator=_forgetting)
    """As the joint model's: the log belief moves this fraction back to the log prior before
    each update."""
    change_rate: float = attrs.field(default=1e-4, validator=_change_rate)
    """As the joint model's: before each update every capability is redrawn from its prior
    with this probability."""
    max_block: int = attrs.field(default=12, validator=_max_block)
    """The most capabilities held exactly together (``2**max_block`` numbers per block).
    Evidence that would join more is projected (see the module docstring)."""


def _log_norm(logp: np.ndarray) -> np.ndarray:
    m = logp.max()
    if not m > -np.inf:
        raise EvidenceError("this evidence rules out every combination that the current "
                            "belief allows; the belief is unchanged")
    shifted = logp - m
    return shifted - np.log(np.exp(shifted).sum())


def _log_marginal(logp: np.ndarray, scope: tuple, sub: tuple) -> np.ndarray:
    """``log q(c_sub)`` from a normalised log table over ``scope``."""
    m = logp.max()
    sums = np.bincount(projection(scope, sub), weights=np.exp(logp - m),
                       minlength=1 << len(sub))
    with np.errstate(divide="ignore"):
        return np.log(sums) + m


class FactoredCapabilityModel(CapabilityModel):
    """A product of exact blocks (see the module docstring)."""

    factored = True

    def __init__(self, space: CapabilitySpace, prior=0.8, *, forgetting: float = 0.0,
                 change_rate: float = 0.0, max_block: int = 12):
        self.space = space
        self.k = space.k
        self.forgetting = float(forgetting)
        self.change_rate = float(change_rate)
        self.max_block = int(max_block)
        self._set_prior(prior)
        self.reset()

    def _set_prior(self, prior) -> None:
        p = np.broadcast_to(np.asarray(prior, dtype=np.float64), (self.k,)).copy()
        if not (np.isfinite(p).all() and (p > 0).all() and (p < 1).all()):
            raise EvidenceError(f"the factored model's prior needs one probability in (0, 1) "
                                f"per capability, got {p.tolist()}")
        self.prior = p
        self.prior_lo = np.log(p) - np.log1p(-p)

    def reset(self, log_prior: np.ndarray | None = None) -> None:
        """Back to the prior; ``log_prior`` (a dense vector, small k only) must be
        independent across capabilities: the model keeps its marginals."""
        if log_prior is not None:
            self._set_prior(self._independent(log_prior))
        self.lo = self.prior_lo.copy()
        """Log-odds of every capability in a block of its own."""
        self.block_of = [-1] * self.k
        """Per capability, its block's id (``-1``: on its own, in :attr:`lo`)."""
        self.blocks: dict[int, tuple[tuple[int, ...], np.ndarray]] = {}
        self._next_id = 0
        self.projections = 0
        """Approximate (projected) factor updates so far; 0: the belief is exact."""
        self._marg = None

    def _independent(self, log_prior) -> np.ndarray:
        lp = np.asarray(log_prior, dtype=np.float64)
        n = self.space.n_combinations
        if self.k > DENSE_LIMIT or lp.shape != (n,):
            raise EvidenceError(f"log prior has shape {lp.shape}, expected ({n},)")
        if np.isnan(lp).any() or (lp == np.inf).any() or not np.isfinite(lp).all():
            raise EvidenceError("the factored model needs a finite prior, independent across "
                                "capabilities")
        lp = _log_norm(lp)
        marg = np.exp(lp) @ self.space.bits
        want = self.space.independent_log_prior(np.clip(marg, 1e-300, 1 - 1e-16))
        if not np.allclose(want, lp, atol=1e-9):
            raise EvidenceError("the factored model needs a prior independent across "
                                "capabilities (one probability each); this one couples them: "
                                "use capability_model = \"joint\"")
        return marg

    # -- evidence ---------------------------------------------------------------------------
    def update(self, log_likelihood: np.ndarray) -> None:
        """A dense vector over ``2**k`` combinations (small k): one factor over every
        capability."""
        ll = np.asarray(log_likelihood, dtype=np.float64)
        n = self.space.n_combinations
        if self.k > DENSE_LIMIT or ll.shape != (n,):
            raise EvidenceError(f"log-likelihood has shape {ll.shape}, expected ({n},)"
                                + (f"; at k = {self.k} give factors (update_factors)"
                                   if self.k > DENSE_LIMIT else ""))
        if np.isnan(ll).any() or (ll == np.inf).any():
            raise EvidenceError("log-likelihood contains NaN or +inf; only finite values "
                                "and -inf (ruled out) are valid")
        self.update_factors([(tuple(range(self.k)), ll)])

    def update_factors(self, factors) -> None:
        """Multiply in ``factors`` (checked ``(scope, table)`` pairs, see
        :mod:`capframe.factors`). On an error the belief is unchanged."""
        state = (self.lo.copy(), list(self.block_of), dict(self.blocks), self._next_id,
                 self.projections)
        try:
            self._predict()
            for scope, table in factors:
                if scope:
                    self._multiply(scope, table)
            for bid, (scope, logp) in self.blocks.items():
                self.blocks[bid] = (scope, _log_norm(logp))
            if np.isnan(self.lo).any():
                raise EvidenceError("this evidence rules out every combination that the "
                                    "current belief allows; the belief is unchanged")
        except EvidenceError:
            self.lo, self.block_of, self.blocks, self._next_id, self.projections = state
            raise
        self._marg = None

    def _predict(self) -> None:
        """The change step and forgetting (both factorise over capabilities)."""
        h, f = self.change_rate, self.forgetting
        if h > 0.0:
            lo, pi = self.lo, self.prior
            with np.errstate(divide="ignore", over="ignore"):
                p = (1.0 - h) / (1.0 + np.exp(-lo)) + h * pi
                q = (1.0 - h) / (1.0 + np.exp(lo)) + h * (1.0 - pi)
                self.lo = np.log(p) - np.log(q)
        if f > 0.0:
            self.lo = (1.0 - f) * self.lo + f * self.prior_lo
        if not self.blocks or (h == 0.0 and f == 0.0):
            return
        for bid, (scope, logp) in list(self.blocks.items()):
            if h > 0.0:
                p = np.exp(logp - logp.max())
                idx = np.arange(len(p))
                for b, j in enumerate(scope):
                    on = (idx >> b & 1).astype(bool)
                    pi = self.prior[j]
                    p = (1.0 - h) * p + h * np.where(on, pi, 1.0 - pi) * (p + p[idx ^ 1 << b])
                with np.errstate(divide="ignore"):
                    logp = np.log(p)
            if f > 0.0:
                ruled = np.isneginf(logp)
                logp = (1.0 - f) * np.where(ruled, 0.0, logp) + f * self._block_prior(scope)
                logp[ruled] = -np.inf
            self.blocks[bid] = (scope, logp)

    def _block_prior(self, scope: tuple) -> np.ndarray:
        out = np.zeros(1 << len(scope))
        for b, j in enumerate(scope):
            on = (np.arange(len(out)) >> b & 1).astype(bool)
            out += np.where(on, np.log(self.prior[j]), np.log1p(-self.prior[j]))
        return out

    def _multiply(self, scope: tuple, table: np.ndarray) -> None:
        if len(scope) == 1 and self.block_of[scope[0]] == -1:
            t0, t1 = float(table[0]), float(table[1])
            if t0 == -np.inf and t1 == -np.inf:
                raise EvidenceError("this evidence rules out every combination; the belief "
                                    "is unchanged")
            d = np.inf if t0 == -np.inf else (-np.inf if t1 == -np.inf else t1 - t0)
            self.lo[scope[0]] += d
            return
        parts = self._parts(scope)
        union = tuple(sorted(j for part in parts for j in part))
        if len(union) <= self.max_block:
            self._merge(parts, union, scope, table)
        else:
            self._project(parts, scope, table)

    def _parts(self, scope: tuple) -> list[tuple[int, ...]]:
        """The scopes of the blocks (and lone capabilities) that ``scope`` touches."""
        seen, parts = set(), []
        for j in scope:
            bid = self.block_of[j]
            if bid == -1:
                parts.append((j,))
            elif bid not in seen:
                seen.add(bid)
                parts.append(self.blocks[bid][0])
        return parts

    def _part_log(self, part: tuple) -> np.ndarray:
        if len(part) == 1 and self.block_of[part[0]] == -1:
            lo = self.lo[part[0]]
            return np.array([-np.logaddexp(0.0, lo), -np.logaddexp(0.0, -lo)])
        return self.blocks[self.block_of[part[0]]][1]

    def _merge(self, parts, union: tuple, scope: tuple, table) -> None:
        logp = np.asarray(table, dtype=np.float64)[projection(union, scope)].copy()
        for part in parts:
            logp += self._part_log(part)[projection(union, part)]
            if self.block_of[part[0]] != -1:
                del self.blocks[self.block_of[part[0]]]
        bid = self._next_id
        self._next_id += 1
        self.blocks[bid] = (union, _log_norm(logp))
        for j in union:
            self.block_of[j] = bid

    def _project(self, parts, scope: tuple, table) -> None:
        """Assumed-density filtering: the factor times the blocks' marginals over its scope,
        then each block moved to its new marginal over its part of the scope."""
        subs = [tuple(j for j in part if j in scope) for part in parts]
        olds = [_log_marginal(self._part_log(p), p, s) for p, s in zip(parts, subs)]
        post = np.asarray(table, dtype=np.float64).copy()
        for sub, old in zip(subs, olds):
            post += old[projection(scope, sub)]
        post = _log_norm(post)
        for part, sub, old in zip(parts, subs, olds):
            new = _log_marginal(post, scope, sub)
            if len(part) == 1 and self.block_of[part[0]] == -1:
                self.lo[part[0]] = new[1] - new[0]
                continue
            with np.errstate(invalid="ignore"):
                ratio = np.where(np.isneginf(old), -np.inf, new - old)
            bid = self.block_of[part[0]]
            self.blocks[bid] = (part, self.blocks[bid][1] + ratio[projection(part, sub)])
        self.projections += 1

    # -- what it believes -------------------------------------------------------------------
    @property
    def exact(self) -> bool:
        """Whether no update has been projected: the belief equals the exact joint's."""
        return self.projections == 0

    @property
    def marginals(self) -> np.ndarray:
        if self._marg is None:
            with np.errstate(over="ignore"):
                m = 1.0 / (1.0 + np.exp(-self.lo))
            for scope, logp in self.blocks.values():
                p = np.exp(logp)
                idx = np.arange(len(p))
                for b, j in enumerate(scope):
                    m[j] = p[(idx >> b & 1).astype(bool)].sum()
            self._marg = m
        return self._marg.copy()

    def factors(self) -> list[tuple[tuple[int, ...], np.ndarray]]:
        """The belief as normalised log factors: one per block, one per lone capability."""
        out = [((j,), self._part_log((j,))) for j in range(self.k) if self.block_of[j] == -1]
        out.extend((scope, logp.copy()) for scope, logp in self.blocks.values())
        return out

    @property
    def log_probabilities(self) -> np.ndarray:
        if self.k > DENSE_LIMIT:
            raise EvidenceError(f"the factored model over k = {self.k} capabilities does not "
                                f"list its 2**{self.k} combinations; read marginals or "
                                "factors()")
        return expand(self.factors(), self.k)


def _factory(params: FactoredParams, space: CapabilitySpace, log_prior=None, prior=None
             ) -> FactoredCapabilityModel:
    model = FactoredCapabilityModel(space, 0.5 if prior is None else prior,
                                    forgetting=params.forgetting,
                                    change_rate=params.change_rate, max_block=params.max_block)
    if log_prior is not None:
        model.reset(log_prior)
    return model


@capframe.hookimpl
def capframe_register_capability_models():
    return [ComponentSpec(name="factored", kind="capability-model", factory=_factory,
                          params=FactoredParams,
                          description="a product of exact blocks of capabilities, for large "
                                      "k (evidence as factors over C(a))")]
