"""The paper's estimator against capframe's, on one task, side by side (docs/estimator.md).

Settings, each an ordinary run directory under ``--out`` (all but the first load its bank,
so every setting is scored against the same pre-trained policies and counts):

* ``paper``: ``configs/TASK-paper.toml`` (Eq. 4 over every greedy pair, exact Bayes, no
  probing).
* ``capframe``: ``configs/TASK.toml`` (the recommended estimator: no ``[[evidence]]``).
* ``mismatch-xF`` (``--mismatch F ...``): capframe's with an online person whose
  probability parameters differ from the simulator's by a factor ``F``: every task
  parameter validated as a probability (``unit_interval``) moves its rarer outcome ``F``
  times as often, ``p -> min(1, F p)`` for ``p <= 0.5`` and ``p -> 1 - min(1, F (1 - p))``
  above (navigation at ``F = 3``: slow steps 0.15, refusals 0.15, doors open at the start
  0.3).
* ``change``: capframe's with a person who loses ``--lose`` (default: the first capability)
  half-way through the run; scored against the person at the end.

Run: ``python experiments/estimator.py navigation --out runs/estimator-navigation --workers 2
[--trials 30] [--episodes N] [--mismatch 2 3 4] [--only capframe ...]``; writes
``estimator.json`` and ``estimator.md`` (the tables of docs/estimator.md) into ``--out``. A
setting whose ``summary.json`` exists is not run again.
"""

from __future__ import annotations

import argparse
import json
import tomllib
from pathlib import Path
from typing import Any

import attrs

from capframe.config import config_from_mapping
from capframe.experiment import run_experiment
from capframe.validators import unit_interval

AGENTS = ("rlc", "rlc-kexp")


def scaled(value: float, factor: float) -> float:
    """A probability with its rarer outcome ``factor`` times as likely (capped at 1)."""
    if value <= 0.5:
        return min(1.0, factor * value)
    return 1.0 - min(1.0, factor * (1.0 - value))


def mismatched_params(task_component, factor: float) -> dict[str, float]:
    """``[person.task]`` for a person whose every probability parameter is scaled."""
    out = {}
    for f in attrs.fields(type(task_component.params)):
        if f.validator is unit_interval:
            value = getattr(task_component.params, f.name)
            new = scaled(value, factor)
            if new != value:
                out[f.name] = round(new, 6)
    return out


def settings(task: str, raw_paper: dict, raw_capframe: dict, args) -> dict[str, dict]:
    def over(raw):
        data = json.loads(json.dumps(raw))
        if args.trials:
            data.setdefault("experiment", {})["trials"] = args.trials
        if args.episodes:
            data.setdefault("experiment", {})["episodes"] = args.episodes
        data["experiment"]["agents"] = list(AGENTS)
        return data

    out = {"paper": over(raw_paper), "capframe": over(raw_capframe)}
    base = config_from_mapping(out["capframe"])
    for factor in args.mismatch:
        data = over(raw_capframe)
        data["person"] = {"task": mismatched_params(base.task, factor)}
        out[f"mismatch-x{factor:g}"] = data
    if not args.no_change:
        data = over(raw_capframe)
        names = base.task.spec.factory(base.task.params).capability_names
        lose = args.lose or names[0]
        data["person"] = {"changes": [{"episode": base.experiment.episodes // 2,
                                       "lose": [lose]}]}
        out[f"change-lose-{lose}"] = data
    if args.only:
        out = {k: v for k, v in out.items() if k in args.only}
    return out


def metrics(summary: dict) -> dict[str, Any]:
    """Per agent: early return, the share of runs right at the end per capability present
    and absent, the lowest of them, and the median pairs until right for good per person."""
    out = {}
    for agent in AGENTS:
        s = summary["agents"].get(agent)
        if not s or "estimates" not in s:
            continue
        e = s["estimates"]
        by_cap = e["final_correct_by_capability"]
        present = {k[:-2]: v for k, v in by_cap.items() if k.endswith("=1")}
        absent = {k[:-2]: v for k, v in by_cap.items() if k.endswith("=0")}
        out[agent] = {
            "early_return": s["early_mean"],
            "present": present, "absent": absent,
            "lowest_present": min(present.values()) if present else None,
            "lowest_absent": min(absent.values()) if absent else None,
            "all_right_at_end": e["runs_all_right_at_end"],
            "median_pairs_to_right": e["median_steps_until_right_for_good"],
            "pairs_to_right": {c: d["median_steps"] for c, d in e["by_combination"].items()},
            "right_at_end_by_person": {c: d["right_at_end"]
                                       for c, d in e["by_combination"].items()},
        }
    return out


def summary_table(results: dict[str, dict]) -> str:
    """The README's table: paper against capframe, per agent."""
    lines = ["| estimator | agent | present right (lowest) | absent right (lowest) | "
             "pairs until right (median) "
             "| early return |", "|---|---|---|---|---|---|"]
    for name in ("paper", "capframe"):
        for agent, m in results.get(name, {}).items():
            mean, half = m["early_return"]
            pairs = m.get("median_pairs_to_right")
            lines.append(
                f"| {name} | {agent} | {min(m['present'].values()):.2f} | "
                f"{min(m['absent'].values()):.2f} | "
                f"{'never' if pairs is None else f'{pairs:.0f}'} | {mean:.1f} ± {half:.1f} |")
    return "\n".join(lines) + "\n"


def markdown(task: str, results: dict[str, dict], walls: dict[str, float]) -> str:
    lines = [f"### {task}", "", summary_table(results),
             "Per setting and capability:", "",
             "| setting | agent | early return | present right (lowest) | absent right "
             "(lowest) | all right at end | wall time |", "|---|---|---|---|---|---|---|"]

    def caps(d):
        return ", ".join(f"{k} {v:.2f}" for k, v in sorted(d.items())) or "-"

    for name, res in results.items():
        for agent, m in res.items():
            mean, half = m["early_return"]
            lines.append(f"| {name} | {agent} | {mean:.1f} ± {half:.1f} | {caps(m['present'])} "
                         f"| {caps(m['absent'])} | {m['all_right_at_end']:.2f} | "
                         f"{walls.get(name, float('nan')):.0f} s |")
    persons = sorted({p for res in results.values() for m in res.values()
                      for p in m["pairs_to_right"]})
    lines += ["", "Median evidence pairs until the estimate is right for good (over the runs "
              "right at the end; `never`: none is), per person:", "",
              "| setting | agent | " + " | ".join(persons) + " |",
              "|---|---|" + "---|" * len(persons)]
    for name, res in results.items():
        for agent, m in res.items():
            cells = []
            for p in persons:
                v = m["pairs_to_right"].get(p)
                right = m["right_at_end_by_person"].get(p, 0.0)
                cells.append("never" if v is None else f"{v:.0f} ({right:.2f})")
            lines.append(f"| {name} | {agent} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("task", help="navigation, manipulation or scavenger-hunt "
                                 "(configs/TASK.toml and configs/TASK-paper.toml)")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--trials", type=int, default=0, help="override experiment.trials")
    ap.add_argument("--episodes", type=int, default=0, help="override experiment.episodes")
    ap.add_argument("--mismatch", type=float, nargs="*", default=[3.0])
    ap.add_argument("--lose", default="", help="the capability lost half-way (default: the "
                                               "task's first)")
    ap.add_argument("--no-change", action="store_true")
    ap.add_argument("--only", nargs="*", default=[])
    ap.add_argument("--configs", type=Path, default=Path(__file__).parent.parent / "configs")
    args = ap.parse_args(argv)
    raw_paper = tomllib.loads((args.configs / f"{args.task}-paper.toml").read_text())
    raw_capframe = tomllib.loads((args.configs / f"{args.task}.toml").read_text())
    args.out.mkdir(parents=True, exist_ok=True)
    results, walls, bank = {}, {}, None
    first = args.out / "paper"
    if (first / "bank.npz").is_file():
        bank = first / "bank.npz"
    for name, raw in settings(args.task, raw_paper, raw_capframe, args).items():
        target = args.out / name
        cfg = config_from_mapping(raw, source=f"{args.task} {name}")
        if (target / "summary.json").is_file():
            summary = json.loads((target / "summary.json").read_text())
        else:
            summary = run_experiment(cfg, target, workers=args.workers or None,
                                     bank_path=bank, plots=False)
        if bank is None:
            bank = target / "bank.npz"
        results[name] = metrics(summary)
        walls[name] = summary["wall_time_s"]["total"]
        print(f"{name}: " + json.dumps({a: (m["lowest_present"], m["lowest_absent"])
                                        for a, m in results[name].items()}), flush=True)
    (args.out / "estimator.json").write_text(json.dumps(
        {"task": args.task, "results": results, "wall_time_s": walls}, indent=2))
    (args.out / "estimator.md").write_text(markdown(args.task, results, walls))
    print(markdown(args.task, results, walls))


if __name__ == "__main__":
    main()
