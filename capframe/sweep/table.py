"""One table and one figure across a sweep: ``sweep.csv`` (a row per point and seed, the
metrics of each run's ``summary.json``), ``sweep-aggregate.csv`` (a row per point: the mean
over seeds with a 95 % bootstrap interval) and ``sweep.png`` (each metric against each swept
key, with intervals)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from capframe.rundir import csv_bytes
from capframe.sweep.plan import PointPlan

BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0
"""The bootstrap's own seed: the same sweep gives the same intervals."""
CONFIDENCE = 0.95
FIXED_COLUMNS = ("point", "seed", "status", "error")


def metrics(summary: dict) -> dict[str, float | None]:
    """A run's ``summary.json`` -> ``{metric: value}``: per agent the early and overall mean
    return; per estimating agent the share of runs right at the end for each capability
    present and absent, all capabilities at once, and the median pairs until right for
    good (None where the run has no such person)."""
    out: dict[str, float | None] = {}
    for agent, s in summary["agents"].items():
        out[f"{agent}.early_return"] = s["early_mean"][0]
        out[f"{agent}.return"] = s["all_mean"][0]
        est = s.get("estimates")
        if not est:
            continue
        for cell, share in est["final_correct_by_capability"].items():
            cap, value = cell.rsplit("=", 1)
            out[f"{agent}.right.{cap}.{'present' if value == '1' else 'absent'}"] = share
        out[f"{agent}.right.all"] = est["runs_all_right_at_end"]
        out[f"{agent}.pairs_until_right"] = est["median_steps_until_right_for_good"]
    return out


def _cell(value) -> object:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if isinstance(value, (dict, list, bool)):
        return json.dumps(value)
    return value


def rows(plans: list[PointPlan], results: dict, keys) -> tuple[tuple, list[tuple]]:
    """sweep.csv's header and rows, in the sweep's order (point, then seed)."""
    per = {}
    for p in plans:
        status, payload = results.get(p.point.name, ("failed", "not run"))
        per[p.point.name] = metrics(payload) if status == "ok" else {}
    names = list(dict.fromkeys(m for values in per.values() for m in values))
    header = FIXED_COLUMNS[:2] + tuple(keys) + FIXED_COLUMNS[2:] + tuple(names)
    out = []
    for p in plans:
        status, payload = results.get(p.point.name, ("failed", "not run"))
        error = "" if status == "ok" else " ".join(str(payload).split())
        swept = [_cell(p.point.swept.get(k)) for k in keys]
        seed = "" if p.point.seed is None else p.point.seed
        values = [_cell(per[p.point.name].get(m)) for m in names]
        out.append((p.point.name, seed, *swept, status, error, *values))
    return header, out


def bootstrap(strata: list[np.ndarray], resamples: int = BOOTSTRAP_RESAMPLES,
              seed: int = BOOTSTRAP_SEED) -> tuple[float, float, float]:
    """Mean of every value and its percentile interval by a stratified bootstrap (rliable's
    recommendation for RL results: runs are resampled within each stratum, here the
    other swept keys' values, so every stratum keeps its weight): ``(mean, low, high)``;
    the interval is NaN with fewer than two values in every stratum."""
    strata = [np.asarray(s, float) for s in strata if len(s)]
    if not strata:
        return math.nan, math.nan, math.nan
    mean = float(np.mean(np.concatenate(strata)))
    if all(len(s) < 2 for s in strata):
        return mean, math.nan, math.nan
    rng = np.random.default_rng(seed)
    total = sum(len(s) for s in strata)
    sums = np.zeros(resamples)
    for s in strata:
        picks = rng.integers(0, len(s), size=(resamples, len(s)))
        sums += s[picks].sum(axis=1)
    low, high = np.quantile(sums / total, [(1 - CONFIDENCE) / 2, (1 + CONFIDENCE) / 2])
    return mean, float(low), float(high)


def _metric_names(header) -> list[str]:
    return list(header[header.index("error") + 1:])


def aggregate(header, rows_, keys) -> tuple[tuple, list[tuple]]:
    """A row per point (over its seeds): runs that finished, then per metric its mean and
    the bootstrap interval's bounds."""
    status_col = header.index("status")
    names = _metric_names(header)
    groups: dict[tuple, list[tuple]] = {}
    for r in rows_:
        groups.setdefault((r[0].split("-s")[0], *r[2:2 + len(keys)]), []).append(r)
    head = ("point", *keys, "runs") + tuple(f"{m}.{s}" for m in names
                                            for s in ("mean", "low", "high"))
    out = []
    for (point, *swept), members in groups.items():
        ok = [r for r in members if r[status_col] == "ok"]
        cells = []
        for m in names:
            col = header.index(m)
            values = np.array([float(r[col]) for r in ok if r[col] != ""])
            cells.extend(_cell(v) for v in bootstrap([values]))
        out.append((point, *swept, len(ok), *cells))
    return head, out


def write_tables(out: Path, plans, results, keys) -> tuple[tuple, list[tuple]]:
    from capframe.checkpoint import atomic_write_bytes

    header, body = rows(plans, results, keys)
    atomic_write_bytes(out / "sweep.csv", csv_bytes(header, body))
    agg_header, agg = aggregate(header, body, keys)
    atomic_write_bytes(out / "sweep-aggregate.csv", csv_bytes(agg_header, agg))
    return header, body
