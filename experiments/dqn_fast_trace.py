"""Trace the policy evidence for a present capability (docs/results/dqn.md, "Why DQN lost
present ``fast``").

Runs the rlc agents of one config with the persons who have ``--capability`` (``fast`` on
navigation), on a loaded bank, exactly as ``capframe run`` does (:func:`run_job`, same
seeds), and records for every evidence batch the policy source's ``L[c]``, each pair's
``log pi*(a | s, c)``, whether the online learner had taken a gradient step yet and how many
advice steps (``rlc-kexp``) had been taken; per run, the env steps, the advice steps and
the transitions the online learner was given (the growth of its ``steps``, where it has
one). Options
change only the online learner:

* ``--frozen``: the learner never updates (its pre-trained values act all run);
* ``--init-config C --init-bank B``: online learning starts from bank ``B``'s
  random-capability policy instead (scored, advised and masked by the main bank as usual);
* ``--online '{"lr": 1e-4}'``: the online copy is rebuilt with these learner parameters
  (the bank's check on the learner's parameters is left as it is);
* ``--advice-unlearned``: ``rlc-kexp``'s advice steps (the bank's greedy action for the
  current estimate) are taken but not given to the online learner's ``update``; every other
  transition is, so the learner's replay buffer holds no advice.

Printed per agent: runs that keep the capability, the batch where it first fell below d,
batches before the first gradient step, and ``dL = L[with] - L[without]`` (each person's
combination against the same one without the capability) over the first ``--k`` batches
and per batch before the loss. ``--out FILE`` writes the whole trace as JSON.

Run: ``python experiments/dqn_fast_trace.py configs/navigation-dqn-paper.toml runs/dqn/bank.npz
[--frozen]`` (about a minute on navigation's quick config).
"""

from __future__ import annotations

import argparse
import json
import statistics

import attrs
import numpy as np

from capframe.config import load_config
from capframe.experiment import load_bank, run_job


def trace(cfg, bank, capability: str, trials: int, *, frozen=False, init_bank=None,
          online=None, advice_unlearned=False) -> list[dict]:
    from capframe_plugins.evidence import policy as pol

    space = bank.space
    j = space.names.index(capability)
    source = init_bank or bank
    current: dict = {}

    def initial_policy(init):
        lr = type(source).initial_policy(source, init)
        if online:
            new = type(lr)(lr.n_states, lr.n_actions, attrs.evolve(lr.params, **online),
                           lr.features, lr.meta)
            new.load_state_dict(lr.state_dict())
            lr = new
        learn = (lambda *args, **kwargs: None) if frozen else lr.update

        def update(*args, **kwargs):
            current["steps"] += 1
            if current["pending_advice"]:
                current["pending_advice"] = False
                if advice_unlearned:
                    return None
            return learn(*args, **kwargs)

        lr.update = update
        current.update(learner=lr, batches=[], advice=0, pending_advice=False, steps=0,
                       steps0=getattr(lr, "steps", None))
        return lr

    def greedy_action(estimate, observation, enabled=None):
        # called by run_online only for an advice step, just before that step's update
        current["advice"] += 1
        current["pending_advice"] = True
        return type(bank).greedy_action(bank, estimate, observation, enabled)

    original = pol.PolicyEvidence.log_likelihood

    def log_likelihood(self, batch):
        ll = original(self, batch)
        obs = np.asarray(batch.observations, dtype=np.intp)
        lp = pol.policy_log_probs(bank.values(obs), None, self.params)
        lr = current["learner"]
        current["batches"].append({
            "L": ll.tolist(), "obs": obs.tolist(), "actions": batch.actions.tolist(),
            "log_pi": lp[:, np.arange(len(obs)), batch.actions].tolist(),
            "trained": getattr(lr, "_adam_t", 1) > 0, "advice": current["advice"],
            "enabled": batch.enabled.any(axis=0).tolist()})
        return ll

    bank.initial_policy = initial_policy
    bank.greedy_action = greedy_action
    pol.PolicyEvidence.log_likelihood = log_likelihood
    out = []
    try:
        for combo in range(space.n_combinations):
            if not combo >> j & 1:
                continue
            for trial in range(trials):
                for agent in ("rlc", "rlc-kexp"):
                    one = attrs.evolve(cfg, experiment=attrs.evolve(cfg.experiment,
                                                                     agents=(agent,)))
                    _returns, est = run_job(one, bank, trial, combo)[agent]
                    out.append({"combination": combo, "trial": trial, "agent": agent,
                                "estimates": list(est), "batches": current["batches"],
                                "steps": current["steps"], "advice": current["advice"],
                                "learned": None if current["steps0"] is None else
                                current["learner"].steps - current["steps0"]})
    finally:
        pol.PolicyEvidence.log_likelihood = original
        del bank.initial_policy, bank.greedy_action
    return out


def summarise(runs: list[dict], j: int, threshold: float, k: int) -> dict:
    out = {}
    for agent in ("rlc", "rlc-kexp"):
        rows = [r for r in runs if r["agent"] == agent]
        lost, before_grad, first_k, per_batch = [], [], [], []
        for r in rows:
            w, wo = r["combination"], r["combination"] & ~(1 << j)
            fell = next((i for i, (_n, m) in enumerate(r["estimates"]) if m[j] < threshold),
                        None)
            lost.append(fell)
            before_grad.append(sum(not b["trained"] for b in r["batches"]))
            d = [b["L"][w] - b["L"][wo] for b in r["batches"]]
            first_k.append(sum(d[:k]))
            per_batch += d[:len(d) if fell is None else fell]
        kept = sum(r["estimates"][-1][1][j] >= threshold for r in rows)
        out[agent] = {
            "kept": f"{kept}/{len(rows)}", "fell_below_d_at_batch": lost,
            "batches_before_first_gradient_step": before_grad,
            f"dL_first_{k}_batches_mean": round(statistics.fmean(first_k), 2),
            "dL_per_batch_before_loss_mean_sd": [round(statistics.fmean(per_batch), 2),
                                                 round(statistics.pstdev(per_batch), 2)]}
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("bank")
    ap.add_argument("--capability", default="fast")
    ap.add_argument("--trials", type=int, default=0, help="default: the config's")
    ap.add_argument("--k", type=int, default=10, help="batches summed in dL_first_k")
    ap.add_argument("--frozen", action="store_true")
    ap.add_argument("--init-config")
    ap.add_argument("--init-bank")
    ap.add_argument("--online", default="{}", help="JSON learner parameters for the online copy")
    ap.add_argument("--advice-unlearned", action="store_true",
                    help="rlc-kexp's advice steps are not given to the online learner")
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    if bool(a.init_config) != bool(a.init_bank):
        ap.error("--init-config and --init-bank go together")
    cfg = load_config(a.config)
    bank = load_bank(cfg, a.bank)
    init_bank = load_bank(load_config(a.init_config), a.init_bank) if a.init_bank else None
    if a.capability not in bank.space.names:
        ap.error(f"--capability must be one of {list(bank.space.names)}")
    runs = trace(cfg, bank, a.capability, a.trials or cfg.experiment.trials, frozen=a.frozen,
                 init_bank=init_bank, online=json.loads(a.online) or None,
                 advice_unlearned=a.advice_unlearned)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(runs, f)
    j = bank.space.names.index(a.capability)
    print(json.dumps(summarise(runs, j, cfg.agent.threshold, a.k), indent=2))


if __name__ == "__main__":
    main()
