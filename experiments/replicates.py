"""Replicate an experiment over seeds and pool its estimates (docs/results/dqn.md,
"Replicates"): a ``capframe sweep`` over seeds, and a table pooling the seeds' runs.

One run of a config is one seed: one pre-trained bank and one set of online trials. How
often an estimate ends right can depend on the bank as much as on the learner (measured
for navigation: the share of runs that keep a present capability moves by 0.4 between
banks of one learner), so a comparison between learners needs several seeds.

* ``run CONFIG --seeds 0 1 2 --trials 10 --out DIR``: writes the sweep file
  ``DIR/<config stem>.sweep.toml`` (the config as its base, the seeds, ``experiment.trials``
  and ``--set key=value`` in its ``[set]``) and runs it with ``capframe sweep`` into
  ``DIR/<config stem>`` (``--resume`` when that folder holds it already, so an interrupted
  replication finishes). The same as ``capframe sweep DIR/<stem>.sweep.toml --out
  DIR/<stem>``.
* ``table SWEEP_DIR [SWEEP_DIR ...]``: a Markdown table pooling each sweep's runs'
  ``summary.json``, one group per sweep folder (and point): per agent, the mean early
  return (mean over seeds and its range) and, for each capability, the pooled share of runs
  whose marginal ends on the right side of d when the person lacks it and when they have
  it, with the lowest and highest share of one seed.

Run: ``python experiments/replicates.py run configs/navigation-dqn-paper.toml --seeds 0 1 2 3 4
--trials 10 --out runs/rep && python experiments/replicates.py table runs/rep/navigation-dqn-paper``.
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from pathlib import Path


def sweep_text(config: str, seeds, trials: int, overrides) -> str:
    """The sweep file of a replication: the config, its seeds, what ``[set]`` fixes."""
    from capframe.sweep.spec import flatten

    sets = flatten(dict(overrides))  # an inline-table value as dotted keys
    if trials:
        sets["experiment.trials"] = trials
    lines = [f"base = {json.dumps(str(Path(config).resolve()))}",
             f"seeds = {json.dumps(list(seeds))}", "[set]"]
    lines += [f"{json.dumps(k)} = {json.dumps(v)}" for k, v in sets.items()]
    return "\n".join(lines) + "\n"


def run(config: str, seeds, trials: int, out: Path, workers: int, overrides) -> Path:
    from capframe.sweep import run_sweep

    stem = Path(config).stem
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{stem}.sweep.toml"
    path.write_text(sweep_text(config, seeds, trials, overrides))
    target = out / stem
    t0 = time.perf_counter()
    result = run_sweep(path, target, workers=workers, resume=(target / "sweep.json").is_file(),
                       plots=False)
    if result.failed:
        raise SystemExit("failed: " + "; ".join(result.failed))
    print(f"{target}: {time.perf_counter() - t0:.1f} s")
    return target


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
    for d in map(Path, dirs):
        if not (d / "sweep.json").is_file():
            raise SystemExit(f"{d}: not a replication (want a sweep folder holding "
                             "sweep.json, as `replicates.py run` writes)")
        plan = json.loads((d / "sweep.json").read_text())
        single = len({p["name"].rsplit("-s", 1)[0] for p in plan["points"]}) == 1
        for p in plan["points"]:
            summary = d / "runs" / p["name"] / "summary.json"
            if not summary.is_file():
                raise SystemExit(f"{summary}: missing; finish the sweep first (run again)")
            point = p["name"].rsplit("-s", 1)[0]
            groups[d.name if single else f"{d.name}/{point}"].append(
                json.loads(summary.read_text()))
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
