"""Summaries of an experiment's CSVs: the numbers behind the README tables."""

from __future__ import annotations

import csv
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from capframe.agent import AGENTS
from capframe.trace import Trace


Returns = dict[str, dict[tuple[int, str], list[float]]]
"""agent -> (trial, combination name) -> return per episode."""
Estimates = dict[str, dict[tuple[int, str], Trace]]
"""agent -> (trial, combination name) -> the run's :class:`~capframe.trace.Trace` (read as
``[(evidence step, marginals in capability order)]``; such a list is accepted too)."""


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
    runs: dict = defaultdict(lambda: defaultdict(list))
    for (agent, trial, combo, step), marg in cells.items():
        runs[agent][(trial, combo)].append((step, marg))
    data: Estimates = defaultdict(dict)
    for agent, by_run in runs.items():
        data[agent] = {key: Trace.of(seq) for key, seq in by_run.items()}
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
    person = getattr(cfg, "person", None)

    def truth(name: str) -> int:
        """The person's combination at the end of the run (``[person]`` changes)."""
        c = space.combination_index(name)
        return person.final(space, c) if person is not None else c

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
        summary["agents"].setdefault(agent, {})["estimates"] = _estimate_summary(
            agent, runs, space, d, cfg.experiment.episodes, truth)
    return summary


def _estimate_summary(agent: str, runs, space, d: float, episodes: int, truth) -> dict:
    """One agent's estimates: right at the end per capability (present and absent), the
    runs all right at the end, pairs until right for good, and per combination."""
    correct = {"present": [], "absent": []}
    per_cap = defaultdict(list)
    steps_to_right = []
    never = 0
    for (trial, combo), seq in runs.items():
        true = truth(combo)
        trace = Trace.of(seq, space.k)
        steps, marg = trace.steps, trace.marginals  # (updates,), (updates, k)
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
    return {
        "final_correct_present": float(np.mean(correct["present"])) if correct["present"] else None,
        "final_correct_absent": float(np.mean(correct["absent"])) if correct["absent"] else None,
        "final_correct_by_capability": {k: float(np.mean(v)) for k, v in sorted(per_cap.items())},
        "runs_all_right_at_end": 1.0 - never / max(1, len(runs)),
        "median_steps_until_right_for_good": float(np.median(steps_to_right)) if steps_to_right else None,
        "by_combination": convergence({agent: runs}, space, d, episodes,
                                      truth=truth)[agent],
    }


def run_convergence(seq: Trace | list, true: int, threshold: float) -> dict[str, Any]:
    """When one run's thresholded estimate is right: ``seq`` is ``[(evidence step,
    marginals)]`` from the prior on, ``true`` the person's combination. Capability ``j`` is
    estimated present iff its marginal is ``>= threshold``; the estimate is right when every
    capability is. Returns ``right_at_end``; ``first_right`` (first step it is right, or
    None); ``right_for_good`` (the step from which it stays right to the end, None when it
    is wrong at the end); ``fraction_right`` (of the recorded updates); and per capability
    ``capability_right_for_good`` (step or None)."""
    trace = Trace.of(seq)
    steps, marg = trace.steps, trace.marginals
    present = np.array([bool(true >> j & 1) for j in range(marg.shape[1])])
    right_each = (marg >= threshold) == present[None, :]
    right = right_each.all(axis=1)

    def for_good(ok: np.ndarray) -> int | None:
        if not ok[-1]:
            return None
        wrong = np.flatnonzero(~ok)
        return int(steps[wrong[-1] + 1]) if len(wrong) else int(steps[0])

    first = np.flatnonzero(right)
    return {
        "right_at_end": bool(right[-1]),
        "first_right": int(steps[first[0]]) if len(first) else None,
        "right_for_good": for_good(right),
        "fraction_right": float(right.mean()),
        "capability_right_for_good": [for_good(right_each[:, j])
                                      for j in range(right_each.shape[1])],
        "final_step": int(steps[-1]),
    }


def convergence(estimates: Estimates, space, threshold: float,
                episodes: int | None = None, truth=None) -> dict[str, dict[str, dict[str, Any]]]:
    """How often and how fast the thresholded estimate becomes right and stays right, per
    agent and person combination (over trials): ``runs``; ``right_at_end`` (fraction of
    runs); ``median_steps`` / ``mean_steps`` until right for good (evidence pairs, over the
    runs right at the end); ``median_first_right`` (first time right, over runs ever right);
    ``fraction_right`` (mean share of updates on the right side); per capability the fraction
    right at the end and ``capability_median_steps``, the median pairs until that capability
    is right for good (over the runs where it is right at the end). With ``episodes`` (per
    trial), ``median_episodes`` converts the steps at each run's own mean rate of evidence
    pairs per episode (``final_step / episodes``: approximate, the rate is not constant
    within a run). ``truth(name) -> combination``: what the estimate should end at for a
    run whose person started as ``name`` (a person who changes during the run, ``[person]``
    changes); default the combination itself."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for agent, runs in estimates.items():
        table = {}
        for combo in sorted({c for _, c in runs}, key=space.combination_index):
            true = truth(combo) if truth is not None else space.combination_index(combo)
            rows = [run_convergence(seq, true, threshold)
                    for (_, c), seq in sorted(runs.items()) if c == combo]
            good = [r["right_for_good"] for r in rows if r["right_for_good"] is not None]
            first = [r["first_right"] for r in rows if r["first_right"] is not None]
            entry: dict[str, Any] = {
                "runs": len(rows),
                "right_at_end": float(np.mean([r["right_at_end"] for r in rows])),
                "median_steps": float(np.median(good)) if good else None,
                "mean_steps": float(np.mean(good)) if good else None,
                "median_first_right": float(np.median(first)) if first else None,
                "fraction_right": float(np.mean([r["fraction_right"] for r in rows])),
                "capability_right_at_end": {
                    name: float(np.mean([r["capability_right_for_good"][j] is not None
                                         for r in rows]))
                    for j, name in enumerate(space.names)},
                "capability_median_steps": {
                    name: _median_or_none([r["capability_right_for_good"][j] for r in rows])
                    for j, name in enumerate(space.names)},
            }
            if episodes:
                eps = [r["right_for_good"] * episodes / r["final_step"] for r in rows
                       if r["right_for_good"] is not None and r["final_step"] > 0]
                entry["median_episodes"] = float(np.median(eps)) if eps else None
            table[combo] = entry
        out[agent] = table
    return out


def _median_or_none(values) -> float | None:
    kept = [v for v in values if v is not None]
    return float(np.median(kept)) if kept else None


def convergence_markdown(table: dict[str, dict[str, Any]], space) -> str:
    """One agent's :func:`convergence` table as markdown (rows: combinations)."""
    head = ("| person | right at end | median pairs (episodes) until right for good | "
            "first right (median pairs) | share of updates right | "
            + " | ".join(f"{n} right" for n in space.names) + " |")
    lines = [head, "|" + "---|" * (5 + space.k)]

    def num(x, fmt="{:.0f}"):
        return "never" if x is None else fmt.format(x)

    for combo, e in table.items():
        steps = num(e["median_steps"])
        if e.get("median_episodes") is not None:
            steps += f" ({e['median_episodes']:.1f})"
        caps = " | ".join(f"{e['capability_right_at_end'][n]:.2f}" for n in space.names)
        lines.append(f"| {combo} | {e['right_at_end']:.2f} | {steps} | "
                     f"{num(e['median_first_right'])} | {e['fraction_right']:.2f} | {caps} |")
    return "\n".join(lines)


def capability_markdown(table: dict[str, dict[str, Any]], space) -> str:
    """One agent's :func:`convergence` table per capability as markdown: for each person
    and capability, the share of runs right at the end and the median evidence pairs until
    that capability is right for good."""
    lines = ["| person | " + " | ".join(space.names) + " |", "|" + "---|" * (1 + space.k)]
    for combo, e in table.items():
        cells = []
        for n in space.names:
            m = e["capability_median_steps"][n]
            cells.append(f"{e['capability_right_at_end'][n]:.2f} in "
                         + ("never" if m is None else f"{m:.0f}"))
        lines.append(f"| {combo} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
