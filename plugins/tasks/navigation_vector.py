"""The navigation task's lock-step path: many copies stepped as arrays.

:meth:`NavigationTask.vector_steps` returns a :class:`NavigationSteps`. It follows
:meth:`NavigationTask.reset_index` / :meth:`~NavigationTask.step_index` rule for rule and
draws the same uniforms in the same order per copy (a refusal draw only when a person who
can open is asked at a closed door, a slow-step draw only for a person with ``fast``, then
the perception draw), so a copy fed its task's own stream gives the same states, rewards
and flags. The task conformance kit checks this on seeded rollouts.
"""

from __future__ import annotations

import numpy as np

from capframe_plugins.tasks import navigation as nav


class NavigationSteps:
    """``n`` navigation copies with persons ``combinations`` (one index per copy)."""

    def __init__(self, task: "nav.NavigationTask", combinations):
        p = task.params
        self.params = p
        combos = np.asarray(combinations, dtype=np.intp)
        self.n = n = len(combos)
        space = task.capability_space
        self.fast = (combos >> space.names.index("fast")) & 1 == 1
        self.open = (combos >> space.names.index("open")) & 1 == 1
        moves = np.array(task._moves, dtype=np.intp)  # (cell, door bits, action, 2)
        self.move_to, self.moved = moves[..., 0], moves[..., 1]
        self.adjacent = np.array(task._adjacent, dtype=np.intp)
        self.goal = task._goal
        self.start = nav.START[1] * nav.WIDTH + nav.START[0]
        self.quantiles = np.array([q for q, _ in task._shift])
        self.cell = np.full(n, self.start, dtype=np.intp)
        self.doors = np.zeros(n, dtype=np.intp)
        self.distance = np.zeros(n, dtype=np.intp)
        self.t = np.zeros(n, dtype=np.intp)

    def _bucket(self, distance, u):
        """The rounded perceived distance from the perception uniforms (as ``_bucket``)."""
        if not len(self.quantiles):
            return distance
        q = self.quantiles
        up = (u[:, None] >= q).sum(axis=1)
        down = (u[:, None] < 1.0 - q).sum(axis=1)
        return np.clip(distance + np.where(up > 0, up, -down), 0, nav.N_DIST - 1)

    def _index(self, rows, d):
        return (self.cell[rows] * nav.N_DIST + d) * 4 + self.doors[rows]

    def reset(self, rows: np.ndarray, uniforms) -> np.ndarray:
        """Start an episode in the copies ``rows``; their state indices."""
        p = self.params
        first = uniforms.take(rows) < p.door_open_p
        second = uniforms.take(rows) < p.door_open_p
        self.cell[rows] = self.start
        self.doors[rows] = first.astype(np.intp) | (second.astype(np.intp) << 1)
        self.distance[rows] = 0
        self.t[rows] = 0
        return self._index(rows, self._bucket(self.distance[rows], uniforms.take(rows)))

    def step(self, rows: np.ndarray, actions: np.ndarray, uniforms):
        """One step of the copies ``rows`` with ``actions``: ``(states, rewards, terminated,
        truncated)`` as arrays."""
        p = self.params
        cell, doors, dist = self.cell[rows], self.doors[rows], self.distance[rows]
        asking = actions == nav.OPEN_DOOR
        closed = np.where(asking, self.adjacent[cell] & ~doors, 0)
        ask = np.flatnonzero((closed != 0) & self.open[rows])
        if len(ask):
            opened = uniforms.take(rows[ask]) >= p.refuse_p
            doors[ask[opened]] |= closed[ask[opened]]
        move = np.where(asking, 0, actions)
        moved = np.where(asking, 0, self.moved[cell, doors, move])
        cell = np.where(asking, cell, self.move_to[cell, doors, move])
        fast = np.flatnonzero(self.fast[rows])
        caught = np.zeros(len(rows), dtype=bool)
        if len(fast):
            caught[fast] = uniforms.take(rows[fast]) >= p.slow_step_p
        dist = np.where(caught, 0, np.maximum(dist + moved - 1, 0))
        reward = np.full(len(rows), p.step_reward)
        behind = dist > 1
        reward[behind] += p.distance_penalty
        dist[behind] = 0
        t = self.t[rows] + 1
        terminated = cell == self.goal
        reward[terminated] += p.goal_reward
        truncated = ~terminated & (t >= p.max_steps)
        self.cell[rows], self.doors[rows], self.distance[rows], self.t[rows] = \
            cell, doors, dist, t
        states = self._index(rows, self._bucket(dist, uniforms.take(rows)))
        return states, reward, terminated, truncated
