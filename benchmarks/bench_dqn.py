"""DQN throughput while learning on the navigation task: capframe's DQN against
Stable-Baselines3's DQN, on the same task, network and parameters, in this one process.

* Stable-Baselines3: ``DQN("MlpPolicy", env)`` on ``gymnasium.make("capframe/Navigation-v0")``
  with an observation wrapper that gives it the same network input as capframe's learner
  (the task's ``state_features`` row of the observation's state index, 18 floats), so both
  train an 18-64-64-9 ReLU MLP. ``model.learn(total_timesteps=steps)``.
* capframe: :func:`capframe.agent.pretrain_policy` with the ``dqn`` learner on the task's
  fast path (``step_index``), stopped after exactly ``steps`` env steps.

Shared parameters: gamma 0.95, Adam lr 1e-3, batch 32, one gradient step every 4 env steps,
buffer 50 000, learning starts after 500 transitions, hard target update every 500 env
steps, Huber loss (delta 1), gradient norm clipped to 10, constant epsilon 0.1 (both take a
greedy action in 90 % of steps), person ``fast+open``, torch on CPU with one thread.
Both are timed in wall-clock and in this process's CPU time (``time.process_time``; both
run single-threaded, so CPU time is their cost with the noise of other processes on a shared
machine removed). Repeats are interleaved so that drifts in machine load hit both alike; the
ratio of medians is the result (never an absolute time: machines are shared and noisy).

Needs the ``bench`` extra: ``pip install -c constraints.txt -e '.[bench]'``.
Run: ``python benchmarks/bench_dqn.py [--steps N] [--repeats R]``
"""

from __future__ import annotations

import argparse
import json
import random
import time

import attrs
import gymnasium as gym
import numpy as np
import torch
from capframe_plugins.learners.dqn import DQN, DQNParams
from capframe_plugins.tasks.navigation import NavigationTask

import capframe  # noqa: F401  (registers the gymnasium id)
from capframe.agent import PretrainParams, pretrain_policy

from _budget import Counting, Done  # benchmarks/ is on sys.path when run as a script

PARAMS = DQNParams(gamma=0.95, lr=1e-3, hidden=(64, 64), batch_size=32, buffer_size=50_000,
                   learning_starts=500, train_freq=4, target_update=500, huber_delta=1.0,
                   max_grad_norm=10.0)
EPS = 0.1
PERSON = "fast+open"


class Features(gym.ObservationWrapper):
    """The observation's state index -> the task's feature row (capframe's network input)."""

    def __init__(self, env):
        super().__init__(env)
        self.table = env.unwrapped.state_features()
        self.observation_space = gym.spaces.Box(0.0, 1.0, (self.table.shape[1],), np.float32)

    def observation(self, obs):
        return self.table[self.env.unwrapped.discretize(obs)]


def sb3(steps: int, seed: int) -> float:
    from stable_baselines3 import DQN as SB3DQN

    env = Features(gym.make("capframe/Navigation-v0", capabilities=PERSON))
    p = PARAMS
    model = SB3DQN("MlpPolicy", env, learning_rate=p.lr, buffer_size=p.buffer_size,
                   learning_starts=p.learning_starts, batch_size=p.batch_size, tau=1.0,
                   gamma=p.gamma, train_freq=p.train_freq, gradient_steps=1,
                   target_update_interval=p.target_update, exploration_fraction=1.0,
                   exploration_initial_eps=EPS, exploration_final_eps=EPS,
                   max_grad_norm=p.max_grad_norm, policy_kwargs={"net_arch": list(p.hidden)},
                   device="cpu", seed=seed, verbose=0)
    t0, c0 = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=steps)
    return steps / (time.perf_counter() - t0), steps / (time.process_time() - c0)


def capframe_dqn(steps: int, seed: int) -> float:
    task = NavigationTask(capabilities=PERSON)
    task.reset_index(seed=seed)
    learner = DQN(task.n_discrete_states, 9, attrs.evolve(PARAMS, seed=seed),
                  task.state_features())
    counting = Counting(task, steps)
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        pretrain_policy(counting, learner, PretrainParams(epsilon_start=EPS, epsilon_end=EPS),
                        10**9, random.Random(seed))
    except Done:
        pass
    return steps / (time.perf_counter() - t0), steps / (time.process_time() - c0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    runs = {"Stable-Baselines3 DQN": sb3, "capframe dqn": capframe_dqn}
    rows: dict[str, list[tuple[float, float]]] = {name: [] for name in runs}
    for rep in range(args.repeats):  # interleaved
        for name, fn in runs.items():
            rows[name].append(fn(args.steps, rep))
        print(f"repeat {rep}: " + ", ".join(
            f"{k} {v[-1][0]:,.0f} steps/s wall, {v[-1][1]:,.0f} per CPU-s"
            for k, v in rows.items()), flush=True)
    base = {kind: float(np.median([r[j] for r in rows["Stable-Baselines3 DQN"]]))
            for j, kind in enumerate(("wall", "cpu"))}
    out = {}
    for name, v in rows.items():
        med = {kind: float(np.median([r[j] for r in v]))
               for j, kind in enumerate(("wall", "cpu"))}
        out[name] = {"steps_per_s_wall": round(med["wall"]),
                     "steps_per_cpu_s": round(med["cpu"]),
                     "ratio_wall": round(med["wall"] / base["wall"], 2),
                     "ratio_cpu": round(med["cpu"] / base["cpu"], 2),
                     "repeats_wall": [round(r[0]) for r in v],
                     "repeats_cpu": [round(r[1]) for r in v]}
        print(f"{name:<24} {med['wall']:>8,.0f} steps/s wall (x{out[name]['ratio_wall']:.2f})"
              f"  {med['cpu']:>8,.0f} steps per CPU-s (x{out[name]['ratio_cpu']:.2f})")
    print(json.dumps({"steps": args.steps, **out}))


if __name__ == "__main__":
    main()
