"""What a run's results cost in memory and on disk, against the upper estimates of the size
check that ``capframe run`` makes before it starts (capframe/sizing.py): the estimate must
stay above the measurement (ratio >= 1).

Two runs of the same config at two sizes, each in a fresh process with one worker; the
peak resident memory (``ru_maxrss``) and the bytes written are differenced, so the
interpreter, the libraries and the bank cancel out::

    python benchmarks/bench_run_size.py [CONFIG] [--trials 2 8]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CHILD = """
import resource, sys, json
from capframe.config import load_config
from capframe.experiment import run_experiment, combinations, make_task
from capframe.sizing import run_size
cfg = load_config(sys.argv[1], overrides={"experiment.trials": int(sys.argv[3]),
                                          "experiment.workers": 1})
run_experiment(cfg, sys.argv[2], plots=False, log=lambda m: None)
space = make_task(cfg).capability_space
size = run_size(cfg, len(combinations(cfg, space)), space.k)
print(json.dumps({"agent_episodes": size.agent_episodes, "cells": size.estimate_cells,
                  "estimated_memory": size.memory_bytes, "estimated_disk": size.disk_bytes,
                  "maxrss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}))
"""


def measure(config: str, trials: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        res = subprocess.run([sys.executable, "-c", CHILD, config, str(out), str(trials)],
                             cwd=ROOT, capture_output=True, text=True, check=True)
        row = json.loads(res.stdout.strip().splitlines()[-1])
        row["disk"] = sum(p.stat().st_size for p in out.rglob("*.csv"))
        return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default=str(ROOT / "configs/navigation-quick.toml"))
    ap.add_argument("--trials", nargs=2, type=int, default=(2, 10))
    args = ap.parse_args()
    small, big = (measure(args.config, t) for t in args.trials)
    measured_mem = big["maxrss"] - small["maxrss"]
    measured_disk = big["disk"] - small["disk"]
    est_mem = big["estimated_memory"] - small["estimated_memory"]
    est_disk = big["estimated_disk"] - small["estimated_disk"]
    print(f"{args.config}: trials {args.trials[0]} -> {args.trials[1]}, "
          f"{small['agent_episodes']} -> {big['agent_episodes']} agent-episodes")
    print(f"memory of the difference: measured {measured_mem / 2**20:,.1f} MiB, estimated "
          f"{est_mem / 2**20:,.1f} MiB ({est_mem / max(measured_mem, 1):.1f}x)")
    print(f"disk of the difference:   measured {measured_disk / 2**20:,.1f} MiB, estimated "
          f"{est_disk / 2**20:,.1f} MiB ({est_disk / max(measured_disk, 1):.1f}x)")

if __name__ == "__main__":
    main()
