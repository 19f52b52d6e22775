"""What one agent-episode of a run costs in memory and on disk: the figures behind the size
check that ``capframe run`` makes before it starts (``MEMORY_BYTES_PER_AGENT_EPISODE`` and
``DISK_BYTES_PER_AGENT_EPISODE`` in capframe/experiment.py, which must stay above them).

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
from capframe.experiment import run_experiment, run_size, combinations, make_task
cfg = load_config(sys.argv[1], overrides={"experiment.trials": int(sys.argv[3]),
                                          "experiment.workers": 1})
run_experiment(cfg, sys.argv[2], plots=False, log=lambda m: None)
size = run_size(cfg, len(combinations(cfg, make_task(cfg).capability_space)))
print(json.dumps({"agent_episodes": size.agent_episodes,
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
    from capframe.experiment import DISK_BYTES_PER_AGENT_EPISODE, MEMORY_BYTES_PER_AGENT_EPISODE

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default=str(ROOT / "configs/navigation-quick.toml"))
    ap.add_argument("--trials", nargs=2, type=int, default=(2, 10))
    args = ap.parse_args()
    small, big = (measure(args.config, t) for t in args.trials)
    n = big["agent_episodes"] - small["agent_episodes"]
    mem = (big["maxrss"] - small["maxrss"]) / n
    disk = (big["disk"] - small["disk"]) / n
    print(f"{args.config}: trials {args.trials[0]} -> {args.trials[1]}, "
          f"{small['agent_episodes']} -> {big['agent_episodes']} agent-episodes")
    print(f"memory per agent-episode: {mem:,.0f} B (estimate used: "
          f"{MEMORY_BYTES_PER_AGENT_EPISODE} B, {MEMORY_BYTES_PER_AGENT_EPISODE / max(mem, 1):.1f}x)")
    print(f"disk per agent-episode:   {disk:,.0f} B (estimate used: "
          f"{DISK_BYTES_PER_AGENT_EPISODE} B, {DISK_BYTES_PER_AGENT_EPISODE / max(disk, 1):.1f}x)")


if __name__ == "__main__":
    main()
