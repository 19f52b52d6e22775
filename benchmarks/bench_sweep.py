"""``capframe sweep``: scaling of the local executor, Ray against it, the per-job overhead of
Ray, and how soon a sweep shows its progress. Everything side by side in one command, each
executor on the same sweep, so the ratios carry the machine's noise alike.

* **scaling**: a sweep of 3 thresholds x 3 seeds on a small navigation config (the issue's
  case) with the local executor at 1 and at 2 workers.
* **Ray against local** at the same number of CPUs (2): the same sweep with
  ``--executor ray`` started by the sweep itself (``ray.init`` included), and through
  ``--address`` on a head started before (``ray start --head``, as on a cluster, where the
  cluster is up before the sweep). ``sweep.csv`` must be byte-identical in all four.
* **per-job overhead**: 30 points of almost no work (1 trial, 1 episode, the ``rl`` agent),
  local and Ray through ``--address``, 2 CPUs: (Ray - local) / 30.
* **first progress**: from launching ``capframe sweep`` on 30 points to its first progress
  line and to the line of the first finished point.

Run: ``python benchmarks/bench_sweep.py`` (needs the ``ray`` or ``test`` extra; ~3 minutes
on 2 cores). Times are wall-clock, this machine, whatever else it runs: say so with the
figures.
"""

from __future__ import annotations

import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RAY = str(Path(sys.executable).parent / "ray")
BASE = """
seed = 3
[experiment]
trials = 2
episodes = 150
agents = ["rl", "rlc", "rlc-kexp"]
early_episodes = 50
workers = 1
[task]
name = "navigation"
[pretrain]
episodes = 1000
"""
SWEEP = 'base = "base.toml"\nseeds = [0, 1, 2]\n[grid]\n"agent.threshold" = [0.3, 0.5, 0.7]\n'
TINY = ('base = "base.toml"\n[set]\n"experiment.trials" = 1\n"experiment.episodes" = 1\n'
        '"experiment.early_episodes" = 1\n"experiment.agents" = ["rl"]\n'
        '"pretrain.episodes" = 50\n[grid]\n"agent.prior" = [' +
        ", ".join(f"{0.5 + i / 100:.2f}" for i in range(30)) + "]\n")


def sweep(tmp: Path, name: str, sweep_file: Path, *args) -> tuple[float, bytes]:
    out = tmp / name
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "capframe.cli", "sweep", str(sweep_file),
                          "--out", str(out), "--no-plots", *args], cwd=ROOT,
                         capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"{name}: exit {res.returncode}\n{res.stderr}")
    return wall, (out / "sweep.csv").read_bytes()


def first_progress(tmp: Path, sweep_file: Path) -> tuple[float, float]:
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "capframe.cli", "sweep", str(sweep_file),
                             "--out", str(tmp / "first"), "--no-plots", "--workers", "2"],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    first = point = None
    for line in proc.stderr:
        now = time.perf_counter() - t0
        first = first if first is not None else now
        if "trials: " in line and "last: " in line:
            point = now
            break
    proc.kill()
    proc.wait()
    return first, point


def start_head(tmp: Path) -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    subprocess.run([RAY, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}",
                    "--num-cpus=2", "--include-dashboard=false", f"--temp-dir={tmp / 'ray'}",
                    "--disable-usage-stats"], check=True, capture_output=True)
    return f"127.0.0.1:{port}"


def main() -> None:
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
          f"{platform.python_version()}; load average before: {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as d:
        tmp = Path(d)
        (tmp / "base.toml").write_text(BASE)
        (tmp / "s.toml").write_text(SWEEP)
        (tmp / "tiny.toml").write_text(TINY)
        first, point = first_progress(tmp, tmp / "tiny.toml")
        w1, csv1 = sweep(tmp, "local1", tmp / "s.toml", "--workers", "1")
        w2, csv2 = sweep(tmp, "local2", tmp / "s.toml", "--workers", "2")
        wr, csvr = sweep(tmp, "ray", tmp / "s.toml", "--executor", "ray", "--workers", "2")
        address = start_head(tmp)
        try:
            wa, csva = sweep(tmp, "ray-address", tmp / "s.toml", "--executor", "ray",
                             "--address", address)
            tl, _ = sweep(tmp, "tiny-local", tmp / "tiny.toml", "--workers", "2")
            ta, _ = sweep(tmp, "tiny-ray", tmp / "tiny.toml", "--executor", "ray",
                          "--address", address)
        finally:
            subprocess.run([RAY, "stop", "--force"], capture_output=True)
    same = csv1 == csv2 == csvr == csva
    print("sweep of 3 thresholds x 3 seeds (9 runs of 2 trials x 4 persons x 3 agents x 150 "
          "episodes), wall time of `capframe sweep`:")
    print(f"  local, 1 worker            {w1:7.1f} s")
    print(f"  local, 2 workers           {w2:7.1f} s   speed-up {w1 / w2:.2f}x")
    print(f"  ray (started by the sweep) {wr:7.1f} s   {wr / w2:.2f}x local at 2 CPUs")
    print(f"  ray --address (head up)    {wa:7.1f} s   {wa / w2:.2f}x local at 2 CPUs "
          "(target <= 1.3x)")
    print(f"  sweep.csv byte-identical in all four: {same}")
    print(f"30 points of almost no work at 2 CPUs: local {tl:.1f} s, ray --address {ta:.1f} s;"
          f" Ray's overhead per job {(ta - tl) / 30 * 1000:.0f} ms")
    print(f"30 points: first progress line {first:.2f} s after launch, first point done "
          f"{point:.2f} s (target <= 2 s)")
    if not same:
        raise SystemExit("sweep.csv differs between executors")


if __name__ == "__main__":
    main()
