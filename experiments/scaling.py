"""Estimation at k = 4 to 24 capabilities on the ``errands`` task family (docs/scaling.md).

For each k: the factored capability model with outcome evidence per pattern of ``C(a)``,
a designed bank (``k + 2`` policies), ``--persons`` sampled persons x ``--trials`` trials;
up to ``--exact-up-to`` also the exact joint, on the same bank, fed the same likelihood
terms expanded to ``2**k`` (outcome ``tables = "pattern"``), so the difference between the
two is the factored model's approximation alone. Each run is a ``capframe run`` in its own
process: its wall time and the peak resident memory of its largest process (``wait4``'s
``ru_maxrss``, which covers the workers it waited for) are measured from outside.

Writes ``OUT/k{K}-{model}/`` (ordinary run folders), ``OUT/scaling.json``, and prints the
Markdown table of docs/scaling.md.

``--pair-kinds -1`` adds k errand kinds that each need two capabilities (i and i + 1, a
chain through all of them), so the outcome evidence couples capabilities and, with
``--max-block`` below k, the factored model projects: the difference to the exact joint is
then its approximation.

Run: ``python experiments/scaling.py --out runs/scaling`` (the full table: 16 persons x 30
trials, k = 4, 8, 12, 16, 24; about 40 min on 2 cores); ``--ks 4 8 --persons 4 --trials 2
--episodes 200`` for a small one.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path


def config_text(k: int, model: str, args, policy: bool = False) -> str:
    agents = ", ".join(f'"{a}"' for a in args.agents)
    evidence = 'name = "outcome"' + ('\ntables = "pattern"' if model == "joint" else "")
    if policy:  # the recommended estimator's policy source, scored locally
        evidence += POLICY.format(weight=args.policy_weight, around=args.around)
    block = f"\nmax_block = {args.max_block}" if model == "factored" and args.max_block else ""
    return f"""# experiments/scaling.py: k = {k}, the {model} model
seed = {args.seed}

[experiment]
trials = {args.trials}
episodes = {args.episodes}
agents = [{agents}]
early_episodes = 50
persons = {args.persons}
workers = {args.workers}

[task]
name = "errands"
n_capabilities = {k}
pair_kinds = {pairs(k, args)}

[pretrain]
episodes = {args.pretrain_episodes}
combinations = "designed"

[capability_model]
name = "{model}"{block}

[[evidence]]
{evidence}
"""


POLICY = """

[[evidence]]
name = "policy"
combinations = "local"
around = "{around}"
temperature = 3.0
variant = "masked-combination"
repeats = "learned"
weight = {weight}"""


def pairs(k: int, args) -> int:
    """``--pair-kinds``: errand kinds needing two capabilities (-1: k of them, a chain
    through every capability)."""
    m = getattr(args, "pair_kinds", 0)
    return k if m < 0 else min(m, k if k > 1 else 0)


def run_one(k: int, model: str, args, bank: Path | None, policy: bool = False) -> dict:
    name = f"k{k}-{model}" + ("-policy" if policy else "")
    out = Path(args.out) / name
    out.mkdir(parents=True, exist_ok=True)
    cfg = out.parent / f"{name}.toml"
    cfg.write_text(config_text(k, model, args, policy))
    cmd = [sys.executable, "-c", "from capframe.cli import main; main()", "run", str(cfg),
           "--out", str(out), "--quiet",
           "--no-plots"]
    if bank is not None:
        cmd += ["--bank", str(bank)]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    err = proc.stderr.read().decode()
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"k = {k}, {model}: capframe run failed:\n{err[-2000:]}")
    summary = json.loads((out / "summary.json").read_text())
    row = {"k": k, "model": model + (" + policy" if policy else ""), "wall_s": round(wall, 1),
           "peak_rss_mib": round(usage.ru_maxrss / 1024, 1),
           "pretrain_s": summary["wall_time_s"].get("pretrain"),
           "online_s": summary["wall_time_s"].get("online"), "agents": {}}
    for agent, a in summary["agents"].items():
        est = a.get("estimates")
        if est:
            row["agents"][agent] = {
                "runs": a["runs"], "present": est["final_correct_present"],
                "absent": est["final_correct_absent"],
                "all": est["runs_all_right_at_end"], "early": a["early_mean"]}
    return row


def table(rows: list[dict], early: bool = False) -> str:
    """The Markdown table of docs/scaling.md; ``early``: right at the end and the early
    return, per k, evidence and agent (the policy evidence's table)."""
    head = ("| k | evidence | agent | runs | every capability right | present right | absent "
            "right | early return | online s |") if early else \
        ("| k | model | agent | runs | present right | absent right | every capability "
         "right | wall s (pre-train / online) | peak RSS MiB |")
    lines = [head, "|---" * 9 + "|"]
    for r in rows:
        for agent, a in r["agents"].items():
            right = f"{a['all']:.3f} | {a['present']:.3f} | {a['absent']:.3f}" if early else \
                f"{a['present']:.3f} | {a['absent']:.3f} | {a['all']:.3f}"
            rest = f"{a['early'][0]:.3f} ± {a['early'][1]:.3f} | {r['online_s']}" if early \
                else f"{r['wall_s']} ({r['pretrain_s']} / {r['online_s']}) | " \
                f"{r['peak_rss_mib']}"
            lines.append(f"| {r['k']} | {r['model']} | {agent} | {a['runs']} | {right} | "
                         f"{rest} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ks", type=int, nargs="+", default=[4, 8, 12, 16, 24])
    ap.add_argument("--exact-up-to", type=int, default=12)
    ap.add_argument("--persons", type=int, default=16)
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--episodes", type=int, default=600)
    ap.add_argument("--pretrain-episodes", type=int, default=1500)
    ap.add_argument("--agents", nargs="+", default=["rlc", "rlc-kexp"])
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pair-kinds", type=int, default=0,
                    help="errand kinds that need two capabilities, i and i + 1 (-1: k)")
    ap.add_argument("--max-block", type=int, default=0,
                    help="the factored model's max_block (0: its default)")
    ap.add_argument("--policy", choices=("none", "local", "both"), default="none",
                    help="policy evidence, combinations = local: none (outcome alone), "
                    "local (outcome + policy), both (each, on the same bank)")
    ap.add_argument("--policy-weight", type=float, default=0.05)
    ap.add_argument("--around", default="auto", help="the policy source's around")
    ap.add_argument("--out", default="runs/scaling")
    args = ap.parse_args(argv)
    rows = []
    for k in args.ks:
        rows.append(run_one(k, "factored", args, None, policy=args.policy == "local"))
        if args.policy == "both":
            bank = Path(args.out) / f"k{k}-factored" / "bank.npz"
            rows.append(run_one(k, "factored", args, bank, policy=True))
            print(table(rows[-2:], early=True).split("\n", 2)[-1], flush=True)
        if k <= args.exact_up_to:
            bank = Path(args.out) / f"k{k}-factored" / "bank.npz"
            rows.append(run_one(k, "joint", args, bank))
        print(table(rows[-2 if k <= args.exact_up_to else -1:]).split("\n", 2)[-1],
              flush=True)
    Path(args.out, "scaling.json").write_text(json.dumps(rows, indent=2))
    print(table(rows))
    if args.policy != "none":
        print(table(rows, early=True))


if __name__ == "__main__":
    main()
