"""What recording the outcome counts costs pre-training (docs/estimator.md, "Cost").

Pre-training with a random person each episode, the same episodes with and without the
:class:`capframe.outcomes.RecordingTask` wrapper, interleaved in this one process; the
ratio of the median times is reported (never an absolute time), and how many distinct
``(combination, s, a, s', r, terminated)`` entries the counts hold.

Run: ``python benchmarks/bench_recording.py [--episodes N] [--repeats R]``
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import time
from pathlib import Path

from capframe import experiment as ex
from capframe.agent import pretrain_policy
from capframe.config import load_config
from capframe.outcomes import OutcomeCounts, RecordingTask

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    out = {}
    for name in ("navigation-quick", "manipulation-quick", "scavenger-hunt-quick"):
        cfg = load_config(CONFIGS / f"{name}.toml")
        times: dict[bool, list[float]] = {False: [], True: []}
        entries = 0
        for rep in range(args.repeats):
            for record in (False, True):
                task = ex.make_task(cfg, capabilities=None)
                task.reset_index(seed=rep)
                learner = ex.make_learner(cfg, task)
                counts = OutcomeCounts(task.capability_space.n_combinations)
                run_on = RecordingTask(task, counts) if record else task
                t0 = time.perf_counter()
                pretrain_policy(run_on, learner, cfg.pretrain, args.episodes, random.Random(rep))
                times[record].append(time.perf_counter() - t0)
                entries = max(entries, len(counts))
        ratio = statistics.median(times[True]) / statistics.median(times[False])
        out[name] = {"time_ratio": round(ratio, 2), "count_entries": entries}
        print(f"{name:<22} recording / plain: x{ratio:4.2f}   {entries:>8,} count entries")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
