"""Reliability of a run under abuse, measured: the figures of docs/reliability.md.

* ``kill``: ``kill -9`` of a running ``capframe run`` at N random moments (pre-training,
  online, merging), each followed by ``--resume``; the CSVs must equal an uninterrupted
  run's byte for byte.
* ``concurrent``: two runs started into one folder at once, N times; the second must be
  refused (exit 2) every time and the first must finish with the right bytes.
* ``sigterm``: SIGTERM to the parent alone while its workers run, N times; counts the
  workers still alive 10 s later and the parts that do not verify.

    python experiments/reliability.py [--kills 20] [--pairs 10] [--sigterms 10] [--out DIR]

The integration tests (tests/integration/test_run_integrity.py) run one of each.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIG = """\
seed = 5
[experiment]
trials = 6
episodes = 40
workers = 2
early_episodes = 10
[task]
name = "navigation"
[pretrain]
episodes = 200
"""
FILES = ("returns.csv", "estimates.csv")


def _cmd(config: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "capframe.cli", "run", str(config), "--out", str(out),
            "--no-plots", *extra]


def _run(config: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(_cmd(config, out, *extra), cwd=ROOT, capture_output=True, text=True,
                          timeout=900)


def _same(a: Path, b: Path) -> bool:
    return all((a / f).read_bytes() == (b / f).read_bytes() for f in FILES)


def _children(pid: int) -> list[int]:
    res = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True)
    return [int(p) for p in res.stdout.split()]


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def kills(config: Path, whole: Path, tmp: Path, n: int, wall: float, rng) -> dict:
    identical = 0
    moments = []
    for i in range(n):
        out = tmp / f"kill{i}"
        at = rng.uniform(0.3, wall)
        proc = subprocess.Popen(_cmd(config, out), cwd=ROOT, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        time.sleep(at)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        kept = len(list((out / "parts").glob("*.part.json"))) if (out / "parts").is_dir() else 0
        time.sleep(PARENT_GONE_S)  # the orphaned workers notice and exit
        res = _run(config, out, "--resume") if (out / "parts" / "config.sha256").is_file() \
            else _run(config, out, "--force")
        ok = res.returncode == 0 and _same(whole, out)
        identical += ok
        moments.append({"at_s": round(at, 2), "parts_kept": kept, "identical": ok})
    return {"kills": n, "identical_after_resume": identical, "moments": moments}


PARENT_GONE_S = 1.0


def concurrent(config: Path, whole: Path, tmp: Path, n: int) -> dict:
    refused = right = 0
    for i in range(n):
        out = tmp / f"pair{i}"
        first = subprocess.Popen(_cmd(config, out), cwd=ROOT, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL)
        lock = out / ".capframe.lock"
        while not (lock.exists() and lock.read_text().strip() == str(first.pid)):
            time.sleep(0.02)
        second = _run(config, out, "--set", "seed=6")
        refused += second.returncode == 2 and f"pid {first.pid}" in second.stderr
        right += first.wait() == 0 and _same(whole, out)
    return {"pairs": n, "second_refused": refused, "first_right": right}


def sigterms(config: Path, tmp: Path, n: int) -> dict:
    survivors = bad_parts = clean_exits = 0
    for i in range(n):
        out = tmp / f"term{i}"
        proc = subprocess.Popen(_cmd(config, out), cwd=ROOT, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True)
        workers: list[int] = []
        while proc.poll() is None and len(workers) < 2:
            if (out / "parts").is_dir() and list((out / "parts").glob("*.part.json")):
                workers = _children(proc.pid)
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGTERM)
        _, err = proc.communicate()
        clean_exits += proc.returncode == 128 + signal.SIGTERM and "Traceback" not in err
        time.sleep(10)
        survivors += sum(_alive(w) for w in workers)
        res = _run(config, out, "--resume")
        bad_parts += res.stderr.count("re-running trial")
    return {"sigterms": n, "clean_exits": clean_exits, "surviving_workers": survivors,
            "parts_not_verified": bad_parts}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--pairs", type=int, default=10)
    ap.add_argument("--sigterms", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="JSON file for the figures")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        config = tmp / "c.toml"
        config.write_text(CONFIG)
        whole = tmp / "whole"
        t0 = time.perf_counter()
        assert _run(config, whole).returncode == 0
        wall = time.perf_counter() - t0
        report = {"uninterrupted_wall_s": round(wall, 1),
                  "kill": kills(config, whole, tmp, args.kills, wall, rng),
                  "concurrent": concurrent(config, whole, tmp, args.pairs),
                  "sigterm": sigterms(config, tmp, args.sigterms)}
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
