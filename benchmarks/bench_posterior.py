"""Posterior update plus marginals of the joint model: the implementation before the fast
path (commit 3bc4cc7, or ``--baseline REV``, loaded from git into a temporary module) against
the current one, side by side in one process, and the targets of issue 14 (k = 8 within
10 µs, k = 16 within 1 ms).

How it is measured: one ``update(ll)`` followed by reading ``marginals``, timed with
``time.perf_counter``; the reported number is the minimum over many repeats (the machine is
shared and noisy; more repeats at small k). The evidence alternates ``+v, -v`` over eight
random vectors (normal, sd 2), so the posterior stays away from degenerate concentration
(whose underflowing ``exp`` is slow for both implementations) and every repeat does the
same work. Rows for ``change_rate = 0`` (exact Bayes, the paper configs) and ``1e-4`` (the
plugin's default); the exact joint stops at k = 16 (beyond it: the factored model,
``benchmarks/bench_factored.py``). Peak memory: ``tracemalloc`` over construction and one
update.

Where numba is installed, the ``numpy`` column is the current code with its compiled kernels
switched off (``COMPILED_K = 0``), so the kernels' gain is read off one run.

    python benchmarks/bench_posterior.py            # k = 2 .. 16, peak memory at k = 16
    python benchmarks/bench_posterior.py --baseline 0ad2ec4 --ks 8,16   # against another commit
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BASELINE = "3bc4cc7"
TARGETS_US = {8: 10.0, 16: 1000.0}
"""Issue 14's targets for update + marginals, microseconds."""
sys.path.insert(0, str(ROOT))

from capframe.capabilities import CapabilitySpace  # noqa: E402
from capframe_plugins.models import joint_dense  # noqa: E402
from capframe_plugins.models.joint import JointCapabilityModel as New  # noqa: E402


class NumpyOnly(New):
    """The current model with the compiled kernels switched off."""

    def __init__(self, *args, **kwargs):
        kept, joint_dense.COMPILED_K = joint_dense.COMPILED_K, 0
        try:
            super().__init__(*args, **kwargs)
        finally:
            joint_dense.COMPILED_K = kept


def _old_class(rev: str = BASELINE):
    src = subprocess.run(["git", "show", f"{rev}:plugins/models/joint.py"], cwd=ROOT,
                         check=True, capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / "joint_before_fast_path.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("joint_before_fast_path", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.JointCapabilityModel


def _space(k: int):
    return CapabilitySpace(tuple(f"c{j}" for j in range(k)))


def _repeats(k: int) -> int:
    return {2: 20000, 4: 20000, 8: 10000, 12: 1000, 16: 60}.get(k, 100)


def _time(cls, k: int, change_rate: float, repeats: int) -> float:
    space = _space(k)
    model = cls(space, space.independent_log_prior(0.7), change_rate=change_rate)
    rng = np.random.default_rng(k)
    half = [rng.normal(size=space.n_combinations) * 2.0 for _ in range(4)]
    lls = [s * v for v in half for s in (1.0, -1.0)]
    best = float("inf")
    for r in range(repeats):
        ll = lls[r % 8]
        t0 = time.perf_counter()
        model.update(ll)
        model.marginals
        best = min(best, time.perf_counter() - t0)
    return best * 1e6


def _peak_mb(cls, k: int) -> float:
    space = _space(k)
    prior = space.independent_log_prior(0.7)
    ll = np.zeros(space.n_combinations)
    tracemalloc.start()
    model = cls(space, prior, change_rate=1e-4)
    model.update(ll)
    model.marginals
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    del model
    return peak / 2**20


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ks", default="2,4,8,12,16")
    ap.add_argument("--baseline", default=BASELINE, help="the commit to compare against")
    args = ap.parse_args()
    old = _old_class(args.baseline)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"numpy {np.__version__}, python {platform.python_version()}")
    print(f"update + marginals, min over repeats, microseconds (before: {args.baseline})")
    compiled = joint_dense._kernels() is not None
    print(f"numba kernels: {'up to k = %d' % joint_dense.COMPILED_K if compiled else 'absent'}")
    print(f"{'k':>3} {'change_rate':>11} {'repeats':>8} {'before':>11} {'numpy':>10} "
          f"{'now':>10} {'ratio':>7}")
    now = {}
    for k in (int(x) for x in args.ks.split(",")):
        for h in (0.0, 1e-4):
            reps = _repeats(k)
            t_old = _time(old, k, h, max(2, reps // 3) if k >= 16 else reps)
            t_np = _time(NumpyOnly, k, h, reps)
            t_new = now[k, h] = _time(New, k, h, reps)
            print(f"{k:>3} {h:>11g} {reps:>8} {t_old:>11.1f} {t_np:>10.1f} {t_new:>10.1f} "
                  f"{t_old / t_new:>6.1f}x")
    for (k, h), t in now.items():
        if k in TARGETS_US:
            goal = TARGETS_US[k]
            print(f"target k = {k}, change_rate {h:g}: <= {goal:g} µs, now {t:.1f} µs: "
                  f"{'met' if t <= goal else 'NOT met'}")
    print("peak memory (tracemalloc, construction + one update, change_rate 1e-4)")
    print(f"  k = 16: before {_peak_mb(old, 16):.0f} MB, now {_peak_mb(New, 16):.0f} MB")


if __name__ == "__main__":
    main()
