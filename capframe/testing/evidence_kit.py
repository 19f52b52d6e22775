"""The evidence-source kit: :func:`check_evidence_source`."""

from __future__ import annotations

import numpy as np

from capframe.testing.report import (PICKLES, ConformanceError, Kit, check_pickles,
                                     no_global_random, require)


def _rollout_batch(task, rng, n_actions: int, cues: bool, reads, seed: int):
    """Ten steps of a seeded rollout: what a detector saw, what followed each action (every
    other step exploratory)."""
    from capframe.interfaces import EvidenceBatch

    enabled = np.ones((10, n_actions), bool)
    states, actions, extras, nexts, rewards, terms, truncs = [], [], [], [], [], [], []
    s = task.reset_index(seed=seed)
    while len(states) < 10:
        a = int(rng.integers(n_actions))
        s2, r, te, tr = task.step_index(a)
        states.append(s)
        actions.append(a)
        extras.append(task.cues() if cues else None)
        nexts.append(s2)
        rewards.append(r)
        terms.append(te)
        truncs.append(tr)
        s = task.reset_index() if te or tr else s2
    explored = [i % 2 == 1 for i in range(10)] if "exploratory" in reads else None
    batch = EvidenceBatch.of(states, actions, enabled, extras=extras if cues else (),
                             next_observations=nexts, rewards=rewards, terminated=terms,
                             truncated=truncs, exploratory=explored)
    return batch if "exploratory" in reads else batch.greedy()


def check_evidence_source(spec, task_spec, bank, seed: int = 0,
                          model_spec=None) -> list[str]:
    """Check a registered evidence source on a task and bank: a picklable factory and
    params, one finite (or -inf) value per combination, deterministic (the same batch and
    the same seeded context give the same values), no draws from the global random
    generators, and a constant shift of its output leaves the posterior of ``model_spec``
    (a capability-model spec; default: the registry's ``joint``) unchanged. A source that
    reads cues (``uses_extras``) or outcomes is scored on a seeded rollout of the task. The
    context it is bound to has a seeded ``rng`` and a ``simulator``, as in an experiment.
    Returns the names of the checks, or raises :class:`ConformanceError` with all of
    them."""
    from capframe.session import _reads

    if model_spec is None:
        from capframe.plugins import get_registry

        model_spec = get_registry().get("capability-model", "joint")
    kit = Kit(spec)
    task = task_spec.factory(task_spec.params())
    src = spec.factory(spec.params())
    reads = _reads(src)
    cues = "extras" in reads and getattr(task, "has_cues", False)
    seen = ""
    if cues or "outcomes" in reads:
        seen = (" (on a seeded rollout with the task's "
                + " and ".join(w for w, on in (("cues", cues), ("outcomes", "outcomes" in reads))
                               if on) + ")")
    scored: dict = {}

    def score():
        try:
            with no_global_random(kit.title):
                scored.update(_score_twice(src, task, task_spec, bank, seed, cues, reads,
                                           rollout=bool(seen)))
        except ConformanceError as exc:  # the global generators: a check of its own
            scored["global"] = exc
        ll, n = scored["ll"], task.capability_space.n_combinations
        require(ll.shape == (n,), f"log-likelihood shape {ll.shape}, expected ({n},)")
        require(not np.isnan(ll).any() and not (ll == np.inf).any(), f"NaN or +inf in {ll}")

    if not kit.check("one finite value (or -inf) per combination" + seen, score) \
            and "ll" not in scored:
        return kit.finish()
    ll = scored["ll"]
    kit.check("deterministic", lambda: require(
        np.array_equal(ll, scored["again"]),
        "the same batch scored twice with the same seeded context gave different values"))

    def global_generators():
        if "global" in scored:
            raise scored["global"]

    kit.check("no draws from the global random generators", global_generators)
    kit.check("unchanged in effect by a constant shift",
              lambda: _shift_changes_nothing(model_spec, task.capability_space, ll))
    kit.check(PICKLES, lambda: check_pickles(spec))
    return kit.finish()


def _score_twice(src, task, task_spec, bank, seed: int, cues: bool, reads, rollout: bool
                 ) -> dict:
    """Bind ``src`` to a fresh, seeded context, score a batch, bind afresh, score it again:
    "deterministic" means same batch, same seed."""
    from capframe.interfaces import EvidenceBatch, EvidenceContext

    n_actions = task.action_space.n

    def simulator(c):
        return task_spec.factory(task_spec.params(), capabilities=c)

    def bind():
        src.bind(EvidenceContext(capability_space=task.capability_space, n_actions=n_actions,
                                 bank=bank, task=task, requirements=task.requirement_matrix,
                                 rng=np.random.default_rng(seed), simulator=simulator,
                                 initial_policy=getattr(bank, "random_policy", None)))

    bind()
    rng = np.random.default_rng(seed)
    if rollout:
        batch = _rollout_batch(task, rng, n_actions, cues, reads, seed)
    else:
        batch = EvidenceBatch.of(rng.integers(task.n_discrete_states, size=10).tolist(),
                                 rng.integers(n_actions, size=10),
                                 np.ones((10, n_actions), bool))
    out = {"ll": np.asarray(src.log_likelihood(batch), dtype=float)}
    bind()
    out["again"] = np.asarray(src.log_likelihood(batch), dtype=float)
    return out


def _shift_changes_nothing(model_spec, space, ll) -> None:
    a, b = (model_spec.factory(model_spec.params(), space=space,
                               log_prior=space.independent_log_prior(0.8))
            for _ in range(2))
    a.update(ll)
    b.update(ll + 123.0)
    require(np.allclose(a.probabilities, b.probabilities, atol=1e-12),
            "a constant shift mattered")
