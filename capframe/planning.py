"""Exact optimal values of a task that declares its model (:meth:`Task.transition_model`).

A learned policy bank is only as good as its learner: Eq. 4 scores the robot's actions
against ``pi*(a | s, c)``, and a bank whose values are off by a few tenths of a reward unit
in the states the robot visits online changes the evidence (docs/results/dqn.md measures
this for the DQN bank). For a task small enough to enumerate, value iteration on the
declared model gives the ground truth ``Q*(s, a | c)``, so that a bank's error can be
measured, and an exact bank built (:func:`exact_tables`).

The model is the discounted, infinite-horizon MDP over the task's state indices, the one
the learners bootstrap towards (they bootstrap through a time-limit truncation too): the
time limit is not part of it.
"""

from __future__ import annotations

import attrs
import numpy as np


@attrs.frozen(eq=False)
class TabularModel:
    """``probs[s, a, s2]``: probability of reaching non-terminal state ``s2``; the mass
    missing from a row, ``1 - probs[s, a].sum()``, is the probability that the step ends the
    episode (``terminated``). ``rewards[s, a]``: expected reward of the step."""

    probs: np.ndarray
    rewards: np.ndarray
    note: str = ""
    """Where the model departs from the simulator, if anywhere (e.g. an event of negligible
    probability that it leaves out)."""

    def __attrs_post_init__(self):
        p, r = self.probs, self.rewards
        if p.ndim != 3 or p.shape[0] != p.shape[2] or r.shape != p.shape[:2]:
            raise ValueError(f"probs must be (n, A, n) and rewards (n, A), got {p.shape} and "
                             f"{r.shape}")
        total = p.sum(axis=2)
        if np.any(p < 0) or np.any(total > 1 + 1e-9):
            raise ValueError("each probs[s, a] must be non-negative and sum to at most 1")


def value_iteration(model: TabularModel, gamma: float, *, tol: float = 1e-10,
                    max_iter: int = 100_000) -> np.ndarray:
    """``Q*`` as an ``(n, A)`` array: iterate ``Q <- R + gamma P max_a Q`` until the largest
    change is below ``tol`` (a sup-norm contraction for ``gamma < 1``)."""
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"value iteration needs 0 <= gamma < 1, got {gamma!r}")
    n, a, _ = model.probs.shape
    flat = model.probs.reshape(n * a, n)
    q = np.zeros((n, a))
    for _ in range(max_iter):
        new = model.rewards + gamma * (flat @ q.max(axis=1)).reshape(n, a)
        if np.abs(new - q).max() < tol:
            return new
        q = new
    raise RuntimeError(f"value iteration did not converge to {tol} in {max_iter} sweeps")


def exact_tables(task_factory, space, gamma: float) -> np.ndarray:
    """``(2**k, n, A)``: ``Q*`` for every capability combination, in the bank's order.
    ``task_factory(c)`` builds the task with combination ``c``; the task must implement
    :meth:`Task.transition_model`."""
    out = []
    for c in range(space.n_combinations):
        task = task_factory(c)
        model = task.transition_model()
        if model is None:
            raise TypeError(f"{type(task).__name__} declares no transition model "
                            "(Task.transition_model returns None)")
        out.append(value_iteration(model, gamma))
    return np.stack(out)
