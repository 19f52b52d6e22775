"""The lock-step engine: every run of an experiment (trials x persons x agents) advances
together, one step of all runs per iteration, as arrays.

Each run is the run :func:`capframe.experiment.run_job` makes, draw for draw: its task's
stream and its agent's stream are the same ``random.Random`` streams (read through
:class:`~capframe.lockstep.tape.Uniforms`), every choice (greedy, epsilon-greedy, probe,
advice) draws where and as :func:`capframe.agent.rollout` does, Q-learning updates are the
same floating-point operations, and the sessions are :class:`BatchedSessions`. The
agents' returns are therefore the loop engine's, bit for bit, as long as no posterior lands
within rounding of ``d`` differently (the posterior's rounding differs: numpy instead of
``math``); the estimates agree to rounding.
"""

from __future__ import annotations

import math

import numpy as np

from capframe import seeding
from capframe.agent import AGENTS, PROBE_MIN_INFORMATIVENESS
from capframe.lockstep.estimator import BatchedSessions
from capframe.lockstep.learners import runs_learner
from capframe.lockstep.tape import Uniforms
from capframe.trace import Trace


class _Runs:
    """What every run holds: its agent, table, episode, state, mask and counters."""

    def __init__(self, cfg, bank, jobs, make_person, make_session):
        agents = [AGENTS.index(a) for a in cfg.experiment.agents]
        self.ident = [(t, c, a) for t, c in jobs for a in agents]
        n = self.n = len(self.ident)
        tasks, agent_rngs = [], []
        for trial, combo, agent in self.ident:
            task = make_person(cfg, combo)
            task.reset_index(seed=seeding.int_seed(cfg.seed, seeding.ENVIRONMENT, trial, combo))
            tasks.append(task)
            agent_rngs.append(seeding.python_rng(cfg.seed, seeding.AGENT, trial, combo, agent))
        self.env_u, self.agent_u = Uniforms([t._rng for t in tasks]), Uniforms(agent_rngs)
        self.vec = tasks[0].vector_steps(np.array([c for _, c, _ in self.ident]))
        self.kind = np.array([a for _, _, a in self.ident])
        self.sess_rows = np.flatnonzero(self.kind > 0)
        self.sess_of = np.full(n, -1, dtype=np.intp)
        self.sess_of[self.sess_rows] = np.arange(len(self.sess_rows))
        self.learner, q0, bank = runs_learner(cfg, bank, self.ident)
        self.n_states, self.n_actions = q0.shape
        self.sessions = None
        if len(self.sess_rows):
            template = make_session(cfg, tasks[self.sess_rows[0]], bank,
                                    initial_policy=bank.initial_policy(cfg.experiment.init))
            self.sessions = BatchedSessions(template, bank, len(self.sess_rows),
                                            self.n_states, q0)
        self.enabled = np.ones((n, self.n_actions), dtype=bool)
        if self.sessions is not None:
            self.enabled[self.sess_rows] = self.sessions.enabled
        self.bank_q = bank.tabular
        self.episodes = cfg.experiment.episodes
        self.returns = np.zeros((n, self.episodes))
        self.episode = np.zeros(n, dtype=np.intp)
        self.g = np.zeros(n)
        self.probes = np.zeros(n)
        self.advised = np.zeros(n)
        self.state = self.vec.reset(np.arange(n), self.env_u)
        self.active = np.ones(n, dtype=bool)


def _pick_uniform(u, enabled):
    """``choices[int(u * len(choices))]`` for each row's enabled actions."""
    k = (u * enabled.sum(axis=1)).astype(np.intp)
    return (np.cumsum(enabled, axis=1) > k[:, None]).argmax(axis=1)


def _greedy(q, enabled):
    """The first maximal enabled action of each row (ties to the earliest)."""
    return np.where(enabled, q, -np.inf).argmax(axis=1)


def _entropy(p):
    with np.errstate(divide="ignore", invalid="ignore"):
        h = -(p * np.log(p) + (1.0 - p) * np.log(1.0 - p))
    return np.where((p <= 0.0) | (p >= 1.0), 0.0, h)


class Engine:
    """One chunk of runs, stepped together to the end (:meth:`run`)."""

    def __init__(self, cfg, bank, jobs, make_person, make_session):
        self.cfg, self.p = cfg, cfg.agent
        self.r = _Runs(cfg, bank, jobs, make_person, make_session)
        r = self.r
        self.events = []  # (session rows, n_evidence, marginals) at each update
        if r.sessions is not None:
            self.initial = r.sessions.marginals[0].copy()

    def _epsilon(self, rows):
        p = self.p
        if p.epsilon_final is None:
            return p.epsilon
        f = np.minimum(1.0, self.r.episode[rows] / p.epsilon_decay_episodes)
        return p.epsilon + f * (p.epsilon_final - p.epsilon)

    def _explore(self, rows, s):
        """Exploratory actions of ``rows`` (probe, advice, uniform: as ``EpsilonGreedy``
        with ``Probing`` and ``Advice``)."""
        r, p = self.r, self.p
        u = r.agent_u
        enabled = r.enabled[rows]
        a = np.full(len(rows), -1, dtype=np.intp)
        kind = r.kind[rows]
        probed = np.zeros(len(rows), dtype=bool)  # a probe fired (no advice after it)
        if p.probe:
            cand = np.flatnonzero((kind > 0) & (enabled.sum(axis=1) < r.n_actions))
            if len(cand):
                cr = rows[cand]
                fire = u.take(cr) * (1.0 + r.probes[cr] / p.probe_decay) < p.probe
                fired = cand[fire]
                if len(fired):
                    a[fired] = self._probe(rows[fired], s[fired])
                    probed[fired] = True
        if p.advice:
            cand = np.flatnonzero((kind == 2) & ~probed)
            if len(cand):
                cr = rows[cand]
                taken = r.advised[cr]
                prob = np.where(taken < p.advice_decay, p.advice * (1.0 - taken / p.advice_decay),
                                0.0)
                live = np.flatnonzero(prob > 0.0)
                if len(live):
                    lr = cr[live]
                    yes = live[u.take(lr) < prob[live]]
                    if len(yes):
                        yr = cr[yes]
                        r.advised[yr] += 1
                        est = r.sessions.estimate[r.sess_of[yr]]
                        a[cand[yes]] = _greedy(r.bank_q[est, s[cand[yes]]], r.enabled[yr])
        rest = np.flatnonzero(a < 0)
        if len(rest):
            a[rest] = _pick_uniform(u.take(rows[rest]), enabled[rest])
        return a

    def _probe(self, rows, s):
        """``capframe.agent._probe`` for each row: a masked action drawn by (entropy of its
        requirement + 0.01) x informativeness, or -1 (then a uniform choice) where none is
        worth trying. Probes are counted here."""
        r = self.r
        sess = r.sessions
        masked = ~r.enabled[rows]
        info = sess.info[s] if sess.info is not None else np.ones(masked.shape)
        info = np.where(masked, info, 0.0)
        out = np.full(len(rows), -1, dtype=np.intp)
        worth = np.flatnonzero(masked.any(axis=1) &
                               (np.where(masked, info, -np.inf).max(axis=1)
                                >= PROBE_MIN_INFORMATIVENESS))
        if not len(worth):
            return out
        wr = rows[worth]
        marg = sess.marginals[r.sess_of[wr]]  # (w, k)
        req = sess.req  # (A, k)
        prob = np.prod(np.where(req[None], marg[:, None, :], 1.0), axis=2)  # (w, A)
        weights = np.where(masked[worth], (_entropy(prob) + 0.01) * info[worth], 0.0)
        # as the scalar loop: the sum, then u * sum minus each weight in turn (exact)
        total = np.cumsum(weights, axis=1)[:, -1]
        start = (r.agent_u.take(wr) * total)[:, None]
        left = np.subtract.accumulate(np.hstack([start, weights]), axis=1)[:, 1:]
        m = masked[worth]
        hit = m & (left <= 0.0)
        first = hit.argmax(axis=1)
        last = r.n_actions - 1 - m[:, ::-1].argmax(axis=1)
        pick = np.where(hit.any(axis=1), first, -1)
        out[worth] = np.where(pick < 0, last, pick)
        r.probes[wr] += 1
        return out

    def _act(self, rows):
        r = self.r
        s = r.state[rows]
        explored = r.agent_u.take(rows) < self._epsilon(rows)
        a = _greedy(r.learner.values(rows, s), r.enabled[rows])
        ex = np.flatnonzero(explored)
        if len(ex):
            a[ex] = self._explore(rows[ex], s[ex])
        return s, a, explored

    def step(self) -> None:
        r = self.r
        rows = np.flatnonzero(r.active)
        s, a, explored = self._act(rows)
        enabled_then = r.enabled[rows]
        s2, rew, term, trunc = r.vec.step(rows, a, r.env_u)
        r.g[rows] += rew
        srows = np.flatnonzero(r.kind[rows] > 0)
        if len(srows):
            self._observe(rows[srows], s[srows], a[srows], explored[srows],
                          enabled_then[srows], s2[srows], rew[srows], term[srows])
        r.learner.update(rows, s, a, rew, s2, term, r.enabled[rows])
        self._end_episodes(rows, s2, term | trunc)

    def _observe(self, rows, s, a, explored, enabled, s2, rew, term) -> None:
        r = self.r
        sess = r.sessions
        srow = r.sess_of[rows]
        updated = sess.observe(srow, s, a, explored, enabled, s2, rew, term)
        if len(updated):
            r.enabled[r.sess_rows[updated]] = sess.enabled[updated]
            self.events.append((updated, sess.n_evidence[updated].copy(),
                                sess.marginals[updated].copy()))

    def _end_episodes(self, rows, s2, done) -> None:
        r = self.r
        r.state[rows] = s2
        ended = rows[done]
        if not len(ended):
            return
        r.returns[ended, r.episode[ended]] = r.g[ended]
        r.g[ended] = 0.0
        r.episode[ended] += 1
        finished = ended[r.episode[ended] >= r.episodes]
        r.active[finished] = False
        if len(finished):
            r.learner.retire(finished)
        again = ended[r.episode[ended] < r.episodes]
        if len(again):
            r.state[again] = r.vec.reset(again, r.env_u)

    def run(self) -> dict:
        """Every run to its last episode: ``(trial, combination) -> {agent: (returns,
        estimates)}`` as :func:`capframe.experiment.run_job` gives them."""
        r = self.r
        while r.active.any():
            self.step()
        estimates = self._estimates()
        out: dict = {}
        for i, (trial, combo, agent) in enumerate(r.ident):
            est = estimates[r.sess_of[i]] if r.sess_of[i] >= 0 else []
            out.setdefault((trial, combo), {})[AGENTS[agent]] = (r.returns[i].tolist(), est)
        return out

    def _estimates(self) -> list:
        """Each session's records, as ``_Estimation`` keeps them (every ``record_every``-th
        update; of consecutive records with the same pair count, the latest; the final
        estimate when it fell between records)."""
        sess = self.r.sessions
        if sess is None:
            return []
        every = self.cfg.experiment.record_every
        per_run: list[list] = [[] for _ in range(sess.runs)]
        for rows, n_ev, marg in self.events:
            for i, n, m in zip(rows.tolist(), n_ev.tolist(), marg.tolist()):
                per_run[i].append((n, tuple(m)))
        first = (0, tuple(float(m) for m in self.initial))
        out = []
        for i, ups in enumerate(per_run):
            rec = [first]
            for j in range(every - 1, len(ups), every):
                if rec[-1][0] == ups[j][0]:
                    rec[-1] = ups[j]
                else:
                    rec.append(ups[j])
            n_final = int(sess.n_evidence[i])
            if ups and rec[-1][0] != n_final and len(ups) % every:
                rec.append((n_final, tuple(sess.marginals[i].tolist())))
            out.append(Trace.of(rec))
        return out


def run_lockstep(cfg, bank, jobs, make_person, make_session) -> dict:
    """All agents of ``jobs`` (``[(trial, combination)]``) in lock-step."""
    return Engine(cfg, bank, jobs, make_person, make_session).run()
