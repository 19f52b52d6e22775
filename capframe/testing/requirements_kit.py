"""The task kit's check of ``C(a)``: :func:`check_requirements`.

A task that declares ``has_factored_outcomes = True`` promises that what follows action
``a`` (the next state, the reward, whether the episode ends) depends only on the person's
capabilities in ``C(a)`` (the structure a factored capability model relies on). Two persons
who differ only outside ``C(a)`` must then meet the same outcome distribution for ``a`` in
every state. The check compares such pairs: exactly on the task's ``transition_model()``
where it gives one, otherwise on seeded simulations, with a likelihood-ratio test at a
level strict enough (``1e-9``) that sampling noise in a correct stochastic task never fails.
"""

from __future__ import annotations

import math

import numpy as np

from capframe.testing.report import require

EXACT_TOLERANCE = 1e-9
"""Largest difference of two model entries that counts as equal."""
LEVEL = 1e-9
"""A difference is flagged when a chi-square tail bound on its G statistic is below this."""
MIN_VISITS = 10
"""Fewest visits of ``(s, a)`` per person for the state to enter the test."""
MIN_CELL = 5
"""Outcomes seen fewer times (both persons together) share one "other" cell."""


def check_requirements(spec, *, seed: int = 0, n_steps: int | None = None,
                       random_pairs: int = 12) -> None:
    """For each action ``a``, pairs of persons differing only outside ``C(a)`` must have the
    same outcome distribution for ``a`` in every state: for ``k <= 6`` every pair ``c``,
    ``c ^ outside(a)``; beyond, the all-capable person against ``C(a)`` kept and everything
    else flipped, plus ``random_pairs`` pairs drawn with a generator seeded by ``seed``.
    Exact against ``transition_model()`` where the task gives one (tolerance
    :data:`EXACT_TOLERANCE`); otherwise empirical, ``n_steps`` random actions per person
    (the same actions and world seed for every person; by default
    :func:`steps_per_person`). Raises
    :class:`~capframe.testing.ConformanceError` naming the action, ``C(a)``, the capability
    that changes its outcome, the state and both outcome distributions."""
    probe = spec.factory(spec.params())
    pairs = requirement_pairs(probe, seed, random_pairs)
    full = probe.capability_space.n_combinations - 1
    if spec.factory(spec.params(), capabilities=full).transition_model() is not None:
        side = _Models(spec)
    else:
        persons = len({c for _, *pair in pairs for c in pair})
        side = _Simulations(spec, seed, n_steps or steps_per_person(probe, persons))
    for a, c, c2 in pairs:
        found = side.difference(a, c, c2)
        if found is not None:
            raise_for(probe, a, c, c2, side, found)


STEPS_PER_CELL = 30
"""Random steps per state and action that a simulated person gets, within the bounds of
:func:`steps_per_person`."""
TOTAL_STEPS = 250_000
"""Simulated steps of all persons together, at most (about a second for a fast task)."""


def steps_per_person(probe, persons: int) -> int:
    """:data:`STEPS_PER_CELL` per state and action, at least 3,000 and at most 20,000, and
    the persons together at most :data:`TOTAL_STEPS`."""
    want = STEPS_PER_CELL * probe.n_discrete_states * probe.action_space.n
    return max(1000, min(max(3000, want), 20_000, TOTAL_STEPS // max(1, persons)))


def _mask(probe, a: int) -> int:
    return sum(1 << int(j) for j in np.flatnonzero(probe.requirement_matrix[a]))


def requirement_pairs(probe, seed: int = 0, random_pairs: int = 12) -> list[tuple]:
    """``(a, c, c2)`` triples: persons ``c`` and ``c2`` differ only outside ``C(a)``: for
    k <= 6 every person against each one-capability change outside ``C(a)``; beyond, the
    all-capable person against all of them at once and each one alone, and a seeded
    sample of both kinds."""
    space = probe.capability_space
    full, n_actions = space.n_combinations - 1, probe.action_space.n
    outside = [full & ~_mask(probe, a) for a in range(n_actions)]
    bits = [[1 << j for j in range(space.k) if out >> j & 1] for out in outside]
    if space.k <= 6:  # every person against all changes outside C(a) at once and against
        # each one-capability change: complete, as such changes join every such pair
        return [(a, c, c ^ out) for a, out in enumerate(outside) if out
                for c in range(full + 1) if c < c ^ out] + \
            [(a, c, c ^ b) for a, flips in enumerate(bits) for b in flips
             for c in range(full + 1) if c < c ^ b]
    pairs = [(a, full, full ^ out) for a, out in enumerate(outside) if out]
    pairs += [(a, full, full ^ b) for a, flips in enumerate(bits) for b in flips]
    rng = np.random.default_rng(seed)
    actions = [a for a, out in enumerate(outside) if out]
    for _ in range(random_pairs if actions else 0):
        a = actions[int(rng.integers(len(actions)))]
        c = int(rng.integers(full + 1))
        pairs.append((a, c, c ^ outside[a]))
        pairs.append((a, c, c ^ bits[a][int(rng.integers(len(bits[a])))]))
    return pairs


class _Models:
    """Outcomes from ``transition_model()``, one model per person, cached."""

    exact = True

    def __init__(self, spec):
        self.spec, self.cache = spec, {}

    def model(self, c: int):
        if c not in self.cache:
            task = self.spec.factory(self.spec.params(), capabilities=c)
            self.cache[c] = task.transition_model()
        return self.cache[c]

    def difference(self, a: int, c: int, c2: int):
        """The first state where action ``a``'s row or expected reward differs, or None."""
        m, m2 = self.model(c), self.model(c2)
        gap = np.abs(m.probs[:, a, :] - m2.probs[:, a, :]).max(axis=1)
        gap = np.maximum(gap, np.abs(m.rewards[:, a] - m2.rewards[:, a]))
        bad = np.flatnonzero(gap > EXACT_TOLERANCE)
        return int(bad[0]) if len(bad) else None

    def describe(self, c: int, a: int, s: int) -> str:
        m = self.model(c)
        row = m.probs[s, a]
        parts = [f"s'={int(t)}: {row[t]:.4g}" for t in np.flatnonzero(row > 0)[:8]]
        if np.count_nonzero(row > 0) > 8:
            parts.append("...")
        end = 1.0 - row.sum()
        if end > EXACT_TOLERANCE:
            parts.append(f"episode ends: {end:.4g}")
        return f"{{{', '.join(parts)}}}, expected reward {m.rewards[s, a]:.6g}"


class _Simulations:
    """Outcome counts ``(s, a) -> {(s', reward, terminated): n}`` per person, from
    ``n_steps`` seeded random actions (the same for every person), cached."""

    exact = False

    def __init__(self, spec, seed: int, n_steps: int):
        self.spec, self.seed, self.n_steps, self.cache = spec, seed, n_steps, {}

    def counts(self, c: int) -> dict:
        if c not in self.cache:
            task = self.spec.factory(self.spec.params(), capabilities=c)
            actions = np.random.default_rng(self.seed).integers(task.action_space.n,
                                                                size=self.n_steps)
            out: dict = {}
            s = task.reset_index(seed=self.seed)
            for a in actions.tolist():
                s2, r, te, tr = task.step_index(a)
                cell = out.setdefault((s, a), {})
                key = (int(s2), round(float(r), 9), bool(te))
                cell[key] = cell.get(key, 0) + 1
                s = task.reset_index() if te or tr else s2
            self.cache[c] = out
        return self.cache[c]

    def difference(self, a: int, c: int, c2: int):
        """The state that contributes most to a significant difference, or None."""
        log_p, s = outcome_test(self.counts(c), self.counts(c2), a)
        return s if log_p < math.log(LEVEL) else None

    def describe(self, c: int, a: int, s: int) -> str:
        cell = self.counts(c).get((s, a), {})
        n = sum(cell.values())
        top = sorted(cell.items(), key=lambda kv: -kv[1])
        parts = [f"(s'={s2}, r={r:g}{', ends' if te else ''}): {m / n:.3f}"
                 for (s2, r, te), m in top[:6]]
        if len(top) > 6:
            parts.append("...")
        return f"{{{', '.join(parts)}}} over {n} visits"


def outcome_test(counts, counts2, a: int) -> tuple[float, int | None]:
    """A G test (likelihood ratio) that action ``a`` has the same outcome distribution in
    both count tables, summed over the states both visited :data:`MIN_VISITS` times with
    ``a``: the log of a Chernoff bound on the chi-square tail (``<= 0``) and the state
    contributing most."""
    g_total, df_total, worst, worst_g = 0.0, 0, None, 0.0
    for (s, act), cell in counts.items():
        cell2 = counts2.get((s, act)) if act == a else None
        if not cell2:
            continue
        g, df = _g_statistic(cell, cell2)
        g_total, df_total = g_total + g, df_total + df
        if df and g > worst_g:
            worst, worst_g = s, g
    if df_total == 0 or g_total <= df_total:
        return 0.0, worst
    x = g_total / df_total  # P(chi2_df >= x df) <= (x e^(1 - x))^(df / 2)
    return df_total / 2 * (math.log(x) + 1.0 - x), worst


def _g_statistic(cell: dict, cell2: dict) -> tuple[float, int]:
    n, n2 = sum(cell.values()), sum(cell2.values())
    if n < MIN_VISITS or n2 < MIN_VISITS:
        return 0.0, 0
    rows: list[tuple[int, int]] = []
    other = [0, 0]
    for key in set(cell) | set(cell2):
        x, y = cell.get(key, 0), cell2.get(key, 0)
        if x + y >= MIN_CELL:
            rows.append((x, y))
        else:
            other[0] += x
            other[1] += y
    if sum(other):
        rows.append((other[0], other[1]))
    if len(rows) < 2:
        return 0.0, 0
    total = n + n2
    g = 0.0
    for x, y in rows:
        for obs, size in ((x, n), (y, n2)):
            if obs:
                g += obs * math.log(obs * total / (size * (x + y)))
    return 2.0 * g, len(rows) - 1


def _culprits(probe, side, a: int, c: int, c2: int) -> list[int]:
    """The capabilities in ``c ^ c2`` that alone change ``a``'s outcome (from ``c``)."""
    diff = c ^ c2
    bits = [j for j in range(probe.capability_space.k) if diff >> j & 1]
    if len(bits) == 1:
        return bits
    return [j for j in bits if side.difference(a, c, c ^ (1 << j)) is not None]


def raise_for(probe, a: int, c: int, c2: int, side, s: int) -> None:
    """The failure: the action, ``C(a)``, the capability, the state, both outcomes, the fix."""
    space = probe.capability_space
    name, req = probe.action_names[a], tuple(probe.action_requirements[a])
    hidden = _culprits(probe, side, a, c, c2)
    diff = [space.names[j] for j in range(space.k) if (c ^ c2) >> j & 1]
    caps = [space.names[j] for j in hidden] or diff
    what = (f"{caps[0]!r}" if len(caps) == 1 else
            "capabilities " + ", ".join(repr(x) for x in caps)
            + ("" if hidden else " (together)"))
    how = "exactly, from transition_model()" if side.exact else "in seeded simulations"
    require(False,
            f"the outcome of action {name!r} (C(a) = {req!r}) depends on {what}, outside "
            f"C(a) ({how}): in state {s}, person {space.combination_name(c)!r} meets "
            f"{side.describe(c, a, s)}, but person {space.combination_name(c2)!r}, who "
            f"differs only in {', '.join(diff)}, meets {side.describe(c2, a, s)}. Declare "
            f"{' and '.join(repr(x) for x in caps)} in action_requirements for {name!r}, "
            "or make its outcome independent of "
            f"{'it' if len(caps) == 1 else 'them'} (or do not set has_factored_outcomes)")
