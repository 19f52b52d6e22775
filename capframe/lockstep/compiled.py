"""The compiled lock-step engine: :mod:`capframe.lockstep.kernel` driven from Python.

Used (``engine = "lockstep"`` or ``"auto"``) when numba is installed and the task offers
``compiled_steps()``; it runs exactly the runs :mod:`capframe.lockstep.engine` runs, each on
its own thread slot, with no per-step Python.
"""

from __future__ import annotations

import importlib.util

import numpy as np

from capframe import seeding
from capframe.agent import AGENTS


def available(task) -> bool:
    """numba importable and a compiled path for ``task``."""
    if importlib.util.find_spec("numba") is None:
        return False
    return getattr(task, "compiled_steps", lambda: None)() is not None


def _outcome_tuple(part):
    if part is None:
        z = np.zeros(0)
        return (0, 1, np.zeros(1, np.int64), np.zeros((1, 1)), z, np.zeros((1, 1)),
                np.zeros(1, np.bool_), z, z, 1.0, 0.5, 0.5, False, 1)
    kind = {"model": 0, "state": 1, "state-reward": 2}[part.kind]
    return (kind, part.n_codes, part.codes, part.counts, part.pools, part.totals, part.has,
            part.novel_pool, part.rewards, part.alpha, part.lapse, part.keep,
            bool(part.adapt), part.n_actions)


def _policy_tuple(part, n_comb):
    if part is None:
        z = np.zeros((1, 1, 1))
        return (0, z, z, np.zeros((1, 1)), 1.0, 0.5)
    mode = 0 if part.repeats == "every" else (2 if part.variant == "masked-combination" else 1)
    table = part.table if mode == 0 else np.zeros((1, 1, 1))
    return (mode, np.ascontiguousarray(table), np.ascontiguousarray(part.q),
            np.ascontiguousarray(part.q0), float(part.p.temperature), float(part.p.mixture))


def _session_tuple(cfg, template, bank, q0, n_states):
    """The sessions' constants, the outcome and policy tables, the informativeness."""
    from capframe.lockstep.estimator import BatchedSessions

    b = BatchedSessions(template, bank, 1, n_states, q0)
    names = [type(arrays).__name__ for arrays, _, _ in b.parts]
    outcome = next((a for a, _, _ in b.parts if type(a).__name__ == "OutcomeArrays"), None)
    policy = next((a for a, _, _ in b.parts if type(a).__name__ == "PolicyArrays"), None)
    weights = np.array([1.0 if w is None else w for _, w, _ in b.parts])
    se = (b.l, bool(b.observe_all), float(b.d), float(b.h), np.asarray(b.stationary, float),
          b.bits, np.asarray(b.req, np.bool_), cfg.experiment.record_every, weights,
          np.array([r for _, _, r in b.parts], np.bool_),
          np.array([0 if n == "OutcomeArrays" else 1 for n in names], np.int64),
          b.logp[0].copy(), b.marginals[0].copy(), b.enabled[0].copy(), int(b.estimate[0]))
    info = b.info if b.info is not None else np.ones(q0.shape)
    return se, _outcome_tuple(outcome), _policy_tuple(policy, b.n_comb), info


def _in_threads(kernel, per_run, shared, outs, path, threads: int) -> None:
    """The runs split over ``threads`` (the kernel releases the GIL), each its own slice."""
    import threading

    n = len(per_run[0])
    bounds = np.linspace(0, n, min(threads, n) + 1).astype(int)
    jobs, failed = [], []

    def guarded(fn, *args):
        try:
            fn(*args)
        except Exception as exc:  # re-raised in the caller's thread below
            failed.append(exc)

    for lo, hi in zip(bounds[:-1], bounds[1:]):
        run = [a[lo:hi] for a in per_run]
        mine = [a[lo:hi] for a in outs]
        args = (*run[:4], *shared, *mine)
        fn = kernel.runner(args)
        # daemon: a SIGTERM in the main thread ends the process without waiting for them
        jobs.append(threading.Thread(target=guarded, args=(fn, *args, path.reset, path.step),
                                     daemon=True))
    for t in jobs:
        t.start()
    for t in jobs:
        t.join()
    if failed:
        raise failed[0]


def run_compiled(cfg, bank, jobs, make_person, make_session, threads: int = 1) -> dict:
    """As :func:`capframe.lockstep.engine.run_lockstep`, compiled, on ``threads``
    threads."""
    from capframe.lockstep import kernel
    from capframe.lockstep.mt import state_of

    agents = [AGENTS.index(a) for a in cfg.experiment.agents]
    ident = [(t, c, a) for t, c in jobs for a in agents]
    persons: dict = {}  # one task per person, seeded per run as run_job seeds its own
    env_mts = np.empty((len(ident), 625), np.uint32)
    for i, (trial, combo, _) in enumerate(ident):
        task = persons.get(combo)
        if task is None:
            task = persons[combo] = make_person(cfg, combo)
        task.reset_index(seed=seeding.int_seed(cfg.seed, seeding.ENVIRONMENT, trial, combo))
        env_mts[i] = state_of(task._rng)
    tasks = [persons[c] for _, c, _ in ident]
    path = tasks[0].compiled_steps()
    ag_mts = np.stack([state_of(seeding.python_rng(cfg.seed, seeding.AGENT, t, c, a))
                       for t, c, a in ident])
    states = np.stack([path.initial_state(c) for _, c, _ in ident])
    learner = bank.initial_policy(cfg.experiment.init)
    q0 = np.ascontiguousarray(learner.table)
    first = next((i for i, (_, _, a) in enumerate(ident) if a > 0), 0)
    se, o, pol, info = _session_tuple(
        cfg, make_session(cfg, tasks[first], bank, initial_policy=learner.copy()), bank, q0,
        q0.shape[0])
    p = cfg.agent
    ag = (p.epsilon, -1.0 if p.epsilon_final is None else p.epsilon_final,
          float(max(1, p.epsilon_decay_episodes)), p.probe, float(p.probe_decay), p.advice,
          float(p.advice_decay), learner.alpha, learner.gamma)
    n, episodes = len(ident), cfg.experiment.episodes
    most = episodes * path.max_steps // (se[0] * se[7]) + 2
    returns = np.zeros((n, episodes))
    rec_n = np.zeros((n, most + 1), np.int64)
    rec_m = np.zeros((n, most + 1, se[5].shape[1]))
    rec_m[:, 0] = se[12]
    n_rec = np.ones(n, np.int64)
    finals = np.zeros((n, 2), np.int64)
    kinds = np.array([a for _, _, a in ident], np.int64)
    shared = (q0, ag, (path.ints, path.floats), o, pol, se,
              np.ascontiguousarray(bank.tabular), np.ascontiguousarray(info, float))
    per_run = (kinds, states, env_mts, ag_mts)
    outs = (returns, rec_n, rec_m, n_rec, finals)
    _in_threads(kernel, per_run, shared, outs, path, threads)
    out: dict = {}
    for i, (trial, combo, agent) in enumerate(ident):
        est = []
        if agent > 0:
            k = n_rec[i]
            est = list(zip(rec_n[i, :k].tolist(), map(tuple, rec_m[i, :k].tolist())))
            n_ev, updates = int(finals[i, 0]), int(finals[i, 1])
            if updates and est[-1][0] != n_ev and updates % se[7]:
                est.append((n_ev, tuple(rec_m[i, -1].tolist())))
        out.setdefault((trial, combo), {})[AGENTS[agent]] = (returns[i].tolist(), est)
    return out


def pretrain_compiled(cfg, jobs, make_task, make_learner, threads: int = 1) -> list:
    """:func:`capframe.experiment._pretrain_job` for every ``(cfg, combo, episodes)`` job,
    compiled, the policies on ``threads`` threads: ``[(combo, state_dict, counts)]``, the
    same tables and counts as the loop."""
    import threading

    from capframe.lockstep import kernel
    from capframe.lockstep.mt import state_of
    from capframe.outcomes import OutcomeCounts

    p = cfg.pretrain
    n = make_task(cfg).capability_space.n_combinations
    todo = []
    for _, combo, episodes in jobs:
        task = make_task(cfg, capabilities=combo)
        slot = n if combo is None else combo
        task.reset_index(seed=seeding.int_seed(cfg.seed, seeding.PRETRAIN, slot, 0))
        path = task.compiled_steps()
        st = path.initial_state(combo)
        if combo is None:
            st[0] = task.combination  # the person of the seeded reset
        learner = make_learner(cfg, task)
        q = np.ascontiguousarray(learner.table)
        args = (st, path.ints, path.floats, state_of(task._rng),
                state_of(seeding.python_rng(cfg.seed, seeding.PRETRAIN, slot, 1)), q,
                np.zeros(q.shape[0], np.int64),
                (float(episodes), p.epsilon_start, p.epsilon_end, learner.alpha,
                 learner.gamma))
        todo.append((combo, learner, args, kernel.pretrainer(args), path))
    found: dict = {}

    def work(i, fn, args, path):
        found[i] = fn(*args, path.reset, path.step)

    workers = [threading.Thread(target=work, args=(i, fn, args, path), daemon=True)
               for i, (_, _, args, fn, path) in enumerate(todo)]
    for i in range(0, len(workers), max(1, threads)):
        batch = workers[i:i + max(1, threads)]
        for w in batch:
            w.start()
        for w in batch:
            w.join()
    out = []
    for i, (combo, learner, args, _, _) in enumerate(todo):
        keys, rewards, n_seen = found[i]
        counts = OutcomeCounts(n)
        counts.counts = {(c, s, a, s2, r, bool(t)): k for (c, s, a, s2, t), r, k in
                         zip(keys.tolist(), rewards.tolist(), n_seen.tolist())}
        out.append((combo, {"q": args[5], "visits": args[6]}, counts))
    return out
