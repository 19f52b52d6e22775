"""Experiments: pre-training, then trials x combinations x agents, in parallel processes.

Every job (one trial of one combination, all agents) derives its random streams from the
root seed and its own indices (:mod:`capframe.seeding`), so results are identical for any
number of workers. Each finished job is written atomically to ``DIR/parts/``; ``resume``
skips the jobs already there, so an interrupted run loses no finished trial.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import attrs

from capframe import seeding
from capframe.agent import AGENTS, pretrain_policy, run_online
from capframe.bank import PolicyBank
from capframe.checkpoint import atomic_write_bytes, sha256_file
from capframe.config import ExperimentConfig
from capframe.errors import CheckpointError, ConfigError
from capframe.outcomes import OutcomeCounts, RecordingTask
from capframe.session import Session

RETURNS_HEADER = ("agent", "trial", "combination", "episode", "return")
ESTIMATES_HEADER = ("agent", "trial", "combination", "step", "capability", "probability")
CONTRIBUTIONS_HEADER = ("agent", "trial", "combination", "step", "source", "capability",
                        "before", "alone", "after")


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
    model = cfg.capability_model.spec.factory(cfg.capability_model.params, space=space,
                                              log_prior=space.independent_log_prior(a.prior))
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
    names = cfg.experiment.combinations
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


def pretrain(cfg: ExperimentConfig, workers: int | None = None) -> PolicyBank:
    """One policy per combination plus the random-capability one (paper §V-B), or the
    learner's own kind of bank when its spec has one (``ComponentSpec.bank``)."""
    if cfg.learner.spec.bank is not None:
        return cfg.learner.spec.bank.pretrain(cfg, workers)
    probe = make_task(cfg)
    space = probe.capability_space
    n = space.n_combinations
    p = cfg.pretrain
    rand_eps = p.random_episodes or p.episodes * n
    jobs = [(cfg, c, p.episodes) for c in range(n)] + [(cfg, None, rand_eps)]
    jobs.sort(key=lambda j: -j[2])  # longest first
    done = _map(_pretrain_job, jobs, workers)
    results = {combo: state for combo, state, _ in done}
    outcomes = OutcomeCounts(n)
    for combo, _, counts in sorted(done, key=lambda d: n if d[0] is None else d[0]):
        outcomes.merge(counts)  # what every simulated person did, whichever policy acted

    def learner_from(state):
        lr = make_learner(cfg, probe)
        lr.load_state_dict(state)
        return lr

    policies = [learner_from(results[c]) for c in range(n)]
    random_policy = learner_from(results[None])
    meta = bank_meta(cfg)
    meta.update(pretrain=attrs.asdict(p), seed=cfg.seed,
                greedy_returns=bank_quality(cfg, space, policies, random_policy))
    return PolicyBank(space, probe.action_names, policies, random_policy, meta, outcomes)


def bank_quality(cfg: ExperimentConfig, space, policies, random_policy, episodes: int = 100
                 ) -> dict[str, dict[str, float]]:
    """Mean greedy return of every pre-trained policy with every person (rows: the policy,
    columns: the person), on seeded evaluation episodes. Policy ``c`` should do best with
    person ``c``: Eq. 4 assumes ``pi*(. | s, c)`` is optimal for ``c``."""
    from capframe.agent import greedy_return

    table = {}
    named = [(space.combination_name(c), pol) for c, pol in enumerate(policies)]
    named.append(("random", random_policy))
    for name, pol in named:
        table[name] = {
            space.combination_name(c): round(greedy_return(
                make_task(cfg, capabilities=c), pol, episodes,
                seed=seeding.int_seed(cfg.seed, seeding.PRETRAIN, space.n_combinations + 1, c)), 2)
            for c in range(space.n_combinations)}
    return table


def load_bank(cfg: ExperimentConfig, path: str | Path) -> PolicyBank:
    if cfg.learner.spec.bank is not None:
        return cfg.learner.spec.bank.load(cfg, path)
    probe = make_task(cfg)
    return PolicyBank.load(path, probe.capability_space, probe.action_names,
                           lambda: make_learner(cfg, probe), expected_meta=bank_meta(cfg))


# ------------------------------------------------------------------------------------------
# online trials
# ------------------------------------------------------------------------------------------

_WORKER: dict[str, Any] = {}


def _init_worker(cfg, bank_path):
    _WORKER["cfg"] = cfg
    _WORKER["bank"] = load_bank(cfg, bank_path)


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
            sources = session.sources
        res = run_online(task, learner, session, bank, cfg.agent, cfg.experiment.episodes, rng,
                         guided=agent == "rlc-kexp", record_every=cfg.experiment.record_every,
                         changes=schedule)
        results[agent] = (res.returns, res.estimates)
        if contributions is not None and session is not None:
            # the updates estimates.csv records: every record_every-th (1-based)
            per_update, every = max(1, len(sources)), cfg.experiment.record_every
            contributions[agent] = [
                (c["step"], c["source"], name, float(c["before"][j]), float(c["alone"][j]),
                 float(c["after"][j]))
                for i, c in enumerate(session.contributions)
                if (i // per_update + 1) % every == 0 for j, name in enumerate(space.names)]
    return results


def _job_rows(results, trial: int, cname: str, names) -> tuple[list[tuple], list[tuple]]:
    ret, est = [], []
    for agent, (returns, estimates) in results.items():
        ret.extend((agent, trial, cname, ep, g) for ep, g in enumerate(returns))
        for step, marg in estimates:
            est.extend((agent, trial, cname, step, n, m) for n, m in zip(names, marg))
    return ret, est


def _read_part(part: Path, names) -> dict:
    """A finished part back into :func:`run_job`'s shape (for ``--resume``)."""
    results: dict = {}
    for agent, _trial, _combo, _ep, g in _read_csv(part.with_suffix(".returns.csv")):
        results.setdefault(agent, ([], []))[0].append(float(g))
    index = {n: j for j, n in enumerate(names)}
    cells: dict = {}
    for agent, _trial, _combo, step, cap, p in _read_csv(part.with_suffix(".estimates.csv")):
        cells.setdefault((agent, int(step)), [0.0] * len(names))[index[cap]] = float(p)
    for (agent, step), marg in cells.items():
        results.setdefault(agent, ([], []))[1].append((step, tuple(marg)))
    return results


def _trial_job(args):
    trial, combo, part = args
    cfg, bank = _WORKER["cfg"], _WORKER["bank"]
    contributions = {} if cfg.experiment.record_contributions else None
    results = run_job(cfg, bank, trial, combo, contributions)
    cname = bank.space.combination_name(combo)
    rows = _job_rows(results, trial, cname, bank.space.names)
    contribution_rows = None
    if contributions is not None:
        contribution_rows = [(agent, trial, cname, *r) for agent, rs in contributions.items()
                             for r in rs]
    _write_part(part, rows, contribution_rows)
    return trial, combo, results, contribution_rows


def _csv_bytes(header, rows) -> bytes:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow([repr(x) if isinstance(x, float) else x for x in r])
    return buf.getvalue().encode()


def _write_part(part: Path, rows, contribution_rows=None) -> None:
    ret, est = rows
    # estimates first, returns last: the returns file marks the part complete
    if contribution_rows is not None:
        atomic_write_bytes(part.with_suffix(".contributions.csv"),
                           _csv_bytes(CONTRIBUTIONS_HEADER, contribution_rows))
    atomic_write_bytes(part.with_suffix(".estimates.csv"), _csv_bytes(ESTIMATES_HEADER, est))
    atomic_write_bytes(part.with_suffix(".returns.csv"), _csv_bytes(RETURNS_HEADER, ret))


def _map(fn, jobs, workers):
    workers = workers or os.cpu_count() or 1
    if workers <= 1 or len(jobs) <= 1:
        return [fn(j) for j in jobs]
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs))) as ex:
        return list(ex.map(fn, jobs))


def config_digest(cfg: ExperimentConfig) -> str:
    return hashlib.sha256(json.dumps(cfg.raw, sort_keys=True, default=str).encode()).hexdigest()


def run_experiment(cfg: ExperimentConfig, out: str | Path, *, workers: int | None = None,
                   resume: bool = False, bank_path: str | Path | None = None,
                   plots: bool = True, log=print) -> dict[str, Any]:
    """Pre-train (or load the bank), run every job, write CSVs, manifest, summary and plots."""
    out = Path(out)
    t_start = time.perf_counter()
    workers = workers if workers is not None else cfg.experiment.workers
    workers = workers or os.cpu_count() or 1  # 0: one per CPU, everywhere
    digest = config_digest(cfg)
    parts = out / "parts"
    state_file = parts / "config.sha256"
    bank_state = parts / "bank.sha256"
    if resume:
        if not state_file.is_file():
            raise ConfigError(f"--resume: {out} holds no interrupted run (no {state_file})")
        if state_file.read_text().strip() != digest:
            raise ConfigError(f"--resume: {out} was started with a different config or seed; "
                              "use another --out or drop --resume")
    elif parts.exists() and any(p.suffix == ".csv" for p in parts.iterdir()):
        raise ConfigError(f"{out} already holds a run; pass --resume to finish it or choose "
                          "another --out")

    early, episodes = cfg.experiment.early_episodes, cfg.experiment.episodes
    if early >= episodes:
        log(f"note: experiment.early_episodes = {early} is not below "
            f"experiment.episodes = {episodes}: the \"early\" return covers every episode")

    # -- the policy bank ---------------------------------------------------------------
    t0 = time.perf_counter()
    bank_file = Path(bank_path or cfg.pretrain.bank or out / "bank.npz")
    if bank_path or cfg.pretrain.bank or (resume and bank_file.exists()):
        bank = load_bank(cfg, bank_file)
        log(f"loaded policy bank {bank_file}")
    else:
        bank = pretrain(cfg, workers)
        bank.save(bank_file)
        log(f"pre-trained {bank.space.n_combinations + 1} policies in "
            f"{time.perf_counter() - t0:.1f} s -> {bank_file}")
        for person in bank.space.combination_names:
            scores = {pol: row[person] for pol, row in bank.meta["greedy_returns"].items()
                      if pol != "random"}
            best = max(scores, key=scores.get)
            if best != person and scores[best] > scores[person] + 1.0:
                log(f"warning: with person {person!r} the policy pre-trained for {best!r} "
                    f"returns {scores[best]} against {scores[person]} for its own; Eq. 4 "
                    "assumes each policy is best for its combination (pre-train longer?)")
    bank_digest = sha256_file(bank_file)
    if resume and bank_state.is_file() and bank_state.read_text().strip() != bank_digest:
        raise ConfigError(f"--resume: {out} was started with another policy bank than "
                          f"{bank_file}; pass the same --bank (or none) as the first run")
    if any(a != "rl" for a in cfg.experiment.agents):
        # a source that cannot bind to this task and bank (a model it lacks) fails here,
        # before any job runs
        make_session(cfg, make_person(cfg, combinations(cfg, bank.space)[0]), bank)
    # only now, with config and bank known good, does the folder become a run
    parts.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(state_file, digest.encode())
    atomic_write_bytes(bank_state, bank_digest.encode())
    t_pretrain = time.perf_counter() - t0

    # -- online trials -----------------------------------------------------------------
    t1 = time.perf_counter()
    combos = combinations(cfg, bank.space)
    jobs = []
    for trial in range(cfg.experiment.trials):
        for combo in combos:
            part = out / "parts" / f"trial{trial:04d}_c{combo:05d}"
            if resume and part.with_suffix(".returns.csv").is_file():
                continue
            jobs.append((trial, combo, part))
    n_total = cfg.experiment.trials * len(combos)
    log(f"running {len(jobs)} of {n_total} jobs ({len(cfg.experiment.agents)} agents each) "
        f"on {workers} worker(s)")
    done: dict[tuple[int, int], dict] = {}
    contributed: dict[tuple[int, int], list] = {}
    if workers <= 1 or len(jobs) <= 1:
        _init_worker(cfg, bank_file)
        for j in jobs:
            trial, combo, results, crows = _trial_job(j)
            done[(trial, combo)] = results
            contributed[(trial, combo)] = crows
    else:
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), initializer=_init_worker,
                                 initargs=(cfg, bank_file)) as ex:
            step = max(1, len(jobs) // 10)
            for i, (trial, combo, results, crows) in enumerate(
                    ex.map(_trial_job, jobs, chunksize=1)):
                done[(trial, combo)] = results
                contributed[(trial, combo)] = crows
                if (i + 1) % step == 0 and i + 1 < len(jobs):
                    log(f"  {i + 1}/{len(jobs)} jobs done ({time.perf_counter() - t1:.0f} s)")
    t_online = time.perf_counter() - t1

    # -- merge, in a fixed order: agent, trial, combination, episode -----------------------
    names = bank.space.names
    returns: dict = {}
    estimates: dict = {}
    for trial in range(cfg.experiment.trials):
        for combo in combos:
            results = done.get((trial, combo))
            if results is None:  # finished before an interruption
                part = out / "parts" / f"trial{trial:04d}_c{combo:05d}"
                results = _read_part(part, names)
            cname = bank.space.combination_name(combo)
            for agent, (ret, est) in results.items():
                returns.setdefault(agent, {})[(trial, cname)] = ret
                if est:
                    estimates.setdefault(agent, {})[(trial, cname)] = est
    agents = [a for a in AGENTS if a in returns]
    returns_rows = [(a, t, c, ep, g) for a in agents for (t, c), ret in returns[a].items()
                    for ep, g in enumerate(ret)]
    estimate_rows = [(a, t, c, step, n, m) for a in agents for (t, c), est in
                     estimates.get(a, {}).items() for step, marg in est
                     for n, m in zip(names, marg)]
    atomic_write_bytes(out / "returns.csv", _csv_bytes(RETURNS_HEADER, returns_rows))
    atomic_write_bytes(out / "estimates.csv", _csv_bytes(ESTIMATES_HEADER, estimate_rows))
    if cfg.experiment.record_contributions:
        rows = []
        for trial in range(cfg.experiment.trials):
            for combo in combos:
                crows = contributed.get((trial, combo))
                if crows is None:  # finished before an interruption
                    part = out / "parts" / f"trial{trial:04d}_c{combo:05d}"
                    crows = _read_csv(part.with_suffix(".contributions.csv"))
                rows.extend(crows)
        order = {a: i for i, a in enumerate(AGENTS)}
        rows.sort(key=lambda r: order[r[0]])  # stable: agent, then trial and combination
        atomic_write_bytes(out / "contributions.csv", _csv_bytes(CONTRIBUTIONS_HEADER, rows))

    from capframe.results import summarise

    summary = summarise(out, cfg, bank.space, returns, estimates)
    if "greedy_returns" in bank.meta:
        summary["bank_greedy_returns"] = bank.meta["greedy_returns"]
    t_plots = 0.0
    if plots:
        from capframe.plotting import plot_all

        t2 = time.perf_counter()
        plot_all(out, cfg, bank.space, returns, estimates)
        t_plots = time.perf_counter() - t2
    wall = time.perf_counter() - t_start
    summary["wall_time_s"] = {"total": round(wall, 2), "pretrain": round(t_pretrain, 2),
                              "online": round(t_online, 2), "plots": round(t_plots, 2),
                              "workers": workers}
    atomic_write_bytes(out / "summary.json", json.dumps(summary, indent=2).encode())
    atomic_write_bytes(out / "manifest.json", json.dumps(
        manifest(cfg, bank, workers, digest), indent=2, default=str).encode())
    log(f"done in {wall:.1f} s (pre-training {t_pretrain:.1f} s, online {t_online:.1f} s)")
    return summary


def _read_csv(path: Path) -> list[list[str]]:
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as exc:
        raise CheckpointError(f"cannot read finished trial {path}: {exc}") from None
    return rows[1:]


def manifest(cfg: ExperimentConfig, bank: PolicyBank, workers: int, digest: str) -> dict:
    from importlib import metadata

    from capframe.plugins import get_registry

    versions = {}
    for dist in ("capframe", "numpy", "gymnasium", "pluggy", "attrs", "matplotlib", "torch",
                 "safetensors"):  # optional ones are None when not installed
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = None
    reg = get_registry()
    return {
        "config": cfg.raw,
        "config_file": cfg.source,
        "config_sha256": digest,
        "seed": cfg.seed,
        "seeding": "numpy SeedSequence(root, spawn_key=(purpose, trial, combination[, agent]))",
        "python": sys.version,
        "platform": platform.platform(),
        "versions": versions,
        "workers": workers,
        "components": {
            "task": cfg.task.spec.provider, "learner": cfg.learner.spec.provider,
            "capability_model": cfg.capability_model.spec.provider,
            "evidence": [c.spec.provider for c in cfg.evidence],
        },
        "plugins": [{"kind": s.kind, "name": s.name, "provider": s.provider}
                    for s in reg.all()],
        "bank": bank.meta,
        "resolved": {
            "experiment": attrs.asdict(cfg.experiment), "agent": attrs.asdict(cfg.agent),
            "pretrain": attrs.asdict(cfg.pretrain),
            "task": attrs.asdict(cfg.task.params), "learner": attrs.asdict(cfg.learner.params),
            "evidence": [{"name": c.name, **attrs.asdict(c.params),
                          "fusion": {"enabled": c.enabled, "weight": c.weight}}
                         for c in cfg.evidence],
            "person": {
                "task": None if cfg.person.task_params is None
                else attrs.asdict(cfg.person.task_params),
                "changes": [attrs.asdict(c) for c in cfg.person.changes]},
        },
    }
