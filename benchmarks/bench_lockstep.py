"""The lock-step engines against the loop engine on the same online runs, side by side.

Pre-trains one bank for the config (once), then runs the same jobs (``--trials`` trials x
every person x the config's agents, the config's episodes) with each engine (loop, numpy
lock-step, and with numba the compiled lock-step on one thread) in its own child process,
one after the other, one core each (the ratio is per core; ``capframe run`` spreads every
engine over its workers), and prints the wall time, peak memory (the child's max RSS) and
the ratio. The compiled engine first runs one job to load (or compile) its kernel; that
time is printed apart. It also checks that every engine gave the same returns, and times
pre-training both ways (loop and compiled) on the same config.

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
load = 0.0
if engine == "compiled":
    from capframe.lockstep.compiled import run_compiled
    t0 = time.perf_counter()
    run_compiled(cfg, bank, jobs[:1], ex.make_person, ex.make_session)
    load = time.perf_counter() - t0
t0 = time.perf_counter()
if engine == "lockstep":
    out = run_lockstep(cfg, bank, jobs, ex.make_person, ex.make_session)
elif engine == "compiled":
    out = run_compiled(cfg, bank, jobs, ex.make_person, ex.make_session)
else:
    out = {j: ex.run_job(cfg, bank, *j) for j in jobs}
wall = time.perf_counter() - t0
returns = {f"{t},{c},{a}": r for (t, c), res in out.items() for a, (r, _) in res.items()}
print(json.dumps({"wall": wall, "load": load, "episodes": sum(len(r) for r in returns.values()),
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
        pre = _pretrain_times(cfg)
        pretrain(cfg).save(bank_file)
        engines = ["loop", "lockstep"] + (["compiled"] if _has_numba() else [])
        res = {e: _child(args, bank_file, e, overrides) for e in engines}
    loop = res["loop"]
    same = all(r["returns"] == loop["returns"] for r in res.values())
    print(f"{args.config}: {args.trials} trials, {len(loop['returns'])} runs, "
          f"{loop['episodes']} episodes")
    for name, r in res.items():
        extra = f"   (+{r['load']:.1f} s to load the kernel)" if r["load"] else ""
        print(f"  {name:9s} {r['wall']:8.1f} s   peak {r['peak_mb']:7.0f} MB   "
              f"{loop['wall'] / r['wall']:6.1f}x{extra}")
    print(f"  same returns in every run, every engine: {same}")
    if pre:
        print(f"  pre-training: loop {pre[0]:.1f} s, compiled {pre[1]:.1f} s "
              f"({pre[0] / pre[1]:.1f}x; the same bank: {pre[2]})")
    return 0 if same else 1


def _has_numba() -> bool:
    import importlib.util

    return importlib.util.find_spec("numba") is not None


def _pretrain_times(cfg):
    """Pre-training with the loop and compiled (after loading the compiled kernel), and
    whether the banks' arrays are equal; None without numba. Both include the banks'
    greedy evaluation (100 episodes per policy and person, Python)."""
    import time

    import attrs
    import numpy as np

    from capframe.experiment import pretrain

    if not _has_numba():
        return None
    loop_cfg = attrs.evolve(cfg, experiment=attrs.evolve(cfg.experiment, engine="loop"))
    t0 = time.perf_counter()
    a = pretrain(loop_cfg, workers=1)
    t_loop = time.perf_counter() - t0
    from capframe.experiment import make_learner, make_task
    from capframe.lockstep.compiled import pretrain_compiled

    pretrain_compiled(cfg, [(cfg, 0, 2)], make_task, make_learner)  # load (or compile) it
    t0 = time.perf_counter()
    b = pretrain(cfg, workers=1)
    t_comp = time.perf_counter() - t0
    same = all(np.array_equal(x.table, y.table) for x, y in zip(a.policies, b.policies))
    return t_loop, t_comp, same and a.outcomes.counts == b.outcomes.counts


if __name__ == "__main__":
    sys.exit(main())
