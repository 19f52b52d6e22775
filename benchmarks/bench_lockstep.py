"""The lock-step engine against the loop engine on the same online runs, side by side.

Pre-trains one bank for the config (once), then runs the same jobs (``--trials`` trials x
every person x the config's agents, the config's episodes) with each engine in its own
child process, one process each (one core: the ratio is per core; ``capframe run`` spreads
either engine over its workers), one engine after the other, and prints the wall time,
peak memory (the child's max RSS) and the ratio. It also
checks that both engines gave the same returns.

Run: ``python benchmarks/bench_lockstep.py [CONFIG] [--trials N] [--episodes E]``
(defaults: configs/navigation.toml, 10 trials, the config's episodes).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD = r"""
import json, resource, sys, time
from capframe.config import load_config
from capframe import experiment as ex
from capframe.lockstep.engine import run_lockstep
config, bank_file, trials, overrides, engine = sys.argv[1:6]
cfg = load_config(config, overrides=json.loads(overrides))
bank = ex.load_bank(cfg, bank_file)
jobs = [(t, c) for t in range(int(trials)) for c in ex.combinations(cfg, bank.space)]
t0 = time.perf_counter()
if engine == "lockstep":
    out = run_lockstep(cfg, bank, jobs, ex.make_person, ex.make_session)
else:
    out = {j: ex.run_job(cfg, bank, *j) for j in jobs}
wall = time.perf_counter() - t0
returns = {f"{t},{c},{a}": r for (t, c), res in out.items() for a, (r, _) in res.items()}
print(json.dumps({"wall": wall, "episodes": sum(len(r) for r in returns.values()),
                  "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "returns": returns}))
"""


def _child(args, bank_file, engine, overrides):
    res = subprocess.run([sys.executable, "-c", CHILD, args.config, str(bank_file),
                          str(args.trials), json.dumps(overrides), engine],
                         capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default="configs/navigation.toml")
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--episodes", type=int, default=0, help="0: the config's")
    args = ap.parse_args(argv)
    from capframe.config import load_config
    from capframe.experiment import pretrain

    overrides = {"experiment.episodes": args.episodes} if args.episodes else {}
    cfg = load_config(args.config, overrides=overrides)
    with tempfile.TemporaryDirectory() as tmp:
        bank_file = Path(tmp) / "bank.npz"
        pretrain(cfg).save(bank_file)
        lock = _child(args, bank_file, "lockstep", overrides)
        loop = _child(args, bank_file, "loop", overrides)
    same = lock["returns"] == loop["returns"]
    runs = len(lock["returns"])
    print(f"{args.config}: {args.trials} trials, {runs} runs, {lock['episodes']} episodes")
    for name, r in (("loop", loop), ("lock-step", lock)):
        print(f"  {name:9s} {r['wall']:8.1f} s   peak {r['peak_mb']:7.0f} MB")
    print(f"  ratio loop / lock-step: {loop['wall'] / lock['wall']:.1f}x (one core each); "
          f"same returns in every run: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
