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
from capframe.trace import Trace


def optional_kernel(module: str, task):
    """What a task's ``compiled_steps()`` returns: ``module.compiled(task)``, or None where
    the module (which imports numba) cannot be imported."""
    import importlib

    try:
        kernel = importlib.import_module(module)
    except ImportError:
        return None
    return kernel.compiled(task)


def available(task) -> bool:
    """numba importable and a compiled path for ``task``."""
    if importlib.util.find_spec("numba") is None:
        return False
    return getattr(task, "compiled_steps", lambda: None)() is not None


def validity_table(task, n_states: int) -> np.ndarray:
    """``(n_states, n_actions)`` bool: the actions valid in each state index
    (``valid_actions``, None: all), every action where the task declares no validity."""
    n_actions = task.action_space.n
    table = np.ones((n_states, n_actions), np.bool_)
    if getattr(task, "has_action_validity", False):
        for s in range(n_states):
            valid = task.valid_actions(s)
            if valid is not None:
                table[s] = False
                table[s, list(valid)] = True
    return table


def validity_problem(task, name: str, numpy_only: bool = False) -> str | None:
    """Why the lock-step engine cannot model ``task``'s action validity (None: it can, or
    the task declares none). Only the compiled engine models it (not for ``numpy_only``, a
    learner only the numpy engine runs), for valid actions listed in ascending order (the
    order in which a probe weighs the masked ones)."""
    if not getattr(task, "has_action_validity", False):
        return None
    if numpy_only or not available(task):
        return (f"task {name!r} declares action validity, which only the compiled lock-step "
                "engine models (tabular-q, numba and the task's compiled_steps); the numpy "
                "one does not")
    for s in range(int(getattr(task, "n_discrete_states", 0) or 0)):
        valid = task.valid_actions(s)
        if valid is not None and list(valid) != sorted(valid):
            return (f"task {name!r}: valid_actions({s}) = {tuple(valid)!r} is not in "
                    "ascending order, which the compiled lock-step engine assumes")
    return None


_NO_OUTCOME = (0, 1, np.zeros(1, np.int64), np.zeros((1, 1)), np.zeros(0), np.zeros((1, 1)),
               np.zeros(1, np.bool_), np.zeros(0), np.zeros(0), 1.0, 0.5, 0.5, False, 1)
_NO_POLICY = (0, np.zeros((1, 1, 1)), np.zeros((1, 1, 1)), np.zeros((1, 1)), 1.0, 0.5)
"""The kernel's arguments for a source a config does not have (same types, never read)."""


def _session_tuple(cfg, template, bank, q0, n_states):
    """The sessions' constants, the outcome and policy tables, the informativeness."""
    from capframe.lockstep.estimator import BatchedSessions

    b = BatchedSessions(template, bank, 1, n_states, q0)
    kinds = [arrays.kernel_kind for arrays, _, _ in b.parts]  # "outcome" or "policy"
    args = {kind: arrays.kernel_args() for kind, (arrays, _, _) in zip(kinds, b.parts)}
    weights = np.array([1.0 if w is None else w for _, w, _ in b.parts])
    se = (b.l, bool(b.observe_all), float(b.d), float(b.h), np.asarray(b.stationary, float),
          b.bits, np.asarray(b.req, np.bool_), cfg.experiment.record_every, weights,
          np.array([r for _, _, r in b.parts], np.bool_),
          np.array([0 if k == "outcome" else 1 for k in kinds], np.int64),
          b.logp[0].copy(), b.marginals[0].copy(), b.enabled[0].copy(), int(b.estimate[0]))
    info = b.info if b.info is not None else np.ones(q0.shape)
    return se, args.get("outcome", _NO_OUTCOME), args.get("policy", _NO_POLICY), info


def _in_threads(calls, threads: int) -> list:
    """Run ``calls`` (``(fn, args)``; compiled kernels release the GIL) on at most
    ``threads`` daemon threads (a SIGTERM in the main thread ends the process without
    waiting for them), each thread taking the next call in order as it finishes one (give
    the longest first); their results in order, or the first exception, re-raised here."""
    import itertools
    import threading

    results, failed = [None] * len(calls), []
    order = itertools.count()  # next() on it is atomic under the GIL

    def work():
        for i in iter(order.__next__, None):
            if i >= len(calls) or failed:
                return
            fn, args = calls[i]
            try:
                results[i] = fn(*args)
            except Exception as exc:
                failed.append(exc)

    pool = [threading.Thread(target=work, daemon=True)
            for _ in range(max(1, min(threads, len(calls))))]
    for t in pool:
        t.start()
    for t in pool:
        t.join()
    if failed:
        raise failed[0]
    return results


def _run_slices(kernel, per_run, shared, outs, path, threads: int) -> None:
    """The runs split into ``threads`` slices, each run by the kernel in its own thread."""
    n = len(per_run[0])
    bounds = np.linspace(0, n, min(threads, n) + 1).astype(int)
    calls = []
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        args = (*[a[lo:hi] for a in per_run], *shared, *[a[lo:hi] for a in outs])
        calls.append((kernel.runner(args), (*args, path.reset, path.step)))
    _in_threads(calls, len(calls))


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
    tables = (path.ints, path.floats, validity_table(tasks[0], q0.shape[0]))
    shared = (q0, ag, tables, o, pol, se, np.ascontiguousarray(bank.tabular),
              np.ascontiguousarray(info, float))
    per_run = (kinds, states, env_mts, ag_mts)
    outs = (returns, rec_n, rec_m, n_rec, finals)
    _run_slices(kernel, per_run, shared, outs, path, threads)
    out: dict = {}
    for i, (trial, combo, agent) in enumerate(ident):
        est = []
        if agent > 0:
            k = n_rec[i]
            n_ev, updates = int(finals[i, 0]), int(finals[i, 1])
            final = bool(updates and rec_n[i, k - 1] != n_ev and updates % se[7])
            keep = np.r_[:k, rec_m.shape[1] - 1] if final else np.arange(k)
            steps = rec_n[i, keep]  # copies (fancy indexing): the large buffers can go
            if final:  # the final estimate, between records, kept in the last slot
                steps[-1] = n_ev
            est = Trace(steps, rec_m[i, keep])
        out.setdefault((trial, combo), {})[AGENTS[agent]] = (returns[i].tolist(), est)
    return out


def pretrain_compiled(cfg, jobs, make_task, make_learner, threads: int = 1) -> list:
    """:func:`capframe.experiment._pretrain_job` for every ``(cfg, combo, episodes)`` job,
    compiled, the policies on ``threads`` threads: ``[(combo, state_dict, counts)]``, the
    same tables and counts as the loop."""
    from capframe.lockstep import pretrain_kernel as kernel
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
        args = (st, path.ints, path.floats, validity_table(task, q.shape[0]),
                state_of(task._rng),
                state_of(seeding.python_rng(cfg.seed, seeding.PRETRAIN, slot, 1)), q,
                np.zeros(q.shape[0], np.int64),
                (float(episodes), p.epsilon_start, p.epsilon_end, learner.alpha,
                 learner.gamma))
        todo.append((combo, learner, args, kernel.pretrainer(args), path))
    found = _in_threads([(fn, (*args, path.reset, path.step)) for _, _, args, fn, path in todo],
                        threads)
    out = []
    for i, (combo, learner, args, _, _) in enumerate(todo):
        keys, rewards, n_seen = found[i]  # in the order first seen, as the loop's dict
        out.append((combo, {"q": args[6], "visits": args[7]},
                    OutcomeCounts.from_rows(n, keys, rewards, n_seen)))
    return out


def greedy_compiled(cfg, make_task, tables, combos, episodes: int, seed_of,
                    threads: int = 1) -> np.ndarray:
    """:func:`capframe.agent.greedy_return` of every tabular policy (``tables``, ``(P,
    states, actions)``) with every person in ``combos``, compiled: ``(P, len(combos))``
    mean greedy returns, the loop's sums. ``seed_of(c)``: the evaluation seed of person
    ``c``."""
    from capframe.lockstep import pretrain_kernel as kernel
    from capframe.lockstep.mt import state_of

    persons = []
    for c in combos:
        task = make_task(cfg, capabilities=c)
        task._seed(seed_of(c))  # what reset_index(seed=) draws from
        persons.append((task, state_of(task._rng)))
    path = persons[0][0].compiled_steps()
    qs = np.ascontiguousarray(tables, dtype=np.float64)
    pairs = [(p, j) for p in range(len(qs)) for j in range(len(combos))]
    policy = np.array([p for p, _ in pairs], np.int64)
    states = np.stack([path.initial_state(combos[j]) for _, j in pairs])
    mts = np.stack([persons[j][1] for _, j in pairs])
    totals = np.zeros(len(pairs))
    valid = validity_table(persons[0][0], qs.shape[1])
    bounds = np.linspace(0, len(pairs), min(threads, len(pairs)) + 1).astype(int)
    calls = []
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        args = (policy[lo:hi], states[lo:hi], mts[lo:hi], qs, path.ints, path.floats, valid,
                int(episodes), totals[lo:hi])
        calls.append((kernel.evaluator(args), (*args, path.reset, path.step)))
    _in_threads(calls, len(calls))
    return totals.reshape(len(qs), len(combos)) / episodes
