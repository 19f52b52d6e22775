"""A step budget for the benchmarks: wraps a task so that a learning loop stops after
exactly ``budget`` environment steps (``Done``)."""

from __future__ import annotations


class Done(Exception):
    """The budget is spent."""


class Counting:
    """Stops a loop after exactly ``budget`` steps (one extra call per step on capframe's
    side only, so the ratios are conservative)."""

    def __init__(self, task, budget):
        self.task, self.left = task, budget
        self.action_space = task.action_space

    def reset_index(self, **kw):
        return self.task.reset_index(**kw)

    def step_index(self, a):
        self.left -= 1
        if self.left < 0:
            raise Done
        return self.task.step_index(a)

    def cues(self):
        return self.task.cues()
