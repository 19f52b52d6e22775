"""How far a pre-trained policy bank is from the exact one, where the evidence comes from
(docs/results/dqn.md, "The DQN bank against the exact values").

For a task with a model (:meth:`Task.transition_model`), value iteration gives the exact
``Q*(s, a | c)`` of every combination (:mod:`capframe.planning`). Given a bank and a trace
of evidence pairs (``experiments/dqn_fast_trace.py --out``), this prints, over the traced
pairs of the first ``--batches`` batches:

* ``|Q - Q*|``: mean absolute error of the bank's values in the traced states, every
  combination and action;
* the centred error: the same after subtracting each row's mean from both (Boltzmann
  policies do not change when a row is shifted, so this is the part that matters);
* ``dL`` per pair: the mean of ``log pi(a | s, c) - log pi(a | s, c without CAP)`` (the
  policy source's likelihood, the config's temperature and lapse) for the traced actions,
  under the bank and under the exact values.

``--write-exact OUT`` writes a bank in the ``tabular-q`` format whose combination policies
are the exact ``Q*`` tables (the random-capability policy is kept from BANK, which must be a
``tabular-q`` bank of CONFIG): ``capframe run CONFIG --bank OUT`` then runs the experiment
scored by the exact policies.

Run: ``python experiments/bank_accuracy.py configs/navigation-dqn-paper.toml runs/dqn/bank.npz
trace.json``.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from capframe.checkpoint import load_arrays, save_arrays
from capframe.config import load_config
from capframe.experiment import load_bank, make_task
from capframe.planning import exact_tables


def exact_q(cfg) -> np.ndarray:
    probe = make_task(cfg)
    return exact_tables(lambda c: make_task(cfg, capabilities=c), probe.capability_space,
                        cfg.learner.params.gamma)


def traced_pairs(trace: list[dict], batches: int):
    s, a, w = [], [], []
    for run in trace:
        for b in run["batches"][:batches]:
            s += b["obs"]
            a += b["actions"]
            w += [run["combination"]] * len(b["obs"])
    return np.array(s, dtype=np.intp), np.array(a, dtype=np.intp), np.array(w, dtype=np.intp)


def accuracy(q: np.ndarray, exact: np.ndarray, pairs, bit: int, evidence_params) -> dict:
    """The three figures of the module docstring for bank values ``q`` (``(2**k, n, A)``)."""
    from capframe_plugins.evidence.policy import policy_log_probs

    s, a, w = pairs
    wo = w & ~(1 << bit)
    qs, qx = q[:, s], exact[:, s]
    centred = (qs - qs.mean(-1, keepdims=True)) - (qx - qx.mean(-1, keepdims=True))
    lp, lx = policy_log_probs(q, None, evidence_params), policy_log_probs(exact, None,
                                                                           evidence_params)
    return {"pairs": len(s), "abs_error": float(np.abs(qs - qx).mean()),
            "centred_error": float(np.abs(centred).mean()),
            "dL_per_pair": float((lp[w, s, a] - lp[wo, s, a]).mean()),
            "dL_per_pair_exact": float((lx[w, s, a] - lx[wo, s, a]).mean())}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("bank")
    ap.add_argument("trace", nargs="?", help="JSON from dqn_fast_trace.py --out")
    ap.add_argument("--capability", default="fast")
    ap.add_argument("--batches", type=int, default=30)
    ap.add_argument("--write-exact", metavar="OUT")
    a = ap.parse_args(argv)
    cfg = load_config(a.config)
    exact = exact_q(cfg)
    if a.write_exact:
        if cfg.learner.name != "tabular-q":
            ap.error("--write-exact needs a tabular-q config and bank (the exact tables are "
                     f"written in its format), got learner {cfg.learner.name!r}")
        load_bank(cfg, a.bank)  # refuses a bank of another task or learner
        arrays, meta = load_arrays(a.bank)
        for c in range(exact.shape[0]):
            arrays[f"combination{c}.q"] = exact[c]
        meta["exact_combinations"] = True
        print("wrote", save_arrays(a.write_exact, arrays, meta))
    if a.trace:
        bank = load_bank(cfg, a.bank)
        if a.capability not in bank.space.names:
            ap.error(f"--capability must be one of {list(bank.space.names)}")
        with open(a.trace) as f:
            trace = json.load(f)
        pairs = traced_pairs(trace, a.batches)
        q = bank.values(list(range(exact.shape[1])))
        policy = next((c for c in cfg.evidence if c.name == "policy"), None)
        if policy is None:
            ap.error("the config has no [[evidence]] name = \"policy\" table to score with")
        out = accuracy(q, exact, pairs, bank.space.names.index(a.capability), policy.params)
        print(json.dumps({k: round(v, 4) if isinstance(v, float) else v
                          for k, v in out.items()}, indent=2))


if __name__ == "__main__":
    main()
