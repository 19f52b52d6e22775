"""Estimates held as arrays (:class:`capframe.trace.Trace`) against the list of ``(step,
marginals tuple)`` pairs the engines handed on before, side by side in one process: the
memory the estimates take, and the time of what reads them after the runs (the convergence
tables behind ``summary.json``, the per-step means behind ``estimates.png``, and the CSV
formatting of parts).

Two shapes, synthetic marginals drawn from a seeded generator (the cost depends on the
sizes, not on the values):

* ``navigation``: ``configs/navigation.toml``'s 240 estimating runs, about 12,000 records
  each, k = 2;
* ``errands-24``: the scaling experiment at k = 24 (``experiments/scaling.py``), 960 runs,
  1,500 records each.

    python benchmarks/bench_outputs.py                 # both
    python benchmarks/bench_outputs.py --only navigation
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from capframe.capabilities import CapabilitySpace  # noqa: E402
from capframe.plotting import _mean_by_step  # noqa: E402
from capframe.results import convergence  # noqa: E402
from capframe.rundir import job_tables  # noqa: E402
from capframe.trace import Trace  # noqa: E402

SHAPES = {"navigation": (240, 12_000, 2), "errands-24": (960, 1_500, 24)}


def _traces(runs: int, records: int, k: int, persons) -> dict:
    """``(trial, person) -> Trace``, the persons in turn."""
    rng = np.random.default_rng(0)
    out = {}
    for r in range(runs):
        steps = np.cumsum(rng.integers(1, 20, records)) - 1
        steps[0] = 0
        out[(r // len(persons), persons[r % len(persons)])] = Trace(
            steps, rng.random((records, k)))
    return out


def _as_pairs(traces: dict) -> dict:
    return {key: list(t) for key, t in traces.items()}


def _held_mb(build) -> tuple[object, float]:
    gc.collect()
    tracemalloc.start()
    obj = build()
    size = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    return obj, size / 2**20


def _readers(runs: dict, space) -> dict[str, float]:
    """Seconds for each reader of the estimates."""
    times = {}
    t0 = time.perf_counter()
    convergence({"rlc": runs}, space, 0.5)
    times["convergence tables"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    seqs = [Trace.of(v, space.k) for v in runs.values()]  # as plot_estimates takes them
    _mean_by_step(seqs[:30], min(int(s.steps[-1]) for s in seqs[:30]), space.k)
    times["per-step means (30 runs)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    for key in list(runs)[:20]:
        job_tables({"rlc": ([0.0] * 10, runs[key])}, 0, key[1], space.names)
    times["20 parts' CSV"] = time.perf_counter() - t0
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=sorted(SHAPES))
    args = ap.parse_args()
    load = os.getloadavg()[0]
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
          f"{platform.python_version()}, load average {load:.1f}")
    for name, (runs, records, k) in SHAPES.items():
        if args.only and name != args.only:
            continue
        space = CapabilitySpace(tuple(f"c{j}" for j in range(min(k, 16))))
        persons = [space.combination_name(c) for c in range(min(16, space.n_combinations))]
        traces, mb_arrays = _held_mb(lambda: _traces(runs, records, k, persons))
        pairs, mb_pairs = _held_mb(lambda: _as_pairs(traces))
        print(f"\n{name}: {runs} runs x {records} records x k = {k}")
        print(f"  held in memory: pairs {mb_pairs:,.0f} MiB, arrays {mb_arrays:,.0f} MiB "
              f"({mb_pairs / mb_arrays:.1f}x)")
        if k > 16:
            print("  (readers timed on navigation: a CapabilitySpace stops at k = 16)")
            continue
        t_pairs, t_arrays = _readers(pairs, space), _readers(traces, space)
        for what in t_pairs:
            print(f"  {what}: pairs {t_pairs[what]:.3f} s, arrays {t_arrays[what]:.3f} s "
                  f"({t_pairs[what] / t_arrays[what]:.1f}x)")


if __name__ == "__main__":
    main()
