"""Replicate an experiment over seeds and pool its estimates (docs/results/dqn.md,
"Replicates").

One run of a config is one seed: one pre-trained bank and one set of online trials. How
often an estimate ends right can depend on the bank as much as on the learner (measured
for navigation: the share of runs that keep a present capability moves by 0.4 between
banks of one learner), so a comparison between learners needs several seeds.

* ``run CONFIG --seeds 0 1 2 --trials 10 --out DIR``: ``capframe run`` of CONFIG once per
  seed (top-level ``seed`` set, ``experiment.trials`` set if given) into
  ``DIR/<config stem>-s<seed>``; a seed whose ``summary.json`` is there is skipped, so an
  interrupted replication resumes. ``--set key=value`` overrides as in ``capframe run``.
* ``table RUN_DIR [RUN_DIR ...]``: a Markdown table pooling the runs' ``summary.json``,
  grouped by the name before ``-s<seed>``: per agent, the mean early return (mean over
  seeds and its range) and, for each capability, the pooled share of runs whose marginal
  ends on the right side of d when the person lacks it and when they have it, with the
  lowest and highest share of one seed.

Run: ``python experiments/replicates.py run configs/navigation-dqn-paper.toml --seeds 0 1 2 3 4
--trials 10 --out runs/rep && python experiments/replicates.py table runs/rep/*-s*``.
"""

from __future__ import annotations

import argparse
import json
import re
import time
from collections import defaultdict
from pathlib import Path


def run(config: str, seeds, trials: int, out: Path, workers: int, overrides) -> None:
    from capframe.config import load_config
    from capframe.experiment import run_experiment

    stem = Path(config).stem
    for seed in seeds:
        target = out / f"{stem}-s{seed}"
        if (target / "summary.json").is_file():
            print(f"{target}: done before, skipped")
            continue
        sets = dict(overrides)
        sets["seed"] = seed
        if trials:
            sets["experiment.trials"] = trials
        cfg = load_config(config, overrides=sets)
        t0 = time.perf_counter()
        run_experiment(cfg, target, workers=workers, resume=(target / "parts" / "config.sha256").is_file(),
                       plots=False, log=lambda m: None)
        print(f"{target}: {time.perf_counter() - t0:.1f} s")


def _cells(summary: dict) -> dict[str, dict[str, tuple[float, int]]]:
    """agent -> 'cap=v' -> (share right at the end, runs)."""
    out = {}
    for agent, s in summary["agents"].items():
        est = s.get("estimates")
        if not est:
            continue
        runs = defaultdict(int)
        for combo, row in est["by_combination"].items():
            present = set() if combo == "none" else set(combo.split("+"))
            for cap in row["capability_right_at_end"]:
                runs[f"{cap}={int(cap in present)}"] += row["runs"]
        out[agent] = {k: (v, runs[k]) for k, v in est["final_correct_by_capability"].items()}
    return out


def table(dirs) -> str:
    groups: dict[str, list[dict]] = defaultdict(list)
    for d in dirs:
        d = Path(d)
        m = re.fullmatch(r"(.*)-s(\d+)", d.name)
        if not m or not (d / "summary.json").is_file():
            raise SystemExit(f"{d}: not a finished replicate (want NAME-s<seed> holding "
                             "summary.json)")
        groups[m.group(1)].append(json.loads((d / "summary.json").read_text()))
    caps: list[str] = []
    rows = []
    for name, summaries in sorted(groups.items()):
        for agent in summaries[0]["agents"]:
            early = [s["agents"][agent]["early_mean"][0] for s in summaries]
            cells = [_cells(s).get(agent, {}) for s in summaries]
            pooled = {}
            for key in sorted({k for c in cells for k in c}):
                got = [c[key] for c in cells if key in c]
                right = sum(share * n for share, n in got)
                total = sum(n for _share, n in got)
                shares = [share for share, _n in got]
                pooled[key] = (right, total, min(shares), max(shares))
                cap = key.split("=")[0]
                if cap not in caps:
                    caps.append(cap)
            rows.append((name, agent, len(summaries), early, pooled))
    head = ["replicates", "agent", "seeds", "early return, mean of seeds (range)"]
    for cap in caps:
        head += [f"absent `{cap}` below d", f"present `{cap}` above d"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, agent, n, early, pooled in rows:
        line = [f"`{name}`", f"`{agent}`", str(n),
                f"{sum(early) / n:.1f} ({min(early):.1f} to {max(early):.1f})"]
        for cap in caps:
            for v in (0, 1):
                cell = pooled.get(f"{cap}={v}")
                if cell is None:
                    line.append("")
                    continue
                right, total, lo, hi = cell
                line.append(f"{right / total:.2f} ({round(right)}/{total}; {lo:.2f} to "
                            f"{hi:.2f})")
        lines.append("| " + " | ".join(line) + " |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="capframe run once per seed")
    r.add_argument("config")
    r.add_argument("--seeds", type=int, nargs="+", required=True)
    r.add_argument("--trials", type=int, default=0, help="default: the config's")
    r.add_argument("--out", required=True)
    r.add_argument("--workers", type=int, default=0, help="default: one per CPU")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    t = sub.add_parser("table", help="pool finished replicates into a Markdown table")
    t.add_argument("dirs", nargs="+")
    a = ap.parse_args(argv)
    if a.cmd == "run":
        from capframe.cli import parse_overrides

        overrides = parse_overrides(a.set)
        run(a.config, a.seeds, a.trials, Path(a.out), a.workers or None, overrides)
    else:
        print(table(a.dirs))


if __name__ == "__main__":
    main()
