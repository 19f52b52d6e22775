"""The README's timing figures: the first command's ``capframe run`` part, wall time.

Runs ``capframe run configs/navigation-quick.toml --out DIR`` (exactly the run part of the
README's first command, plots included) ``--repeats`` times in fresh output folders and
reports every wall time, the minimum and the median, the CPU seconds of each (the command
and its worker processes, user + system), with the machine it ran on (CPU count, memory,
Python, the load average before and after). The minimum wall time is the figure the README
quotes: on a shared machine every repeat is an upper bound of the quiet time; the CPU
seconds change far less with the load.

With ``--fresh-clone`` it also times the whole first command, verbatim, in a ``git clone``
of this repository (a new virtual environment, ``pip install``, then the run), as a new
user would run it; pip reads whatever index this machine is configured with.

Run: ``python benchmarks/readme_timings.py [--repeats 3] [--fresh-clone] [--json FILE]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIG = "configs/navigation-quick.toml"


def first_command() -> str:
    """The README's first shell command, verbatim (the first line of its first sh block)."""
    text = (ROOT / "README.md").read_text()
    block = text.split("```sh\n", 1)[1].split("```", 1)[0]
    return block.strip().splitlines()[0]


def machine() -> dict:
    mem_kib = 0
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                mem_kib = int(line.split()[1])
    except OSError:
        pass
    return {
        "cpus": os.cpu_count(),
        "memory_gib": round(mem_kib / 2**20, 1),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "load_average": os.getloadavg(),
    }


def timed(cmd, cwd, shell=False) -> tuple[float, float]:
    """Wall seconds and CPU seconds (user + system of the command and its workers)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAPFRAME_")}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    proc = subprocess.run(cmd, cwd=cwd, shell=shell, env=env, capture_output=True, text=True,
                          check=False)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        sys.exit(f"{cmd} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--fresh-clone", action="store_true",
                    help="also time the whole first command in a git clone")
    ap.add_argument("--capframe", default=str(Path(sys.executable).parent / "capframe"),
                    help="the capframe executable (default: beside this Python)")
    ap.add_argument("--json", type=Path, help="write the figures here as well")
    args = ap.parse_args()

    report = {"machine_before": machine(), "config": CONFIG}
    with tempfile.TemporaryDirectory(prefix="readme-timings-") as tmp:
        timings = [timed([args.capframe, "run", CONFIG, "--out", f"{tmp}/run-{i}"], ROOT)
                   for i in range(args.repeats)]
        runs = [w for w, _ in timings]
        report["run_s"] = [round(w, 2) for w in runs]
        report["run_cpu_s"] = [round(c, 2) for _, c in timings]
        report["run_min_s"] = round(min(runs), 2)
        report["run_median_s"] = round(statistics.median(runs), 2)
        if args.fresh_clone:
            clone = Path(tmp) / "clone"
            subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
            cmd = first_command()
            report["first_command"] = cmd
            wall, cpu = timed(cmd, clone, shell=True)
            report["first_command_s"], report["first_command_cpu_s"] = round(wall, 2), round(cpu, 2)
            shutil.rmtree(clone, ignore_errors=True)
    report["machine_after"] = {"load_average": os.getloadavg()}

    m = report["machine_before"]
    print(f"machine: {m['cpus']} CPUs, {m['memory_gib']} GiB, Python {m['python']}, "
          f"{m['platform']}; load average before {m['load_average']}, "
          f"after {report['machine_after']['load_average']}")
    print(f"capframe run {CONFIG}: wall {report['run_s']} s, "
          f"min {report['run_min_s']} s, median {report['run_median_s']} s; "
          f"CPU {report['run_cpu_s']} s")
    if "first_command_s" in report:
        print(f"first README command in a fresh clone: wall {report['first_command_s']} s, "
              f"CPU {report['first_command_cpu_s']} s")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
