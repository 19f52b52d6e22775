"""Wall time of the errands experiment at k = 12 against k = 4, side by side.

The issue's target: the k = 12 experiment takes at most 3x the wall time of k = 4. Each
repeat runs both, interleaved (k = 4, then k = 12, in the same minute, so load that
changes over minutes hits both alike), as ``experiments/scaling.py`` runs them: a
``capframe run`` process each, the factored model, a designed bank pre-trained in the run,
``--persons`` sampled persons x ``--trials`` trials x 600 episodes, agents rlc and rlc-kexp.
Prints every repeat and the median ratio.

Run: ``python benchmarks/bench_scaling.py`` (about 3 min on 2 cores).
"""

from __future__ import annotations

import argparse
import runpy
import statistics
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ks", type=int, nargs=2, default=[4, 12])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--persons", type=int, default=16)
    ap.add_argument("--trials", type=int, default=4)
    ap.add_argument("--episodes", type=int, default=600)
    args = ap.parse_args(argv)
    run_one = runpy.run_path(str(ROOT / "experiments/scaling.py"))["run_one"]
    walls: dict[int, list[float]] = {k: [] for k in args.ks}
    print("| repeat | " + " | ".join(f"k = {k} wall s" for k in args.ks) + " | ratio |")
    print("|---|---|---|---|")
    for r in range(args.repeats):
        with tempfile.TemporaryDirectory() as tmp:
            run_args = argparse.Namespace(
                agents=["rlc", "rlc-kexp"], seed=0, trials=args.trials,
                episodes=args.episodes, persons=args.persons, workers=0,
                pretrain_episodes=1500, out=tmp, pair_kinds=0, max_block=0)
            got = [run_one(k, "factored", run_args, None)["wall_s"] for k in args.ks]
        for k, w in zip(args.ks, got):
            walls[k].append(w)
        print(f"| {r + 1} | {got[0]} | {got[1]} | {got[1] / got[0]:.2f} |")
    a, b = (statistics.median(walls[k]) for k in args.ks)
    print(f"\nmedian: k = {args.ks[0]} {a:.1f} s, k = {args.ks[1]} {b:.1f} s, "
          f"ratio {b / a:.2f} (target <= 3)")


if __name__ == "__main__":
    main()
