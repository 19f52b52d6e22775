"""The paper's agents on top of any :class:`Learner` and a :class:`Session`.

* ``rl``: Q-learning alone, epsilon-greedy over all actions.
* ``rlc``: plus capability estimation; the learner acts, explores and bootstraps only among
  the enabled actions.
* ``rlc-kexp``: plus capability-guided exploration (paper Alg. 2): an exploratory step takes,
  with probability ``k(n) = k * max(0, 1 - n / k_decay)``, the pre-trained greedy action
  ``argmax q*(s, . | c_hat)`` for the current estimate ``c_hat`` (each capability present iff
  its marginal >= d), among enabled actions, ``n`` counting the advice taken so far; otherwise a
  random enabled action. Neither kind of exploratory action is evidence.

All three start from the same value function, taken from the policy bank (``init``).
"""

from __future__ import annotations

import math
import random

import attrs

from capframe.bank import PolicyBank
from capframe.interfaces import Learner, Task
from capframe.session import Session
from capframe.validators import at_least_one, non_negative, open_unit_interval, unit_interval

AGENTS = ("rl", "rlc", "rlc-kexp")


def _epsilon_final(instance, attribute, value):
    if value != -1.0 and not 0.0 <= value <= 1.0:
        raise ValueError(f"epsilon_final must be -1 (constant epsilon) or lie in [0, 1], "
                         f"got {value!r}")
INITS = ("random", "all-capable")


@attrs.frozen
class AgentParams:
    """Online learning and estimation (paper §VI-B; defaults: navigation, Fig. 2b)."""

    epsilon: float = attrs.field(default=0.4, validator=unit_interval)
    """Exploration rate of epsilon-greedy."""
    epsilon_final: float = attrs.field(default=-1.0, validator=_epsilon_final)
    """If in [0, 1]: epsilon decays linearly to this over ``epsilon_decay_episodes``; the
    default (-1) keeps epsilon constant, as in the paper."""
    epsilon_decay_episodes: int = attrs.field(default=0, validator=non_negative)
    """Episodes over which epsilon decays (with ``epsilon_final``)."""
    k: float = attrs.field(default=0.75, validator=unit_interval)
    """Initial probability of taking the pre-trained advice when exploring (Alg. 2)."""
    k_decay: int = attrs.field(default=2000, validator=at_least_one)
    """Advice steps over which k decays linearly to 0 (Alg. 2's d(n))."""
    prior: float = attrs.field(default=0.8, validator=open_unit_interval)
    """Prior probability of each capability, independently."""
    threshold: float = attrs.field(default=0.5, validator=unit_interval)
    """d: an action is enabled when all its capabilities have marginal >= d."""
    batch_length: int = attrs.field(default=10, validator=at_least_one)
    """l: evidence pairs per posterior update."""
    probe: float = attrs.field(default=0.1, validator=unit_interval)
    """A way back from a wrong mask (``rlc``, ``rlc-kexp``): the probability that an
    exploratory step tries a *masked* (valid) action instead, ``probe / (1 + probes /
    probe_decay)`` (decaying with the probes made so far, never quite to 0). Only where
    trying it can tell something (``Session.informativeness``: the outcome source's
    measure of how differently the simulated persons respond there, at least 0.05), the
    action drawn with weight that times the uncertainty (binary entropy) of its requirement
    being met under the current marginals, so the least certain capability is tested first.
    Its outcome is evidence (outcome source); as an exploratory step it is never policy
    evidence. 0: never (the paper)."""
    probe_decay: int = attrs.field(default=200, validator=at_least_one)
    """Probes after which the probing probability has halved."""
    evidence_min_visits: int = attrs.field(default=0, validator=non_negative)
    """A greedy pair counts as evidence only once the learner has updated its values in that
    state this many times online: only actions of the *improved* policy, not ones inherited
    from the initial value function. 0 (default) is the paper's Alg. 1: every
    non-exploratory pair counts. Needs hashable observations (a discrete state index)."""

    def __attrs_post_init__(self):
        if (self.epsilon_final != -1.0) != (self.epsilon_decay_episodes > 0):
            raise ValueError("epsilon_final and epsilon_decay_episodes go together: set both "
                             "(linear decay) or neither (constant epsilon, the paper)")

    def epsilon_at(self, episode: int) -> float:
        if 0.0 <= self.epsilon_final <= 1.0 and self.epsilon_decay_episodes > 0:
            f = min(1.0, episode / self.epsilon_decay_episodes)
            return self.epsilon + f * (self.epsilon_final - self.epsilon)
        return self.epsilon


@attrs.define(eq=False)
class OnlineResult:
    returns: list[float]
    """Undiscounted return per episode."""
    estimates: list[tuple[int, tuple[float, ...]]]
    """``(evidence pairs used, marginals)`` at the start and after each update."""
    steps: int = 0


def run_online(task: Task, learner: Learner, session: Session | None, bank: PolicyBank | None,
               params: AgentParams, episodes: int, rng: random.Random, *, guided: bool = False,
               record_every: int = 1, changes=()) -> OnlineResult:
    """Run ``episodes`` episodes of online learning. ``session=None`` is the ``rl`` agent.
    With a task that declares action validity, every choice (greedy, random, advice, probe)
    and every bootstrap is among the actions both valid and enabled (a probe: valid and
    masked). ``changes``: ``[(episode, combination)]``, the person's combination from that
    episode on."""
    n_actions = task.action_space.n
    all_actions = list(range(n_actions))
    enabled = session.enabled_actions if session is not None else all_actions
    available = _available_actions(task)
    valid_of = task.valid_actions if getattr(task, "has_action_validity", False) else None
    schedule = dict(changes)
    probe0 = params.probe if session is not None else 0.0
    probe_decay = params.probe_decay
    probes = 0
    masked_cache: dict = {}
    observe_all = session is not None and session.wants_exploratory
    estimates = []
    if session is not None:
        estimates.append((0, tuple(float(m) for m in session.marginals)))
    returns = []
    advice = 0
    updates = 0
    total_steps = 0
    k0, k_decay = params.k, params.k_decay
    rand = rng.random
    min_visits = params.evidence_min_visits
    visits: dict = {}
    greedy = learner.greedy_action
    update = learner.update
    step = task.step_index
    # what a detector sees, asked for only when a source reads it (Task.cues)
    cues = task.cues if session is not None and session.wants_extras else None
    for ep in range(episodes):
        eps = params.epsilon_at(ep)
        if ep in schedule:
            task.set_capabilities(schedule[ep])  # takes effect at this reset
        s = task.reset_index()
        g = 0.0
        while True:
            choices = enabled if available is None else available(enabled, s)
            if rand() < eps:
                explore = True
                kk = k0 * (1.0 - advice / k_decay) if advice < k_decay else 0.0
                if probe0 and len(enabled) < n_actions and \
                        rand() * (1.0 + probes / probe_decay) < probe0:
                    a = _probe(session, s, enabled, valid_of, masked_cache, rand)
                    if a is None:
                        a = choices[int(rand() * len(choices))]
                    else:
                        probes += 1
                elif guided and kk > 0.0 and rand() < kk:
                    a = bank.greedy_action(session.estimate, s, choices)
                    advice += 1
                else:
                    a = choices[int(rand() * len(choices))]
            else:
                explore = False
                a = greedy(s, choices)
            s2, r, terminated, truncated = step(a)
            g += r
            total_steps += 1
            if min_visits:
                n_s = visits.get(s, 0)
                visits[s] = n_s + 1
                informative = n_s >= min_visits
            else:
                informative = True
            # a greedy pair is evidence for every source; an exploratory step (or a greedy
            # pair of a state not yet improved, evidence_min_visits) only for the sources
            # that read exploratory steps
            evidence = informative and not explore
            if session is not None and (evidence or observe_all):
                done = session.observe(s, a, not evidence, choices, cues() if cues else None,
                                       next_observation=s2, reward=r, terminated=terminated,
                                       truncated=truncated)
                if done:
                    enabled = session.enabled_actions
                    updates += 1
                    if updates % record_every == 0:
                        record = (session.n_evidence, tuple(float(m) for m in session.marginals))
                        if estimates[-1][0] == record[0]:
                            # an update from exploratory steps alone (a source reads them):
                            # one record per evidence step, the latest
                            estimates[-1] = record
                        else:
                            estimates.append(record)
            if available is not None:
                nxt = available(enabled, s2)
            else:
                nxt = None if session is None else enabled
            update(s, a, r, s2, terminated, truncated, nxt)
            if terminated or truncated:
                break
            s = s2
        returns.append(g)
    if session is not None and estimates[-1][0] != session.n_evidence and \
            session.n_updates and updates % record_every:
        # with record_every > 1 the last update may be unrecorded: keep the final estimate
        estimates.append((session.n_evidence, tuple(float(m) for m in session.marginals)))
    return OnlineResult(returns, estimates, total_steps)


PROBE_MIN_INFORMATIVENESS = 0.05
"""A masked action is probed in a state only where the simulated persons' outcomes of it
differ by at least this much (total variation): elsewhere its outcome tells nothing."""


def _probe(session: Session, state, enabled, valid_of, cache: dict, rand) -> int | None:
    """A masked (and valid) action to try in ``state``, drawn with weight the uncertainty of
    its requirement being met (binary entropy under the current marginals, plus a little, so
    that a confident mask is still tested now and then) times how much its outcome here can
    tell (:meth:`Session.informativeness`). None when no masked action is worth trying
    here (none masked, or its outcome is the same for every combination)."""
    valid = valid_of(state) if valid_of is not None else None
    key = (session.estimate, valid)
    masked = cache.get(key)
    if masked is None:
        on = set(enabled)
        masked = [a for a in (valid if valid is not None else range(session.n_actions))
                  if a not in on]
        cache[key] = masked
    if not masked:
        return None
    info = [session.informativeness(state, a) for a in masked]
    if max(info) < PROBE_MIN_INFORMATIVENESS:
        return None
    marg = session.marginals.tolist()
    req = session.requirements
    weights = []
    for a, v in zip(masked, info):
        p = math.prod(m for m, needed in zip(marg, req[a]) if needed)
        h = 0.0 if p <= 0.0 or p >= 1.0 else -(p * math.log(p) + (1 - p) * math.log(1 - p))
        weights.append((h + 0.01) * v)
    u = rand() * sum(weights)
    for a, w in zip(masked, weights):
        u -= w
        if u <= 0.0:
            return a
    return masked[-1]


def _available_actions(task: Task):
    """For a task with action validity: ``f(enabled, state) -> list`` of the actions both
    enabled and valid, cached per (enabled list, valid tuple); None for other tasks. If the
    mask leaves no valid action, the valid actions are used (the robot must act)."""
    if not getattr(task, "has_action_validity", False):
        return None
    valid_of = task.valid_actions
    cache: dict = {}

    def available(enabled, state):
        valid = valid_of(state)
        if valid is None:
            return enabled
        key = (id(enabled), valid)
        out = cache.get(key)
        if out is None:
            vs = set(valid)
            out = [a for a in enabled if a in vs] or sorted(vs)
            cache[key] = out
        return out

    return available


@attrs.frozen
class PretrainParams:
    """Pre-training in simulation (paper §V-B): epsilon-greedy Q-learning with a known person."""

    episodes: int = attrs.field(default=3000, validator=at_least_one)
    """Episodes per capability combination."""
    random_episodes: int = attrs.field(default=0, validator=non_negative)
    """Episodes of the random-capability policy (0: ``episodes`` x number of combinations)."""
    epsilon_start: float = attrs.field(default=1.0, validator=unit_interval)
    """Exploration at the first pre-training episode."""
    epsilon_end: float = attrs.field(default=0.1, validator=unit_interval)
    """Exploration at the last, reached linearly."""
    bank: str = ""
    """Path of a saved bank to load instead of pre-training (``capframe pretrain`` writes it)."""


def pretrain_policy(task: Task, learner: Learner, params: PretrainParams, episodes: int,
                    rng: random.Random) -> Learner:
    """Epsilon-greedy Q-learning with linearly decaying epsilon; returns the learner."""
    n = task.action_space.n
    everything = list(range(n))
    available = _available_actions(task)
    e0, e1 = params.epsilon_start, params.epsilon_end
    rand = rng.random
    greedy, update, step = learner.greedy_action, learner.update, task.step_index
    for ep in range(episodes):
        eps = e0 + (e1 - e0) * (ep / max(1, episodes - 1))
        s = task.reset_index()
        while True:
            if available is None:
                a = int(rand() * n) if rand() < eps else greedy(s)
                s2, r, terminated, truncated = step(a)
                update(s, a, r, s2, terminated, truncated)
            else:
                choices = available(everything, s)
                a = choices[int(rand() * len(choices))] if rand() < eps else greedy(s, choices)
                s2, r, terminated, truncated = step(a)
                update(s, a, r, s2, terminated, truncated, available(everything, s2))
            if terminated or truncated:
                break
            s = s2
    return learner


def greedy_return(task: Task, learner: Learner, episodes: int, seed: int,
                  enabled=None) -> float:
    """Mean undiscounted return of the greedy policy (evaluation, no learning)."""
    total = 0.0
    available = _available_actions(task)
    base = enabled if enabled is not None else list(range(task.action_space.n))
    task.reset_index(seed=seed)
    for ep in range(episodes):
        s = task.reset_index() if ep else task.reset_index(seed=seed)
        while True:
            choices = enabled if available is None else available(base, s)
            s, r, terminated, truncated = task.step_index(learner.greedy_action(s, choices))
            total += r
            if terminated or truncated:
                break
    return total / episodes
