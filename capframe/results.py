"""Summaries of an experiment's CSVs: the numbers behind the README tables."""

from __future__ import annotations

import csv
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from capframe.agent import AGENTS


def read_returns(out: Path) -> dict[str, dict[tuple[int, str], list[float]]]:
    """agent -> (trial, combination) -> returns by episode."""
    data: dict[str, dict[tuple[int, str], list[float]]] = defaultdict(lambda: defaultdict(list))
    with open(Path(out) / "returns.csv", newline="") as f:
        for agent, trial, combo, ep, g in list(csv.reader(f))[1:]:
            data[agent][(int(trial), combo)].append(float(g))
    return data


def read_estimates(out: Path):
    """agent -> (trial, combination) -> capability -> [(step, probability)]."""
    data = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
    with open(Path(out) / "estimates.csv", newline="") as f:
        for agent, trial, combo, step, cap, p in list(csv.reader(f))[1:]:
            data[agent][(int(trial), combo)][cap].append((int(step), float(p)))
    return data


def mean_ci(x: np.ndarray) -> tuple[float, float]:
    """Mean and half-width of a normal 95% interval over the first axis."""
    x = np.asarray(x, dtype=np.float64)
    if len(x) < 2:
        return float(np.mean(x)), 0.0
    return float(np.mean(x)), float(1.96 * np.std(x, ddof=1) / np.sqrt(len(x)))


def summarise(out: Path, cfg, space) -> dict[str, Any]:
    out = Path(out)
    d = cfg.agent.threshold
    early = cfg.experiment.early_episodes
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
    est_path = out / "estimates.csv"
    if est_path.exists():
        est = read_estimates(out)
        for agent, runs in est.items():
            correct = {"present": [], "absent": []}
            per_cap = defaultdict(list)
            steps_to_right = []
            never = 0
            for (trial, combo), caps in runs.items():
                true = space.combination_index(combo)
                series = None
                for j, name in enumerate(space.names):
                    seq = caps[name]
                    present = bool(true >> j & 1)
                    final = seq[-1][1]
                    ok = (final >= d) if present else (final < d)
                    correct["present" if present else "absent"].append(ok)
                    per_cap[f"{name}={'1' if present else '0'}"].append(ok)
                    right = np.array([(p >= d) == present for _, p in seq])
                    series = right if series is None else series & right
                steps = np.array([s for s, _ in caps[space.names[0]]])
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
