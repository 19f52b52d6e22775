"""PNG plots of an experiment (matplotlib, Agg backend): returns (paper Fig. 2), the
capability marginals over evidence steps (paper Fig. 5) and, per person combination, how
often and how fast the estimate becomes right (``convergence.png``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from capframe.agent import AGENTS
from capframe.results import read_estimates, read_returns
from capframe.trace import Trace

COLORS = {"rl": "tab:gray", "rlc": "tab:blue", "rlc-kexp": "tab:red"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_returns(out: Path, early: int, title: str = "", data=None) -> Path:
    plt = _plt()
    data = read_returns(out) if data is None else data
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for agent in AGENTS:
        if agent not in data:
            continue
        mat = np.array([data[agent][k] for k in sorted(data[agent])])
        m = mat.mean(axis=0)
        h = 1.96 * mat.std(axis=0, ddof=1) / np.sqrt(len(mat)) if len(mat) > 1 else 0 * m
        x = np.arange(1, mat.shape[1] + 1)
        for ax, sl in ((axes[0], slice(None)), (axes[1], slice(0, early))):
            ax.plot(x[sl], m[sl], color=COLORS[agent], label=agent, lw=1)
            ax.fill_between(x[sl], (m - h)[sl], (m + h)[sl], color=COLORS[agent], alpha=0.25)
    axes[0].set_title(f"{title}: all episodes" if title else "all episodes")
    axes[1].set_title(f"first {early} episodes")
    for ax in axes:
        ax.set_xlabel("episode")
        ax.set_ylabel(f"mean return (95% CI, n = {len(mat)})")
        ax.legend()
        ax.grid(alpha=0.3)
    return _save(fig, out, "returns.png")


def plot_estimates(out: Path, space, combos, threshold: float, max_step: int | None = None,
                   data=None) -> Path | None:
    plt = _plt()
    est = read_estimates(out, space.names) if data is None else data
    agents = [a for a in AGENTS if a in est]
    if not agents or not combos:
        return None
    fig, axes = plt.subplots(len(agents), len(combos), figsize=(4.5 * len(combos),
                             3.2 * len(agents)), squeeze=False)
    for i, agent in enumerate(agents):
        for j, combo in enumerate(combos):
            ax = axes[i][j]
            runs = [Trace.of(v, space.k) for (t, c), v in sorted(est[agent].items())
                    if c == combo]
            # up to the last step every trial reached, so each point averages all trials
            horizon = min(int(r.steps[-1]) for r in runs) if runs else 0
            if max_step is not None:
                horizon = min(horizon, max_step)
            steps, means = _mean_by_step(runs, horizon, space.k)
            for j, name in enumerate(space.names):
                ax.plot(steps, means[:, j], label=f"P({name})")
            ax.set_xscale("symlog", linthresh=100)  # early steps readable, whole run shown
            ax.axhline(threshold, color="k", ls=":", lw=1)
            ax.set_ylim(-0.02, 1.02)
            ax.set_title(f"{agent}, person: {combo} (n = {len(runs)})")
            ax.set_xlabel("state-action pairs used as evidence (linear to 100, then log)")
            ax.set_ylabel("mean marginal")
            ax.legend(fontsize=8)
            ax.grid(alpha=0.3)
    return _save(fig, out, "estimates.png")


def _mean_by_step(runs, horizon: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The mean estimate of ``runs`` (:class:`~capframe.trace.Trace`, each starting at step
    0) over the evidence steps up to ``horizon``: ``(steps, (len(steps), k) means)``. At
    each step every run counts with its latest estimate at or before it (records fall at
    different steps in different runs), so each point averages all runs. The steps are
    those any run recorded, every one up to 100 and at most :data:`MAX_LINE_POINTS` in all
    (log-spaced above 100; the symlog axis shows no more)."""
    runs = [r for r in runs if len(r) and r.steps[0] <= horizon]
    if not runs:
        return np.zeros(0, int), np.zeros((0, k))
    steps = _thin(np.unique(np.concatenate([r.steps[r.steps <= horizon] for r in runs])))
    total = np.zeros((len(steps), k))
    for r in runs:
        total += r.marginals[np.searchsorted(r.steps, steps, side="right") - 1]
    return steps.astype(int), total / len(runs)


MAX_LINE_POINTS = 2000
"""Points drawn per marginal's line at most: beyond it, log-spaced steps above 100 (the
symlog axis shows no more; a navigation run records ~12,000 steps per line)."""


def _thin(steps: np.ndarray) -> np.ndarray:
    """``steps`` (increasing), every one up to 100 and log-spaced ones beyond, at most
    about :data:`MAX_LINE_POINTS`."""
    if len(steps) <= MAX_LINE_POINTS:
        return steps
    head = np.flatnonzero(steps <= 100)
    grid = np.geomspace(max(steps[0], 100), steps[-1], MAX_LINE_POINTS - len(head))
    tail = np.searchsorted(steps, grid).clip(0, len(steps) - 1)
    return steps[np.unique(np.concatenate([head, tail, [len(steps) - 1]]))]


MAX_PLOTTED_PERSONS = 16
"""Default ``plot_combinations``: the persons run who lack a capability, at most this many."""


def plot_all(out: Path, cfg, space, returns=None, estimates=None) -> list[Path]:
    from capframe.experiment import combinations

    combos = list(cfg.experiment.plot_combinations) or [
        space.combination_name(c) for c in combinations(cfg, space)
        if c != space.n_combinations - 1][:MAX_PLOTTED_PERSONS]
    paths = [plot_returns(out, cfg.experiment.early_episodes, cfg.task.name, returns)]
    p = plot_estimates(out, space, combos, cfg.agent.threshold, data=estimates)
    if p:
        paths.append(p)
        from capframe.results import convergence

        est = read_estimates(out, space.names) if estimates is None else estimates
        p = plot_convergence(out, space, convergence(
            est, space, cfg.agent.threshold,
            truth=lambda n: cfg.person.final(space, space.combination_index(n))))
        if p:
            paths.append(p)
    return paths


def plot_convergence(out: Path, space, tables: dict) -> Path | None:
    """Per person combination (rows): the share of runs whose estimate of each capability is
    right at the end (heat map, one panel per agent) and the median evidence pairs until the
    whole estimate is right for good (bars); ``tables`` is
    :func:`capframe.results.convergence`'s result."""
    plt = _plt()
    agents = [a for a in AGENTS if a in tables]
    if not agents:
        return None
    combos = list(tables[agents[0]])
    fig, axes = plt.subplots(1, len(agents) + 1, figsize=(3.2 * len(agents) + 5,
                             0.32 * len(combos) + 1.8), squeeze=False)
    for ax, agent in zip(axes[0], agents):
        table = tables[agent]
        grid = np.array([[table[c]["capability_right_at_end"][n] for n in space.names]
                         for c in combos])
        ax.imshow(grid, vmin=0, vmax=1, cmap="RdYlGn", aspect="auto")
        for i in range(grid.shape[0]):
            for j in range(grid.shape[1]):
                ax.text(j, i, f"{grid[i, j]:.2f}", ha="center", va="center", fontsize=7)
        ax.set_xticks(range(space.k), space.names)
        ax.set_yticks(range(len(combos)), combos, fontsize=8)
        ax.set_title(f"{agent}: share right at the end", fontsize=9)
    ax = axes[0][-1]
    width = 0.8 / len(agents)
    for k, agent in enumerate(agents):
        table = tables[agent]
        med = [table[c]["median_steps"] for c in combos]
        y = np.arange(len(combos)) + (k - (len(agents) - 1) / 2) * width
        ax.barh(y, [m if m is not None else 0 for m in med], height=width,
                color=COLORS[agent], label=agent)
        for yy, m, c in zip(y, med, combos):
            share = table[c]["right_at_end"]
            label = " never" if m is None else f" {share:.2f} right"
            ax.text(m or 0, yy, label, va="center", fontsize=6, color=COLORS[agent])
    ax.set_yticks(range(len(combos)), combos, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("evidence pairs")
    ax.set_title("median pairs until the estimate is right for good\n(over the runs right "
                 "at the end; label: their share)", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="x")
    return _save(fig, out, "convergence.png")


def _save(fig, out, name: str) -> Path:
    plt = _plt()
    fig.tight_layout()
    path = Path(out) / name
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
