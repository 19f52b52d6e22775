"""The lock-step DQN against the loop's DQN, side by side in one process, one core.

1. **Same work**: ``--nets`` DQN learners on navigation's network (18-64-64-9, the config's
   parameters: batch 32, a gradient step every 4 env steps, target sync every 500, starting
   as the online copies do, ``loaded_learning_starts``), each fed its own stream of
   ``--steps`` transitions and asked for its greedy action at every step: one network at a
   time (the existing learner, ``DQN.greedy_action`` + ``DQN.update``) against one batched
   network (:class:`capframe.lockstep.dqn.BatchedDQN`: ``values`` + ``update`` for all at
   once). Same transitions, same number of gradient steps and target syncs (checked).
2. **End to end**: the online phase of a small DQN navigation experiment
   (configs/navigation-dqn.toml, ``--trials`` trials x 4 persons x 3 agents x ``--episodes``
   episodes, one bank pre-trained once with ``--pretrain`` episodes a combination), loop
   engine (:func:`capframe.experiment.run_job` per job) against the numpy lock-step engine
   (:func:`capframe.lockstep.engine.run_lockstep`), both on this one core.

torch runs on one thread, as the learners set it (``threads = 1``). Wall-clock and CPU time
(``time.process_time``) are printed; the machine is shared, so read the ratios.

Run: ``python benchmarks/bench_dqn_lockstep.py [--nets N] [--steps T] [--trials K]
[--episodes E] [--pretrain P] [--skip-e2e]``
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
from capframe_plugins.learners.dqn import DQN, DQNParams
from capframe_plugins.tasks.navigation import NavigationTask

from capframe import experiment as ex
from capframe.config import load_config
from capframe.lockstep.dqn import BatchedDQN
from capframe.lockstep.engine import run_lockstep

CONFIG = "configs/navigation-dqn.toml"


def _clock():
    return time.perf_counter(), time.process_time()


def _since(t):
    wall, cpu = _clock()
    return {"wall_s": round(wall - t[0], 3), "cpu_s": round(cpu - t[1], 3)}


def _streams(n: int, steps: int, n_states: int, n_actions: int):
    rng = np.random.default_rng(0)
    return {"s": rng.integers(0, n_states, (steps, n)), "a": rng.integers(0, n_actions, (steps, n)),
            "s2": rng.integers(0, n_states, (steps, n)), "r": rng.normal(size=(steps, n)),
            "term": rng.random((steps, n)) < 0.03}


def same_work(n: int, steps: int) -> dict:
    """N networks one at a time against one batched network, the same transitions."""
    task = NavigationTask()
    cfg = load_config(CONFIG)
    p = DQNParams(**{**{k: getattr(cfg.learner.params, k) for k in
                        ("gamma", "lr", "hidden", "batch_size", "buffer_size", "learning_starts",
                         "loaded_learning_starts", "train_freq", "target_update")}})
    base = DQN(task.n_discrete_states, task.action_space.n, p,
               task.state_features().astype(np.float32))
    x = _streams(n, steps, task.n_discrete_states, task.action_space.n)
    nets = [base.copy() for _ in range(n)]
    t = _clock()
    for k in range(steps):
        s, a, s2, r, term = (x[f][k] for f in ("s", "a", "s2", "r", "term"))
        for i, net in enumerate(nets):
            net.greedy_action(int(s[i]))
            net.update(int(s[i]), int(a[i]), float(r[i]), int(s2[i]), bool(term[i]), False)
    one = _since(t)
    batched = BatchedDQN.tiled(base.copy(), [np.random.SeedSequence(i) for i in range(n)])
    rows, full = np.arange(n), np.ones((n, task.action_space.n), dtype=bool)
    t = _clock()
    for k in range(steps):
        s, a, s2, r, term = (x[f][k] for f in ("s", "a", "s2", "r", "term"))
        batched.values(rows, s).argmax(axis=1)
        batched.update(rows, s, a, r, s2, term, full)
    many = _since(t)
    assert batched.net.t == nets[0].gradient_steps, (batched.net.t, nets[0].gradient_steps)
    return {"networks": n, "steps_each": steps, "gradient_steps_each": batched.net.t,
            "one_at_a_time": one, "batched": many,
            "ratio_wall": round(one["wall_s"] / many["wall_s"], 1),
            "ratio_cpu": round(one["cpu_s"] / many["cpu_s"], 1)}


def end_to_end(trials: int, episodes: int, pretrain: int) -> dict:
    """The online phase of a small experiment, loop against lock-step, one bank."""
    cfg = load_config(CONFIG, overrides={"experiment.trials": trials,
                                         "experiment.episodes": episodes,
                                         "pretrain.episodes": pretrain})
    t = _clock()
    bank = ex.pretrain(cfg, workers=1)
    pre = _since(t)
    jobs = [(tr, c) for tr in range(trials) for c in ex.combinations(cfg, bank.space)]
    t = _clock()
    lock = run_lockstep(cfg, bank, jobs, ex.make_person, ex.make_session)
    lockstep = _since(t)
    t = _clock()
    loop = {j: ex.run_job(cfg, bank, *j) for j in jobs}
    looped = _since(t)
    means = {}
    for name, res in (("loop", loop), ("lockstep", lock)):
        for agent in cfg.experiment.agents:
            means.setdefault(agent, {})[name] = round(float(np.mean(
                [np.mean(res[j][agent][0]) for j in jobs])), 2)
    return {"runs": len(jobs) * len(cfg.experiment.agents), "episodes": episodes,
            "pretrain": pre, "loop": looped, "lockstep": lockstep,
            "ratio_wall": round(looped["wall_s"] / lockstep["wall_s"], 1),
            "mean_return": means}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nets", type=int, default=120)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--trials", type=int, default=8)
    ap.add_argument("--episodes", type=int, default=60)
    ap.add_argument("--pretrain", type=int, default=100)
    ap.add_argument("--skip-e2e", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    out = {"torch_threads": torch.get_num_threads(), "same_work": same_work(args.nets, args.steps)}
    print(json.dumps(out["same_work"]), flush=True)
    if not args.skip_e2e:
        out["end_to_end"] = end_to_end(args.trials, args.episodes, args.pretrain)
        print(json.dumps(out["end_to_end"]), flush=True)
    sw = out["same_work"]
    print(f"same work ({sw['networks']} networks x {sw['steps_each']} steps, "
          f"{sw['gradient_steps_each']} gradient steps each): one at a time "
          f"{sw['one_at_a_time']['wall_s']} s, batched {sw['batched']['wall_s']} s: "
          f"{sw['ratio_wall']}x (CPU {sw['ratio_cpu']}x)")
    if "end_to_end" in out:
        e = out["end_to_end"]
        print(f"end to end ({e['runs']} runs x {e['episodes']} episodes, online): loop "
              f"{e['loop']['wall_s']} s, lock-step {e['lockstep']['wall_s']} s: "
              f"{e['ratio_wall']}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
