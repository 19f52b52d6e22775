"""Soak test of one embedded :class:`~capframe.session.Session`: memory stays flat over many
``observe`` calls.

One Session on the navigation task with capframe's recommended estimator (outcome evidence
from the task's model at every step, learned-choice policy evidence tempered to 0.05, the
joint model with the change rate 1e-4, ``config.recommended_evidence``), driven the way a
robot embeds it: a tabular Q-learner acts epsilon-greedily among ``session.enabled_actions``
and every step is passed to ``observe`` with what followed it. The bank holds random
Q-tables (no pre-training, so the soak starts at once; the memory a Session holds does not
depend on the values).

Memory is sampled after a warm-up (every table and cache a source builds lazily has been
built by then): the resident set size (``/proc/self/statm``) by default, or, with
``--tracemalloc``, the bytes Python's allocator holds (exact, but several times slower).
The growth from the first sample after the warm-up to the largest later one is printed, and
the exit status is 1 when it exceeds ``--limit-mb`` (default 1 MB, the target of issue 13).

Run: ``python benchmarks/bench_session_soak.py [--calls 10000000] [--warmup 200000]``
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import random
import sys
import time
import tracemalloc

import numpy as np

from capframe.bank import PolicyBank
from capframe.session import Session
from capframe_plugins.evidence.outcome import OutcomeEvidence, OutcomeEvidenceParams
from capframe_plugins.evidence.policy import PolicyEvidence, PolicyEvidenceParams
from capframe_plugins.learners.tabular_q import TabularQ
from capframe_plugins.models.joint import JointCapabilityModel
from capframe_plugins.tasks.navigation import NavigationTask

EPSILON = 0.2


def make_bank(task, seed: int = 0) -> PolicyBank:
    """A bank of random Q-tables for ``task`` (evidence sources memoise their tables in
    ``bank.cache``: reuse one bank to build sessions quickly)."""
    space = task.capability_space
    n_states, n_actions = task.n_discrete_states, task.action_space.n
    rng = np.random.default_rng(seed)
    policies = []
    for _ in range(space.n_combinations + 1):
        p = TabularQ(n_states, n_actions)
        p.load_state_dict({"q": rng.normal(size=(n_states, n_actions))})
        policies.append(p)
    return PolicyBank(space, task.action_names, policies[:-1], policies[-1])


def build(seed: int = 0, record_contributions: bool = False, bank: PolicyBank | None = None,
          adapt: bool = True):
    """``(task, learner, session)``: the navigation task with person ``fast+open``, the
    online learner and one Session with the recommended estimator (``adapt``: the outcome
    source folds in the online outcomes, its default; each transition not seen before adds
    an entry to its counts, bounded by the task's states, actions and outcomes)."""
    task = NavigationTask(capabilities="fast+open")
    task.reset_index(seed=seed)
    space = task.capability_space
    if bank is None:
        bank = make_bank(task, seed)
    learner = bank.initial_policy("random")
    sources = [OutcomeEvidence(OutcomeEvidenceParams(adapt=adapt)), PolicyEvidence(PolicyEvidenceParams(
        repeats="learned", variant="masked-combination", temperature=3.0))]
    model = JointCapabilityModel(space, space.independent_log_prior(0.8), change_rate=1e-4)
    session = Session.from_task(
        task, model, sources, bank=bank, rng=np.random.default_rng(seed), weights=[1.0, 0.05],
        simulator=lambda c: NavigationTask(capabilities=c), initial_policy=learner.copy(),
        record_contributions=record_contributions)
    return task, learner, session


def drive(task, learner, session, calls: int, rng: random.Random, learn: bool = True) -> int:
    """Make exactly ``calls`` ``observe`` calls (every step is observed: exploratory steps
    are marked so); returns the number of posterior updates. ``learn=False``: the learner
    does not update (its table and visit counts then allocate nothing either)."""
    rand = rng.random
    greedy, update, step, observe = (learner.greedy_action, learner.update, task.step_index,
                                     session.observe)
    updates = 0
    s = task.reset_index()
    for _ in range(calls):
        enabled = session.enabled_actions
        explore = rand() < EPSILON
        a = enabled[int(rand() * len(enabled))] if explore else greedy(s, enabled)
        s2, r, terminated, truncated = step(a)
        if observe(s, a, explore, enabled, next_observation=s2, reward=r,
                   terminated=terminated, truncated=truncated):
            updates += 1
        if learn:
            update(s, a, r, s2, terminated, truncated, session.enabled_actions)
        s = task.reset_index() if terminated or truncated else s2
    return updates


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def soak(calls: int, warmup: int, samples: int = 10, use_tracemalloc: bool = False,
         seed: int = 0, record_contributions: bool = False, adapt: bool = True,
         bank: PolicyBank | None = None, learn: bool = True) -> dict:
    """Warm up with ``warmup`` calls, then make ``calls`` more in ``samples`` chunks,
    measuring memory after each (and the blocks the interpreter has allocated,
    ``sys.getallocatedblocks``, which counts live Python objects at no cost). Returns the
    figures (bytes, blocks)."""
    task, learner, session = build(seed, record_contributions, bank, adapt)
    rng = random.Random(seed)
    drive(task, learner, session, warmup, rng, learn)
    if use_tracemalloc:
        tracemalloc.start()

        def measure() -> int:
            return tracemalloc.get_traced_memory()[0]
    else:
        measure = _rss_bytes
    gc.collect()
    base, blocks0 = measure(), sys.getallocatedblocks()
    readings = []
    chunk, rest = divmod(calls, samples)
    t0 = time.perf_counter()
    updates = 0
    for i in range(samples):
        updates += drive(task, learner, session, chunk + (i < rest), rng, learn)
        readings.append(measure())
    elapsed = time.perf_counter() - t0
    gc.collect()
    blocks = sys.getallocatedblocks() - blocks0
    peak = tracemalloc.get_traced_memory()[1] if use_tracemalloc else max(readings)
    if use_tracemalloc:
        tracemalloc.stop()
    return {"calls": calls, "warmup": warmup, "measure": "tracemalloc" if use_tracemalloc
            else "rss", "base_bytes": base, "final_bytes": readings[-1],
            "growth_bytes": max(readings) - base, "peak_growth_bytes": peak - base,
            "blocks_growth": blocks, "readings": readings, "updates": updates, "n_evidence": session.n_evidence,
            "calls_per_s": round(calls / elapsed) if elapsed > 0 else None,
            "pending": len(session._actions), "contributions": len(session.contributions)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=10_000_000,
                    help="observe calls after the warm-up (default 10,000,000)")
    ap.add_argument("--warmup", type=int, default=200_000, help="calls before measuring")
    ap.add_argument("--samples", type=int, default=10, help="memory readings after warm-up")
    ap.add_argument("--tracemalloc", action="store_true",
                    help="measure Python allocations (exact, slower) instead of the RSS")
    ap.add_argument("--limit-mb", type=float, default=1.0,
                    help="growth after warm-up that fails the soak (default 1 MB)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-adapt", action="store_true",
                    help="outcome source without online adaptation (then nothing may grow)")
    args = ap.parse_args(argv)
    for name in ("calls", "warmup", "samples"):
        if getattr(args, name) < (1 if name != "warmup" else 0):
            ap.error(f"--{name} must be at least {1 if name != 'warmup' else 0}")
    out = soak(args.calls, args.warmup, args.samples, args.tracemalloc, args.seed,
               adapt=not args.no_adapt)
    growth_mb = out["growth_bytes"] / 1e6
    print(f"{out['calls']:,} observe calls after {out['warmup']:,} of warm-up "
          f"({out['calls_per_s']:,} calls/s, {out['updates']:,} updates): "
          f"{out['measure']} growth {growth_mb:.3f} MB (limit {args.limit_mb} MB), "
          f"{out['blocks_growth']:,} more allocated blocks")
    print(json.dumps(out))
    return 0 if growth_mb <= args.limit_mb else 1


if __name__ == "__main__":
    raise SystemExit(main())
