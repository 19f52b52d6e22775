"""The capability-model kit: :func:`check_capability_model`."""

from __future__ import annotations

import itertools
import math

import attrs
import numpy as np

from capframe.capabilities import CapabilitySpace
from capframe.testing.report import PICKLES, Kit, check_pickles, require

BAYES = "sums to one; equals brute-force Bayes for k = 1..3; order-independent"


def check_capability_model(spec, seed: int = 0) -> list[str]:
    """Check a registered capability model: it sums to one, agrees with brute-force Bayes
    for small k, the order of independent evidence does not matter, and its factory and
    params pickle. Returns the names of the checks, or raises :class:`ConformanceError` with
    all of them."""
    kit = Kit(spec)
    kit.check(BAYES, lambda: _check_bayes(spec, seed))
    kit.check(PICKLES, lambda: check_pickles(spec))
    return kit.finish()


def _brute_force(space: CapabilitySpace, lls) -> np.ndarray:
    k = space.k
    brute = []
    for bits in itertools.product((0, 1), repeat=k):
        idx = sum(b << j for j, b in enumerate(reversed(bits)))
        w = math.prod(0.8 if idx >> j & 1 else 0.2 for j in range(k))
        brute.append((idx, w * math.exp(sum(ll[idx] for ll in lls))))
    z = sum(w for _, w in brute)
    want = np.zeros(space.n_combinations)
    for idx, w in brute:
        want[idx] = w / z
    return want


def _check_bayes(spec, seed: int) -> None:
    rng = np.random.default_rng(seed)
    base = spec.params()
    # a model with knobs that depart from Bayes (capframe's joint: forgetting, change_rate)
    # is checked with them off; one whose defaults depart otherwise skips the Bayes checks
    knobs = {f: 0.0 for f in ("forgetting", "change_rate") if hasattr(base, f)}
    exact_params = attrs.evolve(base, **knobs) if knobs and attrs.has(type(base)) else base
    exact = not any(getattr(exact_params, f, 0.0) for f in ("forgetting", "change_rate"))
    for k in (1, 2, 3):
        space = CapabilitySpace(tuple(f"c{j}" for j in range(k)))
        prior = space.independent_log_prior(0.8)
        lls = [rng.normal(scale=3.0, size=space.n_combinations) for _ in range(4)]
        model = spec.factory(exact_params, space=space, log_prior=prior)
        for ll in lls:
            model.update(ll)
        p = model.probabilities
        require(math.isclose(p.sum(), 1.0, abs_tol=1e-9),
                f"k={k}: probabilities sum to {p.sum()}")
        want = _brute_force(space, lls)
        if exact:
            require(np.allclose(p, want, atol=1e-9), f"k={k}: {p} differs from Bayes {want}")
        require(np.allclose(model.marginals, p @ space.bits, atol=1e-9),
                "marginals != probabilities @ bits")
        other = spec.factory(exact_params, space=space, log_prior=prior)
        for ll in reversed(lls):
            other.update(ll)
        if exact:
            require(np.allclose(other.probabilities, p, atol=1e-9), "evidence order mattered")
