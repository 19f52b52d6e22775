"""``dqn-conditioned`` with persons whose combination pre-training never saw
(docs/results/dqn.md, "Conditioned on combinations it never saw").

For each k: pre-train the one network ``Q(s, c)`` on ``errands`` with ``--episodes``
episodes, each with a person drawn uniformly (at k >= 8 a sample of the ``2**k``
combinations; the bank records which it told the network, ``bank.seen``). Then draw
``--persons`` persons pre-training saw and as many it never saw (:func:`split_persons`) and
measure, per person, on the same seeded ``--eval`` episodes: the greedy return of the view
``Q(s, c)`` with the person's code, of the unknown-person view (``code = 0``), and of the
optimal policy (value iteration on ``errands``' ``transition_model()``, the
:mod:`capframe.planning` utilities).

Writes ``OUT/dqn_unseen.json`` and prints the Markdown table.

Run: ``python experiments/dqn_unseen.py --out runs/dqn_unseen`` (k = 12, where the unseen
are enumerated, and 24; 6000 episodes, one gradient step per env step; 6.6 min on 2 shared
cores); ``--ks 24 --max-steps 150`` for errands with a longer time limit (random exploration
rarely finishes at k = 24 within the default 30 steps); ``--ks 8 --episodes 200 --persons 4
--eval 5`` for a small one.
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import time
from pathlib import Path

import numpy as np

from capframe.agent import greedy_return
from capframe.config import config_from_mapping
from capframe.experiment import make_task, pretrain
from capframe.planning import value_iteration


def config(k: int, args):
    """The experiment config: errands at ``k``, dqn-conditioned, outcome evidence only (no
    estimator runs here; the config layer needs a valid one)."""
    return config_from_mapping({
        "seed": args.seed,
        "task": {"name": "errands", "n_capabilities": k,
                 **({"max_steps": args.max_steps} if args.max_steps else {})},
        "learner": {"name": "dqn-conditioned", "hidden": list(args.hidden), "lr": args.lr,
                    "train_freq": args.train_freq},
        "pretrain": {"episodes": 1, "random_episodes": args.episodes},
        "capability_model": {"name": "factored" if k > 12 else "joint"},
        "evidence": [{"name": "outcome"}],
        "experiment": {"persons": 4, "trials": 1, "episodes": 1}})


def split_persons(seen, n_combinations: int, count: int, rng: random.Random
                  ) -> tuple[list[int], list[int]]:
    """``count`` persons drawn from ``seen`` and ``count`` never in it (each without
    repeats; fewer where there are fewer). Unseen ones are enumerated up to 2**16
    combinations, else drawn uniformly and redrawn when seen."""
    seen_set = set(int(c) for c in seen)
    told = rng.sample(sorted(seen_set), min(count, len(seen_set)))
    if n_combinations <= 1 << 16:
        pool = [c for c in range(n_combinations) if c not in seen_set]
        return told, rng.sample(pool, min(count, len(pool)))
    unseen: list[int] = []
    while len(unseen) < min(count, n_combinations - len(seen_set)):
        c = rng.randrange(n_combinations)
        if c not in seen_set and c not in unseen:
            unseen.append(c)
    return told, unseen


class Greedy:
    """The greedy policy of a Q table (``greedy_action`` as the learners: first maximum)."""

    def __init__(self, q: np.ndarray):
        self.rows = q.tolist()

    def greedy_action(self, s, enabled=None):
        row = self.rows[s]
        return max(range(len(row)) if enabled is None else enabled, key=row.__getitem__)


def person_returns(cfg, bank, c: int, episodes: int, seed: int) -> dict[str, float]:
    """Mean greedy return with person ``c``: told (``Q(s, c)``), unknown and optimal."""
    q = value_iteration(make_task(cfg, capabilities=c).transition_model(),
                        cfg.learner.params.gamma)
    out = {}
    for name, policy in (("told", bank.policy_of(c)), ("unknown", bank.random_policy),
                         ("optimal", Greedy(q))):
        out[name] = greedy_return(make_task(cfg, capabilities=c), policy, episodes, seed)
    return out


def measure(k: int, args) -> dict:
    cfg = config(k, args)
    t0 = time.perf_counter()
    bank = pretrain(cfg, workers=1)
    t1 = time.perf_counter()
    rng = random.Random(args.seed * 1000 + k)
    groups = dict(zip(("seen", "unseen"), split_persons(bank.seen, bank.space.n_combinations,
                                                        args.persons, rng)))
    rows = {}
    for group, persons in groups.items():
        got = [person_returns(cfg, bank, c, args.eval, seed=10_000 + i)
               for i, c in enumerate(persons)]
        rows[group] = {name: [g[name] for g in got] for name in ("told", "unknown", "optimal")}
        rows[group]["persons"] = persons
    told = set(bank.seen)
    split_ok = set(groups["seen"]) <= told and not set(groups["unseen"]) & told
    return {"k": k, "episodes": args.episodes, "seen": len(bank.seen),
            "combinations": bank.space.n_combinations,
            "env_steps": bank.meta["pretrain_env_steps"], "pretrain_s": round(t1 - t0, 1),
            "eval_s": round(time.perf_counter() - t1, 1), "rows": rows,
            "slotted": bank.slotted, "master_states": bank.master.n_states,
            "split_ok": split_ok}


def _mean_sd(xs) -> str:
    if not xs:
        return "-"
    sd = statistics.stdev(xs) if len(xs) > 1 else 0.0
    return f"{statistics.fmean(xs):.2f} +- {sd:.2f}"


def table(results: list[dict]) -> str:
    lines = ["| k | pre-training episodes | combinations told (of 2**k) | persons | n | "
             "Q(s, c) greedy return | unknown code | optimal | Q(s, c) / optimal gap | "
             "within 0.5 of optimal | pre-training / eval wall |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        for group, row in r["rows"].items():
            gap = [o - t for o, t in zip(row["optimal"], row["told"])]
            cells = [r["k"], r["episodes"], f"{r['seen']:,} of {r['combinations']:,}", group,
                     len(row["told"])]
            cells += [_mean_sd(xs) for xs in (row["told"], row["unknown"], row["optimal"], gap)]
            cells.append(f"{sum(g <= 0.5 for g in gap)} of {len(gap)}")
            cells.append(f"{r['pretrain_s']} s / {r['eval_s']} s")
            lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/dqn_unseen"))
    ap.add_argument("--ks", type=int, nargs="+", default=[12, 24])
    ap.add_argument("--episodes", type=int, default=6000, help="pre-training episodes")
    ap.add_argument("--persons", type=int, default=30, help="persons per group")
    ap.add_argument("--eval", type=int, default=20, help="evaluation episodes per person")
    ap.add_argument("--hidden", type=int, nargs="+", default=[64, 64])
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--train-freq", type=int, default=1,
                    help="env steps per gradient step (the learner's default: 4)")
    ap.add_argument("--max-steps", type=int, default=0,
                    help="errands' time limit (0: the task's, 30)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    for k in args.ks:
        results.append(measure(k, args))
        print(f"k = {k}: pre-training {results[-1]['pretrain_s']} s, "
              f"evaluation {results[-1]['eval_s']} s", flush=True)
    (args.out / "dqn_unseen.json").write_text(json.dumps(results, indent=1))
    print(table(results))


if __name__ == "__main__":
    main()
