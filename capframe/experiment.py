"""Experiments: pre-training, then trials x combinations x agents, in parallel processes.

Every job (one trial of one combination, all agents) derives its random streams from the
root seed and its own indices (:mod:`capframe.seeding`), so results are identical for any
number of workers. Each finished job is written atomically to ``DIR/parts/``; ``resume``
skips the jobs already there, so an interrupted run loses no finished trial.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any

import attrs
import numpy as np

from capframe import seeding
from capframe.agent import AGENTS, pretrain_policy, run_online
from capframe.bank import PolicyBank, bank_combinations
from capframe.checkpoint import sha256_file
from capframe.config import ExperimentConfig, effective_config
from capframe.outcomes import OutcomeCounts, RecordingTask
from capframe.progress import Plain, Quiet
from capframe.lockstep.compiled import available as compiled_available
from capframe.lockstep.compiled import greedy_compiled, pretrain_compiled
from capframe.lockstep.run import AUTO_PRETRAIN_EPISODES, choose_engine, chunks, lockstep_job
from capframe.rundir import (CONTRIBUTIONS_HEADER, DEFAULT_BANK, ESTIMATES_HEADER,
                             RETURNS_HEADER, MergedCsv, PartExpectation, RunDir, csv_bytes,
                             job_tables, read_part, write_part)
from capframe.session import Session
from capframe.sizing import check_size, run_size
from capframe.trace import Trace
from capframe.workers import map_jobs, stop_on_signals, uninterrupted


# ------------------------------------------------------------------------------------------
# building components
# ------------------------------------------------------------------------------------------


def make_task(cfg: ExperimentConfig, capabilities=None):
    return cfg.task.spec.factory(cfg.task.params, capabilities=capabilities)


def make_person(cfg: ExperimentConfig, capabilities):
    """The online person's task: ``[task]`` with ``[person.task]`` over it (the simulator's
    parameters when there is none)."""
    params = cfg.person.task_params if cfg.person.task_params is not None else cfg.task.params
    return cfg.task.spec.factory(params, capabilities=capabilities)


def make_session(cfg: ExperimentConfig, task, bank, *, rng=None,
                 record_contributions: bool = False, initial_policy=None) -> Session:
    """The estimator of ``cfg`` for one online run with ``task``: the capability model at
    the prior, the enabled evidence sources bound to the task, the bank and the simulator
    (pre-training's task, for sources that model each combination's person)."""
    space = task.capability_space
    a = cfg.agent
    if getattr(cfg.capability_model.params, "factored", False):  # never 2**k numbers
        prior = {"prior": a.prior}
    else:
        prior = {"log_prior": space.independent_log_prior(a.prior)}
    model = cfg.capability_model.spec.factory(cfg.capability_model.params, space=space, **prior)
    used = [c for c in cfg.evidence if c.enabled]
    return Session.from_task(
        task, model, [c.spec.factory(c.params) for c in used], bank=bank,
        threshold=a.threshold, batch_length=a.batch_length, weights=[c.weight for c in used],
        rng=rng, record_contributions=record_contributions,
        simulator=lambda c: make_task(cfg, capabilities=c),
        initial_policy=initial_policy if initial_policy is not None
        else bank.initial_policy(cfg.experiment.init))


def make_learner(cfg: ExperimentConfig, task):
    return cfg.learner.spec.factory(cfg.learner.params, task=task)


def combinations(cfg: ExperimentConfig, space) -> list[int]:
    """The online persons: those named, ``experiment.persons`` sampled ones (each
    capability present with probability 1/2, distinct, in increasing order; drawn from the
    seed alone), or all ``2**k``."""
    names = cfg.experiment.combinations
    if not names and cfg.experiment.persons:
        return list(seeding.sampled_persons(space.k, cfg.experiment.persons, cfg.seed))
    if not names:
        return list(range(space.n_combinations))
    return [space.combination_index(n) for n in names]


def bank_meta(cfg: ExperimentConfig) -> dict[str, Any]:
    """What a bank must match to be used by ``cfg``: the task and its parameters, and the
    learner with its parameters (pre-training uses the config's learner; a bank trained with
    another gamma has Q-values on another scale, which changes the policy likelihood)."""
    return {"task": cfg.task.name, "task_params": attrs.asdict(cfg.task.params),
            "learner_name": cfg.learner.name,
            "learner_params": attrs.asdict(cfg.learner.params)}


# ------------------------------------------------------------------------------------------
# pre-training
# ------------------------------------------------------------------------------------------


def _pretrain_job(args):
    cfg, combo, episodes = args
    task = make_task(cfg, capabilities=combo)
    slot = cfg.task.spec.factory(cfg.task.params).capability_space.n_combinations if combo is None else combo
    task.reset_index(seed=seeding.int_seed(cfg.seed, seeding.PRETRAIN, slot, 0))
    learner = make_learner(cfg, task)
    rng = seeding.python_rng(cfg.seed, seeding.PRETRAIN, slot, 1)
    counts = OutcomeCounts(task.capability_space.n_combinations)
    pretrain_policy(RecordingTask(task, counts), learner, cfg.pretrain, episodes, rng)
    return combo, learner.state_dict(), counts


def pretrain(cfg: ExperimentConfig, workers: int | None = None, progress=None) -> PolicyBank:
    """One policy per combination plus the random-capability one (paper §V-B), or the
    learner's own kind of bank when it has one (the ``capframe_policy_bank`` hook).
    ``progress`` (:mod:`capframe.progress`) counts the policies as they finish."""
    progress = progress or Quiet()
    if cfg.learner.bank is not None:
        return cfg.learner.bank.pretrain(cfg, workers)
    probe = make_task(cfg)
    space = probe.capability_space
    n = space.n_combinations
    p = cfg.pretrain
    designed = bank_combinations(p.combinations, space, probe.requirement_matrix)
    combos = list(range(n)) if designed is None else designed
    rand_eps = p.random_episodes or p.episodes * len(combos)
    jobs = [(cfg, c, p.episodes) for c in combos] + [(cfg, None, rand_eps)]
    jobs.sort(key=lambda j: -j[2])  # longest first
    progress.phase("pre-training", len(jobs))
    threads = 0  # compiled pre-training and evaluation: on this many threads
    if cfg.experiment.engine != "loop" and cfg.learner.name == "tabular-q" and \
            sum(j[2] for j in jobs) >= AUTO_PRETRAIN_EPISODES and compiled_available(probe):
        threads = workers or os.cpu_count() or 1
        done = pretrain_compiled(cfg, jobs, make_task, make_learner, threads)
        progress.advance(len(jobs))
    else:
        done = []
        for d in map_jobs(_pretrain_job, jobs, workers or os.cpu_count() or 1):
            done.append(d)
            progress.advance()
    results = {combo: state for combo, state, _ in done}
    # what every simulated person did, whichever policy acted
    outcomes = OutcomeCounts.merged(n, [counts for _, _, counts in sorted(
        done, key=lambda d: n if d[0] is None else d[0])])

    def learner_from(state):
        lr = make_learner(cfg, probe)
        lr.load_state_dict(state)
        return lr

    policies = [learner_from(results[c]) for c in combos]
    random_policy = learner_from(results[None])
    meta = bank_meta(cfg)
    meta.update(pretrain=attrs.asdict(p), seed=cfg.seed,
                greedy_returns=bank_quality(cfg, space, policies, random_policy, combos=combos,
                                             threads=threads))
    return PolicyBank(space, probe.action_names, policies, random_policy, meta, outcomes,
                      designed)


def bank_quality(cfg: ExperimentConfig, space, policies, random_policy, episodes: int = 100,
                 combos: list[int] | None = None, threads: int = 0
                 ) -> dict[str, dict[str, float]]:
    """Mean greedy return of every pre-trained policy with every person it was trained
    for (rows: the policy, columns: the person; ``combos``: a designed bank's), on seeded
    evaluation episodes. Policy ``c`` should do best with person ``c``: Eq. 4 assumes
    ``pi*(. | s, c)`` is optimal for ``c``. ``threads > 0``: compiled on that many threads
    (tabular policies and a task with a compiled path; the same numbers as the loop)."""
    from capframe.agent import greedy_return

    combos = list(range(space.n_combinations)) if combos is None else combos
    named = [(space.combination_name(c), pol) for c, pol in zip(combos, policies)]
    named.append(("random", random_policy))

    def seed_of(c):
        return seeding.int_seed(cfg.seed, seeding.PRETRAIN, space.n_combinations + 1, c)

    if threads > 0 and all(hasattr(pol, "table") for _, pol in named):
        means = greedy_compiled(cfg, make_task, np.stack([pol.table for _, pol in named]),
                                combos, episodes, seed_of, threads).tolist()
    else:
        means = [[greedy_return(make_task(cfg, capabilities=c), pol, episodes, seed=seed_of(c))
                  for c in combos] for _, pol in named]
    return {name: {space.combination_name(c): round(m, 2) for c, m in zip(combos, row)}
            for (name, _), row in zip(named, means)}


def load_bank(cfg: ExperimentConfig, path: str | Path) -> PolicyBank:
    if cfg.learner.bank is not None:
        return cfg.learner.bank.load(cfg, path)
    probe = make_task(cfg)
    return PolicyBank.load(path, probe.capability_space, probe.action_names,
                           lambda: make_learner(cfg, probe), expected_meta=bank_meta(cfg),
                           combinations=bank_combinations(cfg.pretrain.combinations,
                                                          probe.capability_space,
                                                          probe.requirement_matrix))


# ------------------------------------------------------------------------------------------
# online trials
# ------------------------------------------------------------------------------------------

_WORKER: dict[str, Any] = {}


def _init_worker(cfg, bank_path, ident):
    _WORKER.update(cfg=cfg, bank=load_bank(cfg, bank_path), ident=ident)


def run_job(cfg: ExperimentConfig, bank: PolicyBank, trial: int, combo: int,
            contributions: dict[str, list[tuple]] | None = None
            ) -> dict[str, tuple[list[float], list[tuple[int, tuple[float, ...]]]]]:
    """All agents on one trial of one combination: agent -> (returns, estimates). With a
    ``contributions`` dict, each rlc agent's per-source contributions are recorded into it
    as ``agent -> [(step, source, capability, before, alone, after)]``."""
    space = bank.space
    results = {}
    schedule = cfg.person.schedule(space, combo)
    for agent in cfg.experiment.agents:
        agent_idx = AGENTS.index(agent)
        task = make_person(cfg, combo)
        # the same person and world stream for every agent (common random numbers)
        task.reset_index(seed=seeding.int_seed(cfg.seed, seeding.ENVIRONMENT, trial, combo))
        learner = bank.initial_policy(cfg.experiment.init)
        rng = seeding.python_rng(cfg.seed, seeding.AGENT, trial, combo, agent_idx)
        session = None
        if agent != "rl":
            session = make_session(
                cfg, task, bank,
                rng=seeding.numpy_rng(cfg.seed, seeding.EVIDENCE, trial, combo, agent_idx),
                record_contributions=contributions is not None, initial_policy=learner.copy())
        res = run_online(task, learner, session, bank, cfg.agent, cfg.experiment.episodes, rng,
                         guided=agent == "rlc-kexp", record_every=cfg.experiment.record_every,
                         changes=schedule)
        results[agent] = (res.returns, res.estimates)
        if contributions is not None and session is not None:
            contributions[agent] = _contribution_rows(session, space, cfg.experiment.record_every)
    return results


def _contribution_rows(session: Session, space, every: int) -> list[tuple]:
    """The updates estimates.csv records (every ``every``-th, 1-based), per capability."""
    per_update = max(1, len(session.sources))
    return [(c["step"], c["source"], name, float(c["before"][j]), float(c["alone"][j]),
             float(c["after"][j]))
            for i, c in enumerate(session.contributions)
            if (i // per_update + 1) % every == 0 for j, name in enumerate(space.names)]


def _results_of(tables: dict, names) -> tuple[dict, list | None]:
    """A verified part's rows back into :func:`run_job`'s shape (for ``--resume``)."""
    results: dict = {}
    for agent, _trial, _combo, _ep, g in tables["returns"]:
        results.setdefault(agent, ([], []))[0].append(float(g))
    index = {n: j for j, n in enumerate(names)}
    cells: dict = {}
    for agent, _trial, _combo, step, cap, p in tables["estimates"]:
        cells.setdefault((agent, int(step)), [0.0] * len(names))[index[cap]] = float(p)
    for (agent, step), marg in cells.items():
        results.setdefault(agent, ([], []))[1].append((step, marg))
    return {agent: (ret, Trace.of(est) if est else est)
            for agent, (ret, est) in results.items()}, tables.get("contributions")


def _trial_job(args):
    trial, combo, part = args
    cfg, bank = _WORKER["cfg"], _WORKER["bank"]
    contributions = {} if cfg.experiment.record_contributions else None
    results = run_job(cfg, bank, trial, combo, contributions)
    cname = bank.space.combination_name(combo)
    tables = job_tables(results, trial, cname, bank.space.names)
    contribution_rows = None
    if contributions is not None:
        contribution_rows = [(agent, trial, cname, *r) for agent, rs in contributions.items()
                             for r in rs]
        tables["contributions"] = contribution_rows
    with uninterrupted():  # a stop waits the milliseconds until the part is whole
        write_part(part, {**_WORKER["ident"], "trial": trial, "combination": combo}, tables)
    return trial, combo, results, contribution_rows


def config_digest(cfg: ExperimentConfig) -> str:
    """SHA-256 of the effective config (:func:`capframe.config.effective_config`)."""
    return hashlib.sha256(json.dumps(effective_config(cfg), sort_keys=True,
                                     default=str).encode()).hexdigest()


# ------------------------------------------------------------------------------------------
# one experiment, in steps
# ------------------------------------------------------------------------------------------


def run_experiment(cfg: ExperimentConfig, out: str | Path, *, workers: int | None = None,
                   resume: bool = False, bank_path: str | Path | None = None,
                   plots: bool = True, force: bool = False, allow_large: bool = False,
                   log=print, progress=None, only_trials=None) -> dict[str, Any] | None:
    """Pre-train (or load the bank), run every job, write CSVs, manifest, summary and plots.
    The output folder is locked for the whole run; SIGTERM and SIGINT stop the workers and
    raise :class:`capframe.workers.Interrupted`, leaving only complete parts. ``progress``
    (:mod:`capframe.progress`; default: plain lines through ``log``) follows the jobs.
    ``only_trials``: run only these trials' jobs and stop with their parts written (None
    returned; a sweep's task), for a later ``resume`` that finds them to assemble."""
    t_start = time.perf_counter()
    progress = progress or Plain(write=log)
    workers = workers if workers is not None else cfg.experiment.workers
    workers = workers or os.cpu_count() or 1  # 0: one per CPU, everywhere
    space = make_task(cfg).capability_space
    size = run_size(cfg, len(combinations(cfg, space)), space.k)
    check_size(size, allow_large)
    if cfg.experiment.early_episodes >= cfg.experiment.episodes:
        log(f"note: experiment.early_episodes = {cfg.experiment.early_episodes} is not below "
            f"experiment.episodes = {cfg.experiment.episodes}: the \"early\" return covers "
            "every episode")
    digest = config_digest(cfg)
    with RunDir(out) as rd, stop_on_signals():
        rd.check_start(resume=resume, force=force, keep=[bank_path] if bank_path else ())
        rd.check_space(size.disk_bytes)
        if resume:
            rd.check_same_run(digest, None)
        log(f"this run: {size.describe()}")
        engine = choose_engine(  # before pre-training: a config it refuses stops here
            cfg, make_person(cfg, combinations(cfg, space)[0]), size.jobs * len(
                cfg.experiment.agents), log)
        t0 = time.perf_counter()
        bank, bank_file = _policy_bank(cfg, rd, bank_path, resume, workers, log, progress)
        bank_digest = sha256_file(bank_file)
        if resume:
            rd.check_same_run(digest, bank_digest)
        if any(a != "rl" for a in cfg.experiment.agents):
            # a source that cannot bind to this task and bank (a model it lacks) fails here,
            # before any job runs
            make_session(cfg, make_person(cfg, combinations(cfg, bank.space)[0]), bank)
        rd.start(digest, bank_digest)  # only now, config and bank good, is the folder a run
        t1 = time.perf_counter()
        t_pretrain = t1 - t0
        ident = {"config_sha256": digest, "seed": cfg.seed}
        kept, jobs = _plan_jobs(cfg, rd, bank.space, ident, resume, log)
        if only_trials is not None:
            jobs = [j for j in jobs if j[0] in only_trials]
        log(f"running {len(jobs)} of {len(jobs) + len(kept)} jobs "
            f"({len(cfg.experiment.agents)} agents each) on {workers} worker(s)")
        done = _run_jobs(cfg, jobs, workers, bank_file, ident, progress, engine, bank)
        if only_trials is not None:
            return None
        done.update(kept)
        t_online = time.perf_counter() - t1
        summary = _finish(cfg, rd, bank, done, plots, digest, {
            "start": t_start, "pretrain": round(t_pretrain, 2),
            "online": round(t_online, 2), "workers": workers, "engine": engine})
    log(f"done in {summary['wall_time_s']['total']:.1f} s (pre-training {t_pretrain:.1f} s, "
        f"online {t_online:.1f} s)")
    return summary


def _finish(cfg: ExperimentConfig, rd: RunDir, bank: PolicyBank, done: dict, plots: bool,
            digest: str, times: dict) -> dict:
    """The final files moved into place: CSVs, plots, ``summary.json`` (with the wall
    times) and ``manifest.json``."""
    from capframe.provenance import manifest

    summary, files, t_plots = _results(cfg, rd, bank, done, plots)
    wall = time.perf_counter() - times.pop("start")
    summary["wall_time_s"] = {"total": round(wall, 2), "pretrain": times["pretrain"],
                              "online": times["online"], "plots": t_plots,
                              "workers": times["workers"], "engine": times["engine"]}
    rd.assemble({**files,
                 "summary.json": json.dumps(summary, indent=2).encode(),
                 "manifest.json": json.dumps(manifest(cfg, bank, times["workers"], digest),
                                             indent=2, default=str).encode()})
    return summary


def _policy_bank(cfg: ExperimentConfig, rd: RunDir, bank_path, resume: bool, workers: int,
                 log, progress) -> tuple[PolicyBank, Path]:
    """The bank given (``--bank``, ``pretrain.bank``), the one of the run being resumed, or
    a new one pre-trained and saved into the run folder."""
    bank_file = Path(bank_path or cfg.pretrain.bank or rd.out / DEFAULT_BANK)
    if bank_path or cfg.pretrain.bank or (resume and bank_file.exists()):
        bank = load_bank(cfg, bank_file)
        log(f"loaded policy bank {bank_file}")
        return bank, bank_file
    t0 = time.perf_counter()
    bank = pretrain(cfg, workers, progress)
    bank.save(bank_file)
    log(f"pre-trained {len(bank.policies) + 1} policies in "
        f"{time.perf_counter() - t0:.1f} s -> {bank_file}")
    for person in bank.meta["greedy_returns"]["random"]:
        scores = {pol: row[person] for pol, row in bank.meta["greedy_returns"].items()
                  if pol != "random"}
        best = max(scores, key=scores.get)
        if best != person and scores[best] > scores[person] + 1.0:
            log(f"warning: with person {person!r} the policy pre-trained for {best!r} "
                f"returns {scores[best]} against {scores[person]} for its own; Eq. 4 "
                "assumes each policy is best for its combination (pre-train longer?)")
    return bank, bank_file


def _plan_jobs(cfg: ExperimentConfig, rd: RunDir, space, ident: dict, resume: bool, log
               ) -> tuple[dict, list]:
    """``(kept, jobs)``: the verified results of finished trials (``--resume``) and the
    jobs still to run; a part that does not verify is run again, saying why."""
    kinds = ("returns", "estimates") + (("contributions",)
                                        if cfg.experiment.record_contributions else ())
    kept, jobs = {}, []
    for trial in range(cfg.experiment.trials):
        for combo in combinations(cfg, space):
            part = rd.part(trial, combo)
            if resume and any(part.with_suffix(f".{k}.csv").exists() for k in kinds) or \
                    resume and part.with_suffix(".part.json").exists():
                expect = PartExpectation(cfg.experiment.agents, cfg.experiment.episodes,
                                         space.names, space.combination_name(combo), kinds)
                tables = read_part(part, {**ident, "trial": trial, "combination": combo},
                                   expect)
                if tables is not None:
                    kept[(trial, combo)] = _results_of(tables, space.names)
                    continue
                log(f"re-running trial {trial} of {space.combination_name(combo)}: its part "
                    f"{part.name} is not trusted: {expect.reason}")
            jobs.append((trial, combo, part))
    return kept, jobs


def _lockstep_chunk(chunk):
    return lockstep_job(chunk, _WORKER)


def _run_jobs(cfg: ExperimentConfig, jobs: list, workers: int, bank_file: Path, ident: dict,
              progress, engine: str = "loop", bank: PolicyBank | None = None) -> dict:
    """Run the jobs (lock-step: in chunks stepped together; compiled: here, on ``workers``
    threads, with ``bank``, ``bank_file``'s); ``(trial, combo) -> (results, rows)``."""
    done = {}
    progress.phase("online", len(jobs))
    if engine == "compiled":
        # the file's policies and counts (tables are built from sorted counts), not reread
        _WORKER.update(cfg=cfg, bank=bank if bank is not None else load_bank(cfg, bank_file),
                       ident=ident)
        parts = chunks(jobs, len(cfg.experiment.agents), 1)
        results = (job for chunk in parts
                   for job in lockstep_job(chunk, _WORKER, "compiled", workers))
    elif engine == "lockstep":
        parts = chunks(jobs, len(cfg.experiment.agents), workers)
        results = map_jobs(_lockstep_chunk, parts, min(workers, len(parts)), _init_worker,
                           (cfg, bank_file, ident))
        results = (job for chunk in results for job in chunk)
    else:
        results = map_jobs(_trial_job, jobs, workers, _init_worker, (cfg, bank_file, ident))
    with contextlib.closing(results):
        for trial, combo, res, crows in results:
            done[(trial, combo)] = (res, crows)
            progress.advance()
    return done


def _results(cfg: ExperimentConfig, rd: RunDir, bank: PolicyBank, done: dict, plots: bool
             ) -> tuple[dict, dict[str, bytes], float]:
    """Merge every trial in a fixed order (agent, trial, combination, episode): ``(summary,
    the final CSVs' bytes by name (the caller moves them into place), seconds drawing the
    plots)``."""
    from capframe.results import summarise

    space = bank.space
    returns: dict = {}
    estimates: dict = {}
    contribution_rows = []
    for trial in range(cfg.experiment.trials):
        for combo in combinations(cfg, space):
            results, crows = done[(trial, combo)]
            cname = space.combination_name(combo)
            for agent, (ret, est) in results.items():
                returns.setdefault(agent, {})[(trial, cname)] = ret
                if est:
                    estimates.setdefault(agent, {})[(trial, cname)] = est
            contribution_rows.extend(crows or ())
    agents = [a for a in AGENTS if a in returns]
    parts = [rd.part(t, c) for t in range(cfg.experiment.trials)
             for c in combinations(cfg, space)]  # every one verified or just written
    files = {f"{kind}.csv": MergedCsv(header, [p.with_suffix(f".{kind}.csv") for p in parts],
                                      agents)
             for kind, header in (("returns", RETURNS_HEADER), ("estimates", ESTIMATES_HEADER))}
    if cfg.experiment.record_contributions:
        order = {a: i for i, a in enumerate(AGENTS)}
        contribution_rows.sort(key=lambda r: order[r[0]])  # stable: agent, trial, combination
        files["contributions.csv"] = csv_bytes(CONTRIBUTIONS_HEADER, contribution_rows)
    summary = summarise(rd.out, cfg, space, returns, estimates)
    if "greedy_returns" in bank.meta:
        summary["bank_greedy_returns"] = bank.meta["greedy_returns"]
    t2 = time.perf_counter()
    if plots:
        from capframe.plotting import plot_all

        plot_all(rd.out, cfg, space, returns, estimates)
    return summary, files, round(time.perf_counter() - t2, 2) if plots else 0.0
