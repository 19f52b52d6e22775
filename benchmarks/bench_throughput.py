"""Q-learning throughput on the navigation task: capframe's loop against the usual way.

Both run in this one process, one after the other, with the same task, parameters and number
of steps, and the ratio is reported (never an absolute time: machines are shared and noisy).

* baseline: ``gymnasium.make("capframe/Navigation-v0")`` (with gymnasium's wrappers), a numpy
  Q-table, ``np.argmax``, ``rng.random()`` from a numpy Generator: Q-learning written the
  usual way.
* capframe: :func:`capframe.agent.pretrain_policy` on the task's discrete fast path
  (``step_index``) and the list-based :class:`TabularQ`.
* capframe + estimation: the ``rlc`` agent's loop, with a Session doing Eq. 4 updates every
  10 greedy steps.
* the same with the vision source fused in (the task's cues at every evidence step and a
  simulated detector per batch).
* capframe's recommended estimator: outcome evidence at every step (from the task's model),
  learned-choice policy evidence, probing and the change model.

Run: ``python benchmarks/bench_throughput.py [--steps N] [--repeats R]``
"""

from __future__ import annotations

import argparse
import json
import random
import time

import gymnasium as gym
import numpy as np

import capframe  # noqa: F401  (registers the gymnasium id)
from capframe.agent import AgentParams, PretrainParams, pretrain_policy, run_online
from capframe.bank import PolicyBank
from capframe.session import Session
from capframe_plugins.evidence.outcome import OutcomeEvidence
from capframe_plugins.evidence.policy import PolicyEvidence, PolicyEvidenceParams
from capframe_plugins.evidence.vision import VisionEvidence
from capframe_plugins.learners.tabular_q import TabularQ, TabularQParams
from capframe_plugins.models.joint import JointCapabilityModel
from capframe_plugins.tasks.navigation import NavigationTask

from _budget import Counting, Done  # benchmarks/ is on sys.path when run as a script

ALPHA, GAMMA, EPS = 0.1, 0.95, 0.4


def baseline(steps: int, seed: int) -> float:
    env = gym.make("capframe/Navigation-v0", capabilities="fast+open")
    base = env.unwrapped
    q = np.zeros((base.n_discrete_states, env.action_space.n))
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    s = base.discretize(obs)
    t0 = time.perf_counter()
    for _ in range(steps):
        a = int(rng.integers(9)) if rng.random() < EPS else int(np.argmax(q[s]))
        obs, r, term, trunc, _ = env.step(a)
        s2 = base.discretize(obs)
        target = r if term else r + GAMMA * np.max(q[s2])
        q[s, a] += ALPHA * (target - q[s, a])
        if term or trunc:
            obs, _ = env.reset()
            s2 = base.discretize(obs)
        s = s2
    return steps / (time.perf_counter() - t0)


def capframe_plain(steps: int, seed: int) -> float:
    task = NavigationTask(capabilities="fast+open")
    task.reset_index(seed=seed)
    learner = TabularQ(task.n_discrete_states, 9, TabularQParams(alpha=ALPHA, gamma=GAMMA))
    # count steps exactly: run episodes until the budget is spent
    counting = Counting(task, steps)
    t0 = time.perf_counter()
    try:
        pretrain_policy(counting, learner, PretrainParams(epsilon_start=EPS, epsilon_end=EPS),
                        10**9, random.Random(seed))
    except Done:
        pass
    return steps / (time.perf_counter() - t0)


def capframe_rlc(steps: int, seed: int, vision: bool = False,
                 recommended: bool = False) -> float:
    task = NavigationTask(capabilities="fast+open")
    task.reset_index(seed=seed)
    space = task.capability_space
    pols = [TabularQ(task.n_discrete_states, 9) for _ in range(4)]
    rngq = np.random.default_rng(seed)
    for p in pols:
        p.load_state_dict({"q": rngq.normal(size=(task.n_discrete_states, 9))})
    bank = PolicyBank(space, task.action_names, pols, pols[3].copy())
    learner = bank.initial_policy("random")
    params = AgentParams(epsilon=EPS, probe=0.0)
    if recommended:
        sources = [OutcomeEvidence(), PolicyEvidence(PolicyEvidenceParams(
            repeats="learned", variant="masked-combination", temperature=3.0))]
        model = JointCapabilityModel(space, space.independent_log_prior(0.8), change_rate=1e-4)
        session = Session.from_task(
            task, model, sources, bank=bank, rng=np.random.default_rng(seed), weights=[1, 0.05],
            simulator=lambda c: NavigationTask(capabilities=c), initial_policy=learner.copy())
        params = AgentParams(epsilon=EPS)
    else:
        sources = [PolicyEvidence()] + ([VisionEvidence()] if vision else [])
        session = Session.from_task(task, JointCapabilityModel(
            space, space.independent_log_prior(0.8)), sources, bank=bank,
            rng=np.random.default_rng(seed))
    counting = Counting(task, steps)
    t0 = time.perf_counter()
    try:
        run_online(counting, learner, session, bank, params, 10**9, random.Random(seed))
    except Done:
        pass
    return steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    rows = {"baseline (gym.make + numpy Q)": [], "capframe Q-learning": [],
            "capframe rlc (Q + estimation)": [], "capframe rlc, policy + vision": [],
            "capframe rlc, recommended estimator": []}
    for rep in range(args.repeats):  # interleaved, so drifts in machine load hit all alike
        rows["baseline (gym.make + numpy Q)"].append(baseline(args.steps, rep))
        rows["capframe Q-learning"].append(capframe_plain(args.steps, rep))
        rows["capframe rlc (Q + estimation)"].append(capframe_rlc(args.steps, rep))
        rows["capframe rlc, policy + vision"].append(capframe_rlc(args.steps, rep, True))
        rows["capframe rlc, recommended estimator"].append(
            capframe_rlc(args.steps, rep, recommended=True))
    base = np.median(rows["baseline (gym.make + numpy Q)"])
    out = {}
    for name, v in rows.items():
        med = float(np.median(v))
        out[name] = {"steps_per_s": round(med), "ratio_to_baseline": round(med / base, 2)}
        print(f"{name:<32} {med:>10,.0f} steps/s   x{med / base:5.2f}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
