"""The cost of policy evidence per update: every combination's policy (``combinations =
"all"``) against ``k + 1`` of them (``"local"``), on errands-sized banks.

Banks of random Q-tables over errands' states and actions at each k: a complete one (a
policy per combination, up to k = 12) and a designed one (``k + 2`` policies). Each update
is a batch of ``l = 10`` random greedy pairs, every action enabled, scored by the source
(``repeats = "learned"``, ``variant = "masked-combination"``, the recommended estimator's;
and ``repeats = "every"``, ``variant = "paper"``, every pair scored), then, for the local
source, its k factors taken by the factored model (marginals read after each update, as
the session does). ``--dqn``: also a ``dqn-conditioned`` bank (one network ``Q(s, c)``,
pre-trained for 30 episodes: the time, not the values, is measured), the local source's
``k + 1`` combinations in one forward pass. Medians of ``--repeats`` runs of ``--updates``
updates, in this process.

Run: ``python benchmarks/bench_policy_local.py`` (``--ks 8 12 16 24 --dqn``).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from capframe.bank import PolicyBank, designed_combinations
from capframe.interfaces import EvidenceBatch, EvidenceContext
from capframe_plugins.evidence.policy import PolicyEvidence, PolicyEvidenceParams
from capframe_plugins.learners.tabular_q import TabularQ
from capframe_plugins.models.factored import FactoredCapabilityModel
from capframe_plugins.tasks.errands import ErrandsParams, ErrandsTask

SETTINGS = {"learned": dict(repeats="learned", variant="masked-combination", temperature=3.0),
            "every": dict(repeats="every", variant="paper")}


def _table(rng, n_states: int, n_actions: int) -> TabularQ:
    t = TabularQ(n_states, n_actions)
    t.q = rng.normal(0.0, 2.0, (n_states, n_actions)).tolist()
    return t


def banks(k: int, rng) -> tuple:
    task = ErrandsTask(params=ErrandsParams(n_capabilities=k))
    n, a = task.n_discrete_states, task.action_space.n
    space = task.capability_space
    designed = designed_combinations(task.requirement_matrix)
    made = PolicyBank(space, task.action_names, [_table(rng, n, a) for _ in designed],
                      _table(rng, n, a), combinations=designed)
    full = None
    if k <= 12:
        full = PolicyBank(space, task.action_names,
                          [_table(rng, n, a) for _ in range(space.n_combinations)],
                          _table(rng, n, a))
    return task, made, full


def batches(task, count: int, rng) -> list:
    n, a, k = task.n_discrete_states, task.action_space.n, task.capability_space.k
    return [EvidenceBatch.of(rng.integers(0, n, 10).tolist(), rng.integers(0, a, 10),
                             np.ones((10, a), dtype=bool), marginals=rng.random(k))
            for _ in range(count)]


def time_source(task, bank, params: dict, data, model: bool, init) -> float:
    src = PolicyEvidence(PolicyEvidenceParams(**params))
    src.bind(EvidenceContext(capability_space=task.capability_space,
                             n_actions=task.action_space.n, bank=bank,
                             requirements=task.requirement_matrix, initial_policy=init))
    fm = FactoredCapabilityModel(task.capability_space, 0.8, change_rate=1e-4) if model \
        else None
    local = params.get("combinations") == "local"
    t0 = time.perf_counter()
    for batch in data:
        if local:
            factors = src.log_likelihood_factors(batch)
            if fm is not None:
                fm.update_factors(factors)
                fm.marginals
        else:
            src.log_likelihood(batch)
    return (time.perf_counter() - t0) / len(data) * 1e6


def median(fn, repeats: int) -> float:
    return statistics.median(fn() for _ in range(repeats))


def conditioned(k: int):
    from capframe.config import config_from_mapping
    from capframe.experiment import make_task, pretrain

    cfg = config_from_mapping({
        "seed": 3, "task": {"name": "errands", "n_capabilities": k},
        "learner": {"name": "dqn-conditioned", "hidden": [64, 64], "learning_starts": 40},
        "pretrain": {"episodes": 1, "random_episodes": 30},
        "capability_model": {"name": "factored"}, "evidence": [{"name": "outcome"}],
        "experiment": {"persons": 2}})
    return make_task(cfg), pretrain(cfg, workers=1)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ks", type=int, nargs="+", default=[8, 12, 16, 24])
    ap.add_argument("--updates", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dqn", action="store_true")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    print("| k | bank | source | repeats | source µs/update | with the factored model's "
          "update µs |")
    print("|---|---|---|---|---|---|")
    for k in args.ks:
        task, made, full = banks(k, rng)
        data = batches(task, args.updates, rng)
        init = _table(rng, task.n_discrete_states, task.action_space.n)
        rows = [("designed", made, "local")] + ([] if full is None else [
            ("complete", full, "local"), ("complete", full, "all")])
        if args.dqn:
            rows.append(("dqn-conditioned", conditioned(k)[1], "local"))
        for name, bank, mode in rows:
            for rep, setting in SETTINGS.items():
                params = dict(setting, combinations=mode)
                alone = median(lambda: time_source(task, bank, params, data, False, init),
                               args.repeats)
                both = "" if mode == "all" else "{:.0f}".format(median(
                    lambda: time_source(task, bank, params, data, True, init), args.repeats))
                print(f"| {k} | {name} | {mode} | {rep} | {alone:.0f} | {both} |",
                      flush=True)


if __name__ == "__main__":
    main()
