"""The compiled lock-step engine's kernel (numba): every run's whole online phase, one run
after another in :func:`run_all`, which releases the GIL so that
:mod:`capframe.lockstep.compiled` spreads slices of the runs over threads.

Each run is :func:`capframe.agent.run_online` statement for statement: the same draws from
the same streams (:mod:`capframe.lockstep.mt`), epsilon-greedy with probing and advice, the
session's batches, the outcome and policy terms in step order, the joint model's
``_update_small`` (change step, shift by the maximum, ``log(fsum(exp))``), the mask and the
Q-learning update. Every choice, bootstrap and policy term is among the actions both enabled
and valid (a table per state, all valid for a task without validity), a probe among the
masked valid ones, as in ``rollout``. ``math`` here is libm, as in CPython; only the marginals' sum and the
policy source's (numpy) sigmoid can round differently.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numba.typed import Dict

from capframe.lockstep.fsum import fsum
from capframe.lockstep.mt import uniform

RESET_SIGNATURE = types.int64(types.int64[::1], types.int64[::1], types.float64[::1],
                              types.uint32[::1])
"""A task's compiled ``reset(state, ints, floats, stream) -> state index``."""
STEP_SIGNATURE = types.Tuple((types.int64, types.float64, types.boolean, types.boolean))(
    types.int64[::1], types.int64[::1], types.float64[::1], types.int64, types.uint32[::1])
"""A task's compiled ``step(state, ints, floats, action, stream) -> (state index, reward,
terminated, truncated)``."""

_RUNNERS: dict = {}


def _compiled(fn, result, args):
    """``fn`` compiled for ``args`` (the task's ``reset`` and ``step`` appended as
    first-class functions), returning ``result``: cached on disk, and per process here."""
    import numba

    sig = result(*(numba.typeof(a) for a in args), types.FunctionType(RESET_SIGNATURE),
                 types.FunctionType(STEP_SIGNATURE))
    compiled = _RUNNERS.get(sig)
    if compiled is None:
        compiled = _RUNNERS[sig] = njit(sig, cache=True, nogil=True)(fn)
    return compiled


def runner(args):
    """:func:`run_all` compiled for ``args`` (all but ``reset`` and ``step``)."""
    return _compiled(run_all, types.void, args)


@njit(cache=True)
def _greedy(row, enabled) -> int:
    best, value = -1, 0.0
    for a in range(len(row)):
        if enabled[a] and (best < 0 or row[a] > value):
            best, value = a, row[a]
    return best


@njit(cache=True)
def _uniform(u, enabled) -> int:
    n = 0
    for a in range(len(enabled)):
        n += enabled[a]
    k = int(u * n)
    for a in range(len(enabled)):
        if enabled[a]:
            if k == 0:
                return a
            k -= 1
    return -1


@njit(cache=True)
def _choices(out, enabled, valid) -> np.ndarray:
    """``out`` set to the actions both enabled and valid (``rollout``'s choices), or the
    valid ones where the mask leaves none (the robot must act)."""
    n = 0
    for a in range(len(out)):
        out[a] = enabled[a] and valid[a]
        n += out[a]
    if n == 0:
        out[:] = valid
    return out


@njit(cache=True)
def _probe(s, enabled, valid, marg, req, info, mt) -> int:
    """``capframe.agent._probe``: a masked and valid action; -1 where none is worth it."""
    n_a, k = req.shape
    top = -1.0
    any_masked = False
    for a in range(n_a):
        if valid[a] and not enabled[a]:
            any_masked = True
            top = max(top, info[s, a])
    if not any_masked or top < 0.05:
        return -1
    weights = np.zeros(n_a)
    total = 0.0
    for a in range(n_a):
        if enabled[a] or not valid[a]:
            continue
        p = 1.0
        for j in range(k):
            if req[a, j]:
                p *= marg[j]
        h = 0.0 if p <= 0.0 or p >= 1.0 else -(p * math.log(p) + (1 - p) * math.log(1 - p))
        weights[a] = (h + 0.01) * info[s, a]
        total += weights[a]
    u = uniform(mt) * total
    last = -1
    for a in range(n_a):
        if enabled[a] or not valid[a]:
            continue
        last = a
        u -= weights[a]
        if u <= 0.0:
            return a
    return last


@njit(cache=True)
def _update(logp, ll, h, stationary, bits, threshold, req, marg, enabled) -> int:
    """The joint model's small update in place; the marginals, the mask; the estimate."""
    n, k = bits.shape
    m_ll = ll.max()
    base = logp.copy()
    if h > 0.0:
        top = base.max()
        p = np.exp(base - top)
        q = np.empty(n)
        for j in range(k):
            bit = 1 << j
            on, off = h * stationary[j], h * (1.0 - stationary[j])
            for i in range(n):
                q[i] = (1.0 - h) * p[i] + (on if i & bit else off) * (p[i] + p[i ^ bit])
            p[:] = q
        for i in range(n):
            base[i] = math.log(p[i]) + top
    new = base + (ll - m_ll)
    m = new.max()
    shifted = new - m
    e = np.empty(n)
    for i in range(n):
        e[i] = math.exp(shifted[i])
    lse = math.log(fsum(e))
    est = 0
    for j in range(k):
        marg[j] = 0.0
    for i in range(n):
        logp[i] = shifted[i] - lse
        w = math.exp(logp[i])
        for j in range(k):
            marg[j] += w * bits[i, j]
    for j in range(k):
        if marg[j] >= threshold:
            est |= 1 << j
    for a in range(req.shape[0]):
        ok = True
        for j in range(k):
            if req[a, j] and marg[j] < threshold:
                ok = False
        enabled[a] = ok
    return est


@njit(cache=True)
def _find(sorted_values, value) -> int:
    """``np.searchsorted(sorted_values, value)`` (left), without numba's array wrapping."""
    lo, hi = 0, len(sorted_values)
    while lo < hi:
        mid = (lo + hi) >> 1
        if sorted_values[mid] < value:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True)
def _outcome(acc, s, a, s2, r, t, kind, n_codes, codes, counts, pools, totals, has,
             novel_pool, rewards, alpha, lapse, keep, adapt, n_actions, seen, seen_sa,
             novel) -> None:
    """The outcome source's term of one step added to ``acc`` (``OutcomeEvidence``). The
    tables come one by one, not as a tuple: unpacking a tuple of arrays at every step
    costs more than the term."""
    sa = s * n_actions + a
    if not has[sa]:
        return
    known = True
    if kind == 0:
        code = (n_codes // 2 - 1) * 2 if t else s2 * 2
    elif kind == 1:
        code = s2 * 2 + (1 if t else 0)
    else:
        j = min(_find(rewards, r), max(0, len(rewards) - 1))
        known = len(rewards) > 0 and rewards[j] == r
        code = (s2 * 2 + (1 if t else 0)) * len(rewards) + j
    full = sa * n_codes + code
    col = min(_find(codes, full), len(codes) - 1)
    hit = known and codes[col] == full
    if hit:
        pool, n_o = pools[col], seen[col]
    else:
        pool, n_o = novel_pool[sa], novel.get(full, 0.0)
    n = seen_sa[sa]
    prior = alpha * pool + n_o
    floor = lapse * pool
    for c in range(acc.shape[0]):
        cnt = counts[col, c] if hit else 0.0
        acc[c] += math.log(keep * (cnt + prior) / (totals[sa, c] + n + alpha) + floor)
    if adapt:
        if hit:
            seen[col] = n_o + 1.0
        else:
            novel[full] = n_o + 1.0
        seen_sa[sa] = n + 1.0


@njit(cache=True)
def _policy(acc, s, a, enabled, last, mode, table, q, q0, temperature, mixture, req) -> None:
    """The policy source's term of one greedy pair added to ``acc``."""
    n_comb = acc.shape[0]
    if mode == 0:  # repeats every, variant paper
        for c in range(n_comb):
            acc[c] += table[c, s, a]
        return
    if last[s] == a:
        return
    last[s] = a
    a0 = _greedy(q0[s], enabled)
    if a0 == a:
        return
    avail = (1 << req.shape[1]) - 1
    if mode == 2:  # masked-combination: the capabilities some enabled action requires
        for j in range(req.shape[1]):
            needed, shown = False, False
            for b in range(req.shape[0]):
                if req[b, j]:
                    needed = True
                    if enabled[b]:
                        shown = True
            if needed and not shown:
                avail &= ~(1 << j)
    for c in range(n_comb):
        cc = c & avail
        diff = (q[cc, s, a] - q[cc, s, a0]) / temperature
        sigmoid = 0.5 * (1.0 + math.tanh(0.5 * diff))
        acc[c] += math.log((1.0 - mixture) * sigmoid + mixture / 2.0)


@njit(cache=True)
def _explore(s, kind, enabled, choices, valid, q_bank, est, marg, req, info, ctr, ag, mt
             ) -> int:
    """An exploratory action: probe (among the masked valid actions), advice (``rlc-kexp``),
    else uniform among ``choices`` (``ctr``: probes and advice taken, updated)."""
    probe, probe_decay, advice, advice_decay = ag[3], ag[4], ag[5], ag[6]
    n_a = len(enabled)
    if kind > 0 and probe > 0.0:
        n_on = 0
        for b in range(n_a):
            n_on += enabled[b]
        if n_on < n_a and uniform(mt) * (1.0 + ctr[0] / probe_decay) < probe:
            a = _probe(s, enabled, valid, marg, req, info, mt)
            if a < 0:
                return _uniform(uniform(mt), choices)
            ctr[0] += 1
            return a
    if kind == 2:
        p = advice * (1.0 - ctr[1] / advice_decay) if ctr[1] < advice_decay else 0.0
        if p > 0.0 and uniform(mt) < p:
            ctr[1] += 1
            return _greedy(q_bank[est, s], choices)
    return _uniform(uniform(mt), choices)


@njit(cache=True)
def _flush(acc, seen, logp, marg, enabled, weights, h, stationary, bits, threshold, req
           ) -> int:
    """Score the batch (each source whose view was not empty) and update; the estimate."""
    n_comb = acc.shape[1]
    total = np.zeros(n_comb)
    for i in range(acc.shape[0]):
        if seen[i]:
            for c in range(n_comb):
                total[c] = total[c] + weights[i] * acc[i, c]
        acc[i, :] = 0.0
        seen[i] = False
    return _update(logp, total, h, stationary, bits, threshold, req, marg, enabled)


@njit(cache=True)
def _record(rec_n, rec_m, n_rec, n_ev, marg):
    """``_Estimation``: of consecutive records with the same pair count, the latest."""
    if rec_n[n_rec - 1] == n_ev:
        n_rec -= 1
    if n_rec >= rec_n.shape[0] - 1:  # the last slot holds the final estimate
        raise IndexError("more estimate records than the task's max_steps allows: its "
                         "compiled path reports too small a max_steps")
    rec_n[n_rec] = n_ev
    for j in range(len(marg)):
        rec_m[n_rec, j] = marg[j]
    return n_rec + 1


@njit(cache=True)
def _full(cnt, explored, observe_all, l) -> bool:
    """Count one observed step; whether its batch is complete (``Session.observe``)."""
    if not explored:
        cnt[0] += 1  # n_evidence
        cnt[1] += 1  # pending greedy pairs
    cnt[2] += 1  # pending steps
    if (cnt[2] if observe_all else cnt[1]) < l:
        return False
    cnt[1] = 0
    cnt[2] = 0
    return True


@njit(cache=True)
def _episode(run, st, env_mt, ag_mt, q, eps, kind, sv, ctr, ag, task, o, pol, se, bank_q,
             info, rec, reset, step) -> float:
    """One episode of one run (``rollout``'s loop body with ``_Estimation.observe``); its
    return. Tuples are unpacked here, once per episode, never per step. ``ch`` holds the
    choices in ``s`` (enabled and valid), ``nxt`` those in ``s2`` after the step's update."""
    ints, floats, valid = task
    rec_n, rec_m, n_rec = rec
    acc, seen, logp, marg, enabled, cnt, seen_o, seen_sa, novel, last, ch, nxt = sv
    (o_kind, n_codes, codes, counts, pools, totals, has, novel_pool, rewards, o_alpha,
     lapse, keep, adapt, n_actions) = o
    mode, table, pq, q0, temperature, mixture = pol
    l, observe_all, threshold, h, stationary, bits, req = se[:7]
    every, weights, reads_all, kinds = se[7], se[8], se[9], se[10]
    alpha, gamma = ag[7], ag[8]
    s = reset(st, ints, floats, env_mt)
    g = 0.0
    _choices(ch, enabled, valid[s])
    while True:
        explored = uniform(ag_mt) < eps
        if explored:
            a = _explore(s, kind, enabled, ch, valid[s], bank_q, cnt[3], marg, req, info, ctr,
                         ag, ag_mt)
        else:
            a = _greedy(q[s], ch)
        s2, r, term, trunc = step(st, ints, floats, a, env_mt)
        g += r
        if kind > 0 and (observe_all or not explored):
            for i in range(len(kinds)):
                if explored and not reads_all[i]:
                    continue
                seen[i] = True
                if kinds[i] == 0:
                    _outcome(acc[i], s, a, s2, r, term, o_kind, n_codes, codes, counts, pools,
                             totals, has, novel_pool, rewards, o_alpha, lapse, keep, adapt,
                             n_actions, seen_o, seen_sa, novel)
                else:
                    # the choices of choice time (the mask changes only in _flush)
                    _policy(acc[i], s, a, ch, last, mode, table, pq, q0, temperature,
                            mixture, req)
            if _full(cnt, explored, observe_all, l):
                cnt[3] = _flush(acc, seen, logp, marg, enabled, weights, h, stationary, bits,
                                threshold, req)
                cnt[4] += 1
                if cnt[4] % every == 0:
                    n_rec[run] = _record(rec_n[run], rec_m[run], n_rec[run], cnt[0], marg)
        _choices(nxt, enabled, valid[s2])  # the learner bootstraps among these
        target = r if term else r + gamma * q[s2][_greedy(q[s2], nxt)]
        q[s, a] += alpha * (target - q[s, a])
        if term or trunc:
            return g
        s, ch, nxt = s2, nxt, ch


def run_all(kinds, states, env_mts, ag_mts, q0, ag, task, o, pol, se, bank_q, info,
            returns, rec_n, rec_m, n_rec, finals, reset, step):
    """Every run (one per ``kinds`` entry) to its last episode: ``returns[run, episode]``,
    the records ``rec_n``/``rec_m`` (``n_rec`` each) and ``finals`` (pair count, updates).
    ``task = (ints, floats, valid)``: the path's tables and the action validity per state.
    Compiled by :func:`runner` for the argument types at hand (``reset`` and ``step`` as
    first-class functions of :data:`RESET_SIGNATURE` / :data:`STEP_SIGNATURE`, so that the
    compiled code is cached on disk whatever task it runs)."""
    n_runs, episodes = returns.shape
    n_comb = se[5].shape[0]
    for run in range(n_runs):
        kind = kinds[run]
        q = q0.copy()
        st = states[run].copy()
        env_mt, ag_mt = env_mts[run].copy(), ag_mts[run].copy()
        n_parts = len(se[10])
        novel = Dict.empty(key_type=types.int64, value_type=types.float64)
        sv = (np.zeros((n_parts, n_comb)), np.zeros(n_parts, dtype=np.bool_), se[11].copy(),
              se[12].copy(), se[13].copy() if kind > 0 else np.ones(q0.shape[1], np.bool_),
              np.array([0, 0, 0, se[14], 0], dtype=np.int64), np.zeros(o[2].shape[0]),
              np.zeros(q0.shape[0] * q0.shape[1]), novel,
              np.full(q0.shape[0], -1, dtype=np.int64), np.empty(q0.shape[1], np.bool_),
              np.empty(q0.shape[1], np.bool_))
        ctr = np.zeros(2)
        for ep in range(episodes):
            eps = ag[0] if ag[1] < 0.0 else ag[0] + min(1.0, ep / ag[2]) * (ag[1] - ag[0])
            returns[run, ep] = _episode(run, st, env_mt, ag_mt, q, eps, kind, sv, ctr, ag,
                                        task, o, pol, se, bank_q, info, (rec_n, rec_m, n_rec),
                                        reset, step)
        finals[run, 0], finals[run, 1] = sv[5][0], sv[5][4]
        finals_m = sv[3]
        for j in range(len(finals_m)):
            rec_m[run, rec_m.shape[1] - 1, j] = finals_m[j]
