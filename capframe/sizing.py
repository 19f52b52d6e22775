"""What a run will make, known before it starts: jobs, agent-episodes, and the memory and
disk they take, checked against the machine before anything runs."""

from __future__ import annotations

import os

import attrs

from capframe.errors import ConfigError


@attrs.frozen
class RunSize:
    """What a run will make, known before it starts: its jobs, agent-episodes (one return
    each) and at most how many estimate cells (one marginal of one capability at one
    recorded update)."""

    jobs: int
    agent_episodes: int
    estimate_cells: int

    @property
    def memory_bytes(self) -> int:
        return (self.agent_episodes * MEMORY_BYTES_PER_RETURN
                + self.estimate_cells * MEMORY_BYTES_PER_ESTIMATE)

    @property
    def disk_bytes(self) -> int:
        return (self.agent_episodes * DISK_BYTES_PER_RETURN
                + self.estimate_cells * DISK_BYTES_PER_ESTIMATE)

    def describe(self) -> str:
        return (f"{self.jobs} jobs, {self.agent_episodes} agent-episodes: at most about "
                f"{_mib(self.memory_bytes)} of memory and {_mib(self.disk_bytes)} on disk")


MEMORY_BYTES_PER_RETURN = 128
MEMORY_BYTES_PER_ESTIMATE = 128
"""Memory of one merged return and one estimate cell as Python rows: upper estimates, the
measured cost is below them (benchmarks/bench_run_size.py prints both)."""
DISK_BYTES_PER_RETURN = 64
DISK_BYTES_PER_ESTIMATE = 96
"""CSV bytes of one return and one estimate cell, parts and merged files together."""
DEFAULT_HORIZON = 200
"""Steps per episode assumed for a task whose parameters declare no ``max_steps``."""
MEMORY_SHARE_LIMIT = 0.5
"""A run whose estimated memory exceeds this share of the machine's is refused unless
``allow_large``."""


def _mib(n: int) -> str:
    return f"{n / 2**20:,.0f} MiB" if n < 2**40 else f"{n / 2**40:,.0f} TiB"


def _physical_memory() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return None


def run_size(cfg, n_combinations: int, k: int) -> RunSize:
    """The size of experiment config ``cfg`` over ``n_combinations`` persons with ``k``
    capabilities: an estimating agent records at most one update per ``batch_length``
    steps of an episode of at most ``max_steps`` (the task's or the online person's,
    whichever is longer, else :data:`DEFAULT_HORIZON`), every ``record_every``-th of them,
    plus the prior; with ``record_contributions``, each update's rows per source too."""
    e = cfg.experiment
    jobs = e.trials * n_combinations
    estimating = sum(a != "rl" for a in e.agents)
    person = getattr(cfg.person, "task_params", None)  # the online person's task, if set
    horizon = max(getattr(p, "max_steps", DEFAULT_HORIZON) for p in (cfg.task.params, person)
                  if p is not None)
    per_episode = -(-horizon // cfg.agent.batch_length) / e.record_every
    cells = int(jobs * estimating * k * (e.episodes * per_episode + 1))
    if e.record_contributions:  # one row per update, source and capability, three values
        cells *= 1 + 3 * max(1, len([c for c in cfg.evidence if c.enabled]))
    return RunSize(jobs, jobs * len(e.agents) * e.episodes, cells)


def check_size(size: RunSize, allow_large: bool) -> None:
    """Refuse, before anything runs, a run too big for this machine's memory."""
    memory = _physical_memory()
    if allow_large or memory is None or size.memory_bytes <= MEMORY_SHARE_LIMIT * memory:
        return
    raise ConfigError(
        f"this run is too large for this machine: {size.describe()}, and the machine has "
        f"{_mib(memory)}; lower experiment.trials or experiment.episodes, or pass "
        "--allow-large to run it anyway")
