"""How much each evidence source said about each combination over whole runs (the trace
behind docs/estimator.md, "Why each part, measured").

For a few trials of one person, each ``rlc`` agent's run is repeated exactly as
``capframe run`` makes it (same seeds), with the session recording every update, and the
sum over the run of each source's (weighted) log-likelihood vector is printed relative to
its largest entry: ``0`` for the combination that source favours most, ``-300`` for one it
finds 300 nats less likely. With it the final marginals and a few points of the marginals'
trajectory.

Run: ``python experiments/evidence_totals.py CONFIG BANK PERSON [--trials 3] [--agents rlc
rlc-kexp] [--set key=value ...]``, e.g. ``python experiments/evidence_totals.py
configs/navigation.toml runs/nav/bank.npz open --set agent.probe=0``.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from capframe import seeding
from capframe.agent import AGENTS, run_online
from capframe.config import load_config
from capframe.experiment import load_bank, make_person, make_session


def totals(cfg, bank, person: int, trial: int, agent: str) -> dict:
    task = make_person(cfg, person)
    task.reset_index(seed=seeding.int_seed(cfg.seed, seeding.ENVIRONMENT, trial, person))
    learner = bank.initial_policy(cfg.experiment.init)
    rng = seeding.python_rng(cfg.seed, seeding.AGENT, trial, person, AGENTS.index(agent))
    session = make_session(cfg, task, bank, record_contributions=True,
                           initial_policy=learner.copy(),
                           rng=seeding.numpy_rng(cfg.seed, seeding.EVIDENCE, trial, person,
                                                 AGENTS.index(agent)))
    res = run_online(task, learner, session, bank, cfg.agent, cfg.experiment.episodes, rng,
                     guided=agent == "rlc-kexp", record_every=cfg.experiment.record_every,
                     changes=cfg.person.schedule(bank.space, person))
    sums: dict[str, np.ndarray] = {}
    for c in session.contributions:
        sums[c["source"]] = sums.get(c["source"], 0) + np.asarray(c["L"])
    points = np.linspace(0, len(res.estimates) - 1, 6).astype(int)
    return {
        "trial": trial, "agent": agent,
        "final_marginals": [round(float(m), 3) for m in session.marginals],
        "pairs": session.n_evidence, "steps": session.n_steps,
        "totals": {src: [round(float(x), 1) for x in v - v.max()] for src, v in sums.items()},
        "trajectory": [(res.estimates[i][0], [round(m, 2) for m in res.estimates[i][1]])
                       for i in points],
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("bank")
    ap.add_argument("person", help="a combination name, e.g. open or fast+open")
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--agents", nargs="*", default=["rlc", "rlc-kexp"])
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args(argv)
    overrides = {}
    for item in args.overrides:
        key, _, value = item.partition("=")
        try:
            overrides[key] = json.loads(value)
        except ValueError:
            overrides[key] = value
    cfg = load_config(args.config, overrides=overrides)
    bank = load_bank(cfg, args.bank)
    person = bank.space.combination_index(args.person)
    print("combinations:", list(bank.space.combination_names))
    for trial in range(args.trials):
        for agent in args.agents:
            print(json.dumps(totals(cfg, bank, person, trial, agent)))


if __name__ == "__main__":
    main()
