"""Summaries of an experiment's CSVs: the numbers behind the README tables."""

from __future__ import annotations

import csv
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from capframe.agent import AGENTS


Returns = dict[str, dict[tuple[int, str], list[float]]]
"""agent -> (trial, combination name) -> return per episode."""
Estimates = dict[str, dict[tuple[int, str], list[tuple[int, tuple[float, ...]]]]]
"""agent -> (trial, combination name) -> [(evidence step, marginals in capability order)]."""


def read_returns(out: Path) -> Returns:
    data: Returns = defaultdict(lambda: defaultdict(list))
    with open(Path(out) / "returns.csv", newline="") as f:
        for agent, trial, combo, ep, g in list(csv.reader(f))[1:]:
            data[agent][(int(trial), combo)].append(float(g))
    return data


def read_estimates(out: Path, capability_names) -> Estimates:
    index = {n: j for j, n in enumerate(capability_names)}
    k = len(index)
    cells: dict = {}
    with open(Path(out) / "estimates.csv", newline="") as f:
        for agent, trial, combo, step, cap, p in list(csv.reader(f))[1:]:
            key = (agent, int(trial), combo, int(step))
            row = cells.get(key)
            if row is None:
                row = cells[key] = [0.0] * k
            row[index[cap]] = float(p)
    data: Estimates = defaultdict(lambda: defaultdict(list))
    for (agent, trial, combo, step), marg in cells.items():
        data[agent][(trial, combo)].append((step, tuple(marg)))
    return data


def mean_ci(x: np.ndarray) -> tuple[float, float]:
    """Mean and half-width of a normal 95% interval over the first axis."""
    x = np.asarray(x, dtype=np.float64)
    if len(x) < 2:
        return float(np.mean(x)), 0.0
    return float(np.mean(x)), float(1.96 * np.std(x, ddof=1) / np.sqrt(len(x)))


def summarise(out: Path, cfg, space, returns: Returns | None = None,
              estimates: Estimates | None = None) -> dict[str, Any]:
    """The README's numbers. Reads the CSVs in ``out`` unless the data are given."""
    out = Path(out)
    d = cfg.agent.threshold
    early = cfg.experiment.early_episodes
    if returns is None:
        returns = read_returns(out)
    summary: dict[str, Any] = {"early_episodes": early, "threshold": d, "agents": {}}
    for agent in AGENTS:
        if agent not in returns:
            continue
        runs = returns[agent]
        mat = np.array([runs[k] for k in sorted(runs)])
        n_ep = mat.shape[1]
        e = min(early, n_ep)
        late = max(1, n_ep // 10)
        s = {
            "runs": int(mat.shape[0]),
            "early_mean": mean_ci(mat[:, :e].mean(axis=1)),
            "all_mean": mean_ci(mat.mean(axis=1)),
            "last_mean": mean_ci(mat[:, -late:].mean(axis=1)),
            "first_episode": mean_ci(mat[:, 0]),
            "early_by_combination": {},
        }
        for combo in sorted({c for _, c in runs}):
            sub = np.array([v for (t, c), v in sorted(runs.items()) if c == combo])
            s["early_by_combination"][combo] = mean_ci(sub[:, :e].mean(axis=1))
        summary["agents"][agent] = s
    if estimates is None and (out / "estimates.csv").exists():
        estimates = read_estimates(out, space.names)
    for agent, runs in (estimates or {}).items():
        correct = {"present": [], "absent": []}
        per_cap = defaultdict(list)
        steps_to_right = []
        never = 0
        for (trial, combo), seq in runs.items():
            true = space.combination_index(combo)
            steps = np.array([s for s, _ in seq])
            marg = np.array([m for _, m in seq])  # (updates, k)
            present = np.array([bool(true >> j & 1) for j in range(space.k)])
            right = (marg >= d) == present[None, :]
            for j, name in enumerate(space.names):
                ok = bool(right[-1, j])
                correct["present" if present[j] else "absent"].append(ok)
                per_cap[f"{name}={int(present[j])}"].append(ok)
            series = right.all(axis=1)
            # first step from which the thresholded estimate stays right to the end
            wrong = np.flatnonzero(~series)
            if len(wrong) == 0:
                steps_to_right.append(0)
            elif wrong[-1] + 1 < len(series):
                steps_to_right.append(int(steps[wrong[-1] + 1]))
            else:
                never += 1
        summary["agents"].setdefault(agent, {})["estimates"] = {
            "final_correct_present": float(np.mean(correct["present"])) if correct["present"] else None,
            "final_correct_absent": float(np.mean(correct["absent"])) if correct["absent"] else None,
            "final_correct_by_capability": {k: float(np.mean(v)) for k, v in sorted(per_cap.items())},
            "runs_all_right_at_end": 1.0 - never / max(1, len(runs)),
            "median_steps_until_right_for_good": float(np.median(steps_to_right)) if steps_to_right else None,
        }
    return summary
