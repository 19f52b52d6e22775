"""Whole experiments end to end (``capframe run``, pre-training included), timed side by side.

Runs each config with each source tree (``--tree``; default: this checkout), interleaved
(tree A, tree B, tree A, ... for ``--repeats`` rounds), each in a fresh process with
``--workers`` (default 2), and prints per run the wall time of the whole command, the run's
own phase times (``summary.json``: pre-training, online, plots), its CPU-seconds and the load average
before and after; then the median per tree and its ratio to the first tree's. With two or
more trees it checks that ``returns.csv`` and ``bank.npz`` are byte-identical across them.

A tree is a checkout of capframe (e.g. ``git worktree add /tmp/base <commit>``): it is put
first on ``PYTHONPATH`` (with ``capframe_plugins`` linked to its ``plugins/`` when missing;
this checkout runs as installed),
so that the installed environment runs that tree's code. Numba caches compiled kernels per
tree: run once to warm a new tree's cache before timing it.

Run: ``python benchmarks/bench_experiment.py [CONFIG ...] [--tree PATH ...] [--repeats N]``
(defaults: configs/manipulation.toml and configs/scavenger-hunt.toml, this checkout, 1).
"""

from __future__ import annotations

import argparse
import filecmp
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def _env(tree: Path) -> dict:
    env = dict(os.environ)
    if tree == ROOT:  # the installed checkout: as it is
        return env
    link = tree / "capframe_plugins"
    if not link.exists():
        link.symlink_to(tree / "plugins")
    env["PYTHONPATH"] = os.pathsep.join([str(tree), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def _run(tree: Path, config: str, out: Path, workers: int) -> dict:
    shutil.rmtree(out, ignore_errors=True)  # a fresh run every time
    before = _load()
    used = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "capframe.cli", "run", config, "--out", str(out),
                    "--workers", str(workers), "--quiet"], env=_env(tree),
                   check=True, capture_output=True, cwd=tree)
    wall = time.perf_counter() - t0
    now = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = now.ru_utime + now.ru_stime - used.ru_utime - used.ru_stime
    times = json.loads((out / "summary.json").read_text())["wall_time_s"]
    return {"wall": wall, "cpu": cpu, "pretrain": times["pretrain"], "online": times["online"],
            "plots": times["plots"], "load": f"{before} -> {_load()}"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("configs", nargs="*",
                    default=["configs/manipulation.toml", "configs/scavenger-hunt.toml"])
    ap.add_argument("--tree", action="append", type=Path, help="a capframe checkout")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    trees = [t.resolve() for t in (args.tree or [ROOT])]
    print(f"{os.cpu_count()} CPUs; trees: " + ", ".join(map(str, trees)))
    with tempfile.TemporaryDirectory() as tmp:
        for config in args.configs:
            cfg = str(Path(config).resolve())
            walls: dict = {t: [] for t in trees}
            for rep in range(args.repeats):
                for i, tree in enumerate(trees):
                    out = Path(tmp) / f"{Path(config).stem}-{i}"
                    r = _run(tree, cfg, out, args.workers)
                    walls[tree].append(r["wall"])
                    print(f"{Path(config).name} [{i}] round {rep}: {r['wall']:.1f} s, "
                          f"{r['cpu']:.1f} CPU-s (pre-training {r['pretrain']} s, online {r['online']} s, plots "
                          f"{r['plots']} s; load {r['load']})", flush=True)
            first = statistics.median(walls[trees[0]])
            for i, tree in enumerate(trees):
                med = statistics.median(walls[tree])
                print(f"{Path(config).name} [{i}] median {med:.1f} s, {first / med:.2f}x "
                      f"the first tree's speed")
            for name in ("returns.csv", "bank.npz"):
                same = all(filecmp.cmp(Path(tmp) / f"{Path(config).stem}-0" / name,
                                       Path(tmp) / f"{Path(config).stem}-{i}" / name,
                                       shallow=False) for i in range(1, len(trees)))
                if len(trees) > 1:
                    print(f"{Path(config).name}: {name} {'identical' if same else 'DIFFERS'} "
                          "across the trees")
    return 0


if __name__ == "__main__":
    sys.exit(main())
