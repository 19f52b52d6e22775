"""The lock-step engine inside ``capframe run``: which configs it covers, and the worker
job that runs a chunk of trials and writes their parts."""

from __future__ import annotations

from capframe.errors import ConfigError
from capframe.rundir import job_tables, write_part
from capframe.workers import map_jobs, uninterrupted

AUTO_RUNS = 96
"""``engine = "auto"`` takes a lock-step engine from this many runs (trials x persons x
agents) on: below it the loop engine is faster (benchmarks/bench_lockstep.py: a numpy
lock-step iteration costs about the same for 10 runs as for 400, and the compiled engine
pays seconds to load). A fixed number, so that the engine never depends on the workers."""

AUTO_PRETRAIN_EPISODES = 10_000
"""Pre-training episodes (all policies together) from which a tabular-q pre-training runs
compiled (the same bank as the loop; unless ``engine = "loop"``): below it, loading numba
costs more than it saves."""

CHUNK_RUNS = 1200
"""Runs stepped together at most; a larger experiment is split into chunks of this size
(each chunk's arrays: about 0.2 MB a run on navigation)."""

_POLICY_COVERED = {("every", "paper"), ("learned", "paper"), ("learned", "masked-combination")}


def engine_problems(cfg, task) -> list[str]:
    """Why the lock-step engine cannot run ``cfg`` (empty: it can). ``task``: an instance
    of the config's task with a fixed person."""
    problems = []
    dqn = cfg.learner.name == "dqn"
    if cfg.learner.name != "tabular-q":
        problems += dqn_problems(cfg, task) if dqn else [
            f"learner {cfg.learner.name!r}: the lock-step engine runs tabular-q and dqn"]
    from capframe.lockstep.compiled import available, validity_problem

    try:
        path = task.vector_steps([task.combination])
        if path is None and (dqn or not available(task)):  # dqn: numpy only
            problems.append(f"task {cfg.task.name!r} has no lock-step path (vector_steps, "
                            "or compiled_steps with numba installed; docs/plugins.md)")
    except Exception as exc:  # a plugin's path that fails is the loop engine's business
        problems.append(f"task {cfg.task.name!r}: its lock-step path raised "
                        f"{type(exc).__name__}: {exc}")
    validity = validity_problem(task, cfg.task.name, numpy_only=dqn)  # compiled: models it
    if validity:
        problems.append(validity)
    problems += _evidence_problems(cfg)
    from capframe.bank import bank_combinations

    if bank_combinations(cfg.pretrain.combinations, task.capability_space,
                         task.requirement_matrix) is not None:
        problems.append("a designed bank (pretrain.combinations): the lock-step engine reads a "
                        "policy per combination")
    if any(ev.enabled and ev.name == "outcome" and ev.params.tables == "pattern"
           for ev in cfg.evidence):
        problems.append("evidence 'outcome' with tables = \"pattern\" is not in the lock-step "
                        "engine")
    if cfg.capability_model.name != "joint" or cfg.capability_model.params.forgetting:
        problems.append("capability model: the lock-step engine has the joint model "
                        "without forgetting")
    if task.capability_space.k > 10:
        problems.append(f"{task.capability_space.k} capabilities: the lock-step engine "
                        "holds each run's 2**k posterior and stops at k = 10")
    if cfg.agent.evidence_min_visits:
        problems.append("agent.evidence_min_visits > 0 is not in the lock-step engine")
    if cfg.person.changes:
        problems.append("[person] changes are not in the lock-step engine")
    if cfg.experiment.record_contributions:
        problems.append("experiment.record_contributions is not in the lock-step engine")
    return problems


def _evidence_problems(cfg) -> list[str]:
    """What of the config's evidence sources the lock-step engine lacks."""
    problems = []
    for ev in cfg.evidence:
        if not ev.enabled:
            continue
        p = ev.params
        if ev.name == "policy":
            if getattr(p, "combinations", "all") != "all":
                problems.append(f"evidence 'policy' with combinations = {p.combinations!r}: "
                                "the lock-step engine scores every combination's policy")
            elif (p.repeats, p.variant) not in _POLICY_COVERED or p.min_state_visits:
                problems.append(
                    f"evidence 'policy' with repeats = {p.repeats!r}, variant = "
                    f"{p.variant!r}, min_state_visits = {p.min_state_visits}: covered are "
                    "repeats every with variant paper, and repeats learned with variant "
                    "paper or masked-combination, min_state_visits 0")
        elif ev.name != "outcome":
            problems.append(f"evidence {ev.name!r}: the lock-step engine has the outcome "
                            "and policy sources only")
    return problems


def dqn_problems(cfg, task) -> list[str]:
    """What of a ``dqn`` config the lock-step DQN (:mod:`capframe.lockstep.dqn`) lacks."""
    import torch

    from capframe.lockstep.dqn import MAX_ACTIONS, TABLE_LIMIT

    p, out = cfg.learner.params, []
    if p.ensemble > 1:
        out.append("learner 'dqn' with ensemble > 1: the lock-step engine runs one network "
                   "per policy")
    if p.device == "cuda" or (p.device == "auto" and torch.cuda.is_available()):
        out.append(f"learner.device = {p.device!r}: the lock-step DQN runs on the CPU")
    if task.action_space.n > MAX_ACTIONS:
        out.append(f"{task.action_space.n} actions: the lock-step DQN holds at most "
                   f"{MAX_ACTIONS}")
    if getattr(task, "n_discrete_states", 0) > TABLE_LIMIT:
        out.append(f"{task.n_discrete_states} states: the lock-step DQN reads the bank's "
                   f"values of every state and stops at {TABLE_LIMIT}")
    return out


def choose_engine(cfg, task, n_runs: int, log) -> str:
    """``"loop"``, ``"lockstep"`` (numpy) or ``"compiled"`` (numba, where installed and the
    task has a compiled path): ``engine = "lockstep"`` on a config it does not cover is a
    ConfigError listing why; ``"auto"`` takes lock-step from :data:`AUTO_RUNS` runs on, and
    says which engine it took and why in one line. Never depends on the workers."""
    from capframe.lockstep.compiled import available

    engine = cfg.experiment.engine
    if engine == "loop":
        return "loop"
    problems = engine_problems(cfg, task)
    if engine == "lockstep":
        if problems:
            raise ConfigError("experiment.engine = \"lockstep\" does not cover this config:\n"
                              + "\n".join(f"  - {p}" for p in problems)
                              + "\n(use engine = \"auto\" or \"loop\")")
    elif problems:
        log(f"engine: loop ({problems[0]})")
        return "loop"
    elif n_runs < AUTO_RUNS:
        log(f"engine: loop ({n_runs} runs; lock-step pays from {AUTO_RUNS})")
        return "loop"
    kind = "compiled" if available(task) and cfg.learner.name == "tabular-q" else "lockstep"
    log(f"engine: {'compiled lock-step' if kind == 'compiled' else 'lock-step'} "
        f"({n_runs} runs together)")
    return kind


def chunks(jobs: list, n_agents: int, workers: int) -> list[list]:
    """The jobs in chunks of at most :data:`CHUNK_RUNS` runs, no more chunks than needed
    to give each of ``workers`` at least ``AUTO_RUNS / 2`` runs."""
    if not jobs:  # a resumed run with every trial done
        return []
    per = max(1, CHUNK_RUNS // n_agents)
    fill = max(1, min(workers, len(jobs) * n_agents * 2 // AUTO_RUNS))
    size = min(per, -(-len(jobs) // fill))
    return [jobs[i:i + size] for i in range(0, len(jobs), size)]


def lockstep_job(chunk, worker: dict, kind: str = "lockstep", threads: int = 1):
    """Run one chunk of ``(trial, combo, part)`` jobs in lock-step (``kind``: numpy or
    ``compiled``) and write each job's part: ``[(trial, combo, results, None)]`` as the
    loop engine's jobs return."""
    from capframe import experiment as ex
    from capframe.lockstep.compiled import run_compiled
    from capframe.lockstep.engine import run_lockstep

    cfg, bank = worker["cfg"], worker["bank"]
    todo = [(t, c) for t, c, _ in chunk]
    if kind == "compiled":
        results = run_compiled(cfg, bank, todo, ex.make_person, ex.make_session, threads)
    else:
        results = run_lockstep(cfg, bank, todo, ex.make_person, ex.make_session)
    space = bank.space
    parts = [(trial, combo, part, space.combination_name(combo), results[(trial, combo)])
             for trial, combo, part in chunk]
    # formatting the CSVs is Python's repr of every float: on threads > 1 processes
    groups = [parts[i::threads] for i in range(threads)] if threads > 1 else [parts]
    for _ in map_jobs(_write_parts, [(worker["ident"], space.names, g) for g in groups if g],
                      threads):
        pass
    return [(trial, combo, res, None) for trial, combo, _, _, res in parts]


def _write_parts(job) -> None:
    """Format and write the parts of finished jobs: ``(ident, capability names, [(trial,
    combo, part path, combination name, results)])``."""
    ident, names, parts = job
    for trial, combo, part, cname, res in parts:
        tables = job_tables(res, trial, cname, names)
        with uninterrupted():
            write_part(part, {**ident, "trial": trial, "combination": combo}, tables)
