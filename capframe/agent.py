"""The paper's agents on top of any :class:`Learner` and a :class:`Session`.

* ``rl``: Q-learning alone, epsilon-greedy over all actions.
* ``rlc``: plus capability estimation; the learner acts, explores and bootstraps only among
  the enabled actions.
* ``rlc-kexp``: plus capability-guided exploration (paper Alg. 2): an exploratory step takes,
  with probability ``advice * max(0, 1 - n / advice_decay)``, the pre-trained greedy action
  ``argmax q*(s, . | c_hat)`` for the current estimate ``c_hat`` (each capability present iff
  its marginal >= d), among enabled actions, ``n`` counting the advice taken so far; otherwise a
  random enabled action. Neither kind of exploratory action is evidence.

All three start from the same value function, taken from the policy bank (``init``).

Pre-training, online runs and evaluation share one loop, :func:`rollout`: choose (greedy, or
with probability epsilon an :class:`Explorer`'s action), act, let the session observe, learn.
"""

from __future__ import annotations

import math
import random
import warnings
from collections.abc import Callable
from typing import Protocol

import attrs
from attrs.validators import optional

from capframe.bank import COMBINATION_SETS, PolicyBank
from capframe.interfaces import Learner, Task
from capframe.session import Session
from capframe.trace import Trace
from capframe.validators import (at_least_one, non_negative, one_of, open_unit_interval,
                                 unit_interval)

AGENTS = ("rl", "rlc", "rlc-kexp")
INITS = ("random", "all-capable")


def _epsilon_final(instance, attribute, value):
    if value != -1 and not 0.0 <= value <= 1.0:  # -1: the old marker (AgentParams.__init__)
        raise ValueError(f"epsilon_final must lie in [0, 1] (omit the key for constant "
                         f"epsilon), got {value!r}")


@attrs.frozen(init=False)
class AgentParams:
    """Online learning and estimation (paper §VI-B; defaults: navigation, Fig. 2b)."""

    renamed_keys = {"k": "advice", "k_decay": "advice_decay"}
    """Old config keys, still accepted: ``k`` clashed with the number of capabilities."""

    epsilon: float = attrs.field(default=0.4, validator=unit_interval)
    """Exploration rate of epsilon-greedy."""
    epsilon_final: float | None = attrs.field(default=None, validator=optional(_epsilon_final))
    """If set (in [0, 1]): epsilon decays linearly to this over ``epsilon_decay_episodes``;
    absent (None, the default), epsilon stays constant, as in the paper."""
    epsilon_decay_episodes: int = attrs.field(default=0, validator=non_negative)
    """Episodes over which epsilon decays (with ``epsilon_final``)."""
    advice: float = attrs.field(default=0.75, validator=unit_interval)
    """``rlc-kexp``: initial probability that an exploratory step takes the pre-trained
    advice (Alg. 2's k)."""
    advice_decay: int = attrs.field(default=2000, validator=at_least_one)
    """Advice steps over which the advice probability falls linearly to 0 (Alg. 2's d(n))."""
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
    trying it can tell something (``Session.informativeness`` at least
    :data:`PROBE_MIN_INFORMATIVENESS`), the action drawn with weight that times the
    uncertainty (binary entropy) of its requirement being met under the current marginals,
    so the least certain capability is tested first. Its outcome is evidence (outcome
    source); as an exploratory step it is never policy evidence. 0: never (the paper)."""
    probe_decay: int = attrs.field(default=200, validator=at_least_one)
    """Probes after which the probing probability has halved."""
    evidence_min_visits: int = attrs.field(default=0, validator=non_negative)
    """A greedy pair counts as evidence only once the learner has updated its values in that
    state this many times online: only actions of the *improved* policy, not ones inherited
    from the initial value function. 0 (default) is the paper's Alg. 1: every
    non-exploratory pair counts. Needs hashable observations (a discrete state index)."""

    def __init__(self, *args, k: float | None = None, k_decay: int | None = None, **kwargs):
        for old, value in (("k", k), ("k_decay", k_decay)):
            if value is not None:  # the old names
                new = self.renamed_keys[old]
                if new in kwargs:
                    raise TypeError(f"give {new} or its old name {old}, not both")
                kwargs[new] = value
        if kwargs.get("epsilon_final") == -1:
            warnings.warn("[agent] epsilon_final = -1 is deprecated: omit the key for constant "
                          "epsilon", FutureWarning, stacklevel=2)
            kwargs["epsilon_final"] = None
        self.__attrs_init__(*args, **kwargs)

    def __attrs_post_init__(self):
        if (self.epsilon_final is not None) != (self.epsilon_decay_episodes > 0):
            raise ValueError("epsilon_final and epsilon_decay_episodes go together: set both "
                             "(linear decay) or neither (constant epsilon, the paper)")

    k = property(lambda self: self.advice, doc="The old name of :attr:`advice`.")
    k_decay = property(lambda self: self.advice_decay, doc="The old name of :attr:`advice_decay`.")

    def epsilon_at(self, episode: int) -> float:
        if self.epsilon_final is None:
            return self.epsilon
        f = min(1.0, episode / self.epsilon_decay_episodes)
        return self.epsilon + f * (self.epsilon_final - self.epsilon)


# -- the one loop --------------------------------------------------------------------------


class Explorer(Protocol):
    """What :func:`rollout` asks when it explores. ``rng`` is the run's one stream: the loop
    draws ``rng.random() < epsilon(episode)`` before every choice, ``action`` from it too."""

    rng: random.Random

    def epsilon(self, episode: int) -> float:
        """The exploration rate of ``episode``."""

    def action(self, state, choices, enabled) -> int:
        """An exploratory action: ``choices`` are the actions allowed in ``state`` (None:
        all), ``enabled`` the current mask (or :func:`rollout`'s ``actions``)."""


class Observer(Protocol):
    """The estimator's side of an online run: sees every step, may change the mask."""

    enabled: list[int]  # read again whenever observe returns True

    def observe(self, state, action, explored, choices, next_state, reward, terminated,
                truncated) -> bool:
        """Record one step; True when the mask may have changed."""


@attrs.define(eq=False)
class Rollout:
    returns: list[float]
    """Undiscounted return per episode."""
    steps: int
    """Environment steps taken."""
    total_reward: float
    """Every reward summed in the order received."""


def rollout(task: Task, learner: Learner, episodes: int, *, explorer: Explorer | None = None,
            learn: bool = True, observer: Observer | None = None, actions=None,
            before_episode: Callable[[int], None] | None = None,
            seed: int | None = None) -> Rollout:
    """Run ``episodes`` episodes: in each step, choose (with probability
    ``explorer.epsilon(episode)`` the explorer's action, else the learner's greedy one),
    act, let ``observer`` see the step, and (``learn``) update the learner. Without an
    explorer no random number is drawn (evaluation).

    The actions the agent may take in a state (``choices``): ``observer.enabled`` (or
    ``actions``; None: all, handed on as None), and of those the ones valid there, for a
    task that declares action validity. The learner bootstraps among the next state's
    choices where there is a mask or validity, else it is handed None.
    ``before_episode(episode)`` runs before each reset; ``seed`` seeds the first reset."""
    available = _available_actions(task)
    everything = list(range(task.action_space.n))
    masked = observer is not None
    enabled = observer.enabled if masked else actions
    base = enabled if enabled is not None else everything
    explores = explorer is not None
    rand = explorer.rng.random if explores else None
    explore = explorer.action if explores else None
    epsilon = explorer.epsilon if explores else _zero
    greedy, step, reset = learner.greedy_action, task.step_index, task.reset_index
    update = learner.update if learn else None
    observe = observer.observe if masked else None
    returns, steps, total = [], 0, 0.0
    for ep in range(episodes):
        eps = epsilon(ep)
        if before_episode is not None:
            before_episode(ep)
        s = reset(seed=seed) if seed is not None and not ep else reset()
        g = 0.0
        while True:
            choices = enabled if available is None else available(base, s)
            if explores and rand() < eps:
                explored = True
                a = explore(s, choices, enabled)
            else:
                explored = False
                a = greedy(s, choices)
            s2, r, terminated, truncated = step(a)
            g += r
            total += r
            steps += 1
            if masked and observe(s, a, explored, choices, s2, r, terminated, truncated):
                enabled = base = observer.enabled
            if update is not None:
                if available is not None:
                    nxt = available(base, s2)
                else:
                    nxt = enabled if masked else None
                update(s, a, r, s2, terminated, truncated, nxt)
            if terminated or truncated:
                break
            s = s2
        returns.append(g)
    return Rollout(returns, steps, total)


def _zero(episode: int) -> float:
    return 0.0


# -- exploration ---------------------------------------------------------------------------


def uniform(rand, choices) -> int:
    """An action drawn uniformly from ``choices``, with one ``rand()``."""
    return choices[int(rand() * len(choices))]


class EpsilonGreedy:
    """Explore with probability ``schedule(episode)``: the first of ``moves`` that fires
    (each ``move(state, choices, enabled) -> action or None``), else an action drawn
    uniformly from the choices (None: all ``n_actions``)."""

    def __init__(self, rng: random.Random, schedule: Callable[[int], float], n_actions: int,
                 moves=()):
        self.rng, self.epsilon, self.moves = rng, schedule, tuple(moves)
        self._rand = rng.random
        self._everything = list(range(n_actions))

    def action(self, state, choices, enabled) -> int:
        for move in self.moves:
            a = move(state, choices, enabled)
            if a is not None:
                return a
        return uniform(self._rand, self._everything if choices is None else choices)


class Probing:
    """With a mask, an exploratory step tries a masked (valid) action with probability
    ``probe / (1 + probes / probe_decay)`` (:attr:`AgentParams.probe`); where none is worth
    trying, a uniform choice instead."""

    def __init__(self, rng: random.Random, session: Session, n_actions: int, probe: float,
                 probe_decay: int, valid_of):
        self.rand, self.session, self.valid_of = rng.random, session, valid_of
        self.n_actions, self.probe, self.probe_decay = n_actions, probe, probe_decay
        self.probes = 0
        self.cache: dict = {}

    def __call__(self, state, choices, enabled):
        rand = self.rand
        if len(enabled) < self.n_actions and \
                rand() * (1.0 + self.probes / self.probe_decay) < self.probe:
            a = _probe(self.session, state, enabled, self.valid_of, self.cache, rand)
            if a is None:
                return uniform(rand, choices)
            self.probes += 1
            return a
        return None


class Advice:
    """Alg. 2: an exploratory step takes the bank's greedy action for the current estimate
    with probability ``advice * max(0, 1 - n / advice_decay)``, ``n`` the advice taken."""

    def __init__(self, rng: random.Random, session: Session, bank: PolicyBank, advice: float,
                 advice_decay: int):
        self.rand, self.session, self.bank = rng.random, session, bank
        self.p0, self.decay, self.taken = advice, advice_decay, 0

    def __call__(self, state, choices, enabled):
        p = self.p0 * (1.0 - self.taken / self.decay) if self.taken < self.decay else 0.0
        if p > 0.0 and self.rand() < p:
            self.taken += 1
            return self.bank.greedy_action(self.session.estimate, state, choices)
        return None


def online_explorer(task: Task, session: Session | None, bank: PolicyBank | None,
                    params: AgentParams, rng: random.Random, guided: bool) -> EpsilonGreedy:
    """The agents' exploration: epsilon-greedy (``params.epsilon_at``); with a session,
    probing first, then (``guided``, ``rlc-kexp``) the advice."""
    n = task.action_space.n
    moves = []
    if session is not None and params.probe:
        valid_of = task.valid_actions if getattr(task, "has_action_validity", False) else None
        moves.append(Probing(rng, session, n, params.probe, params.probe_decay, valid_of))
    if guided:
        moves.append(Advice(rng, session, bank, params.advice, params.advice_decay))
    return EpsilonGreedy(rng, params.epsilon_at, n, moves)


# -- online runs ---------------------------------------------------------------------------


@attrs.define(eq=False)
class OnlineResult:
    returns: list[float]
    """Undiscounted return per episode."""
    estimates: Trace | list
    """``(evidence pairs used, marginals)`` at the start and after each update (a
    :class:`~capframe.trace.Trace`; empty list without a session)."""
    steps: int = 0


class _Estimation:
    """The session as :func:`rollout`'s observer: which steps are evidence, and the record
    of the estimates (every ``record_every``-th update)."""

    def __init__(self, task: Task, session: Session, params: AgentParams, record_every: int):
        self.session, self.record_every = session, record_every
        self.enabled = session.enabled_actions
        self.observe_all = session.wants_exploratory
        self.min_visits = params.evidence_min_visits
        self.visits: dict = {}
        self.updates = 0
        # what a detector sees, asked for only when a source reads it (Task.cues)
        self.cues = task.cues if session.wants_extras else None
        self.estimates = [(0, tuple(float(m) for m in session.marginals))]

    def _record(self):
        return (self.session.n_evidence, tuple(float(m) for m in self.session.marginals))

    def observe(self, s, a, explored, choices, s2, r, terminated, truncated) -> bool:
        if self.min_visits:
            n_s = self.visits.get(s, 0)
            self.visits[s] = n_s + 1
            informative = n_s >= self.min_visits
        else:
            informative = True
        # a greedy pair is evidence for every source; an exploratory step (or a greedy pair
        # of a state not yet improved, evidence_min_visits) only for the sources that read
        # exploratory steps
        evidence = informative and not explored
        if not (evidence or self.observe_all):
            return False
        session, cues = self.session, self.cues
        if not session.observe(s, a, not evidence, choices, cues() if cues else None,
                               next_observation=s2, reward=r, terminated=terminated,
                               truncated=truncated):
            return False
        self.enabled = session.enabled_actions
        self.updates += 1
        if self.updates % self.record_every == 0:
            record = self._record()
            if self.estimates[-1][0] == record[0]:
                # an update from exploratory steps alone (a source reads them): one record
                # per evidence step, the latest
                self.estimates[-1] = record
            else:
                self.estimates.append(record)
        return True

    def finish(self) -> list:
        """The estimates, with the final one even when it fell between records."""
        session = self.session
        if self.estimates[-1][0] != session.n_evidence and session.n_updates and \
                self.updates % self.record_every:
            self.estimates.append(self._record())
        return Trace.of(self.estimates)


def run_online(task: Task, learner: Learner, session: Session | None, bank: PolicyBank | None,
               params: AgentParams, episodes: int, rng: random.Random, *, guided: bool = False,
               record_every: int = 1, changes=()) -> OnlineResult:
    """Run ``episodes`` episodes of online learning. ``session=None`` is the ``rl`` agent.
    With a task that declares action validity, every choice (greedy, random, advice, probe)
    and every bootstrap is among the actions both valid and enabled (a probe: valid and
    masked). ``changes``: ``[(episode, combination)]``, the person's combination from that
    episode on."""
    schedule = dict(changes)

    def person_changes(ep):
        if ep in schedule:
            task.set_capabilities(schedule[ep])  # takes effect at this reset

    observer = _Estimation(task, session, params, record_every) if session is not None \
        else None
    out = rollout(task, learner, episodes,
                  explorer=online_explorer(task, session, bank, params, rng, guided),
                  observer=observer, actions=list(range(task.action_space.n)),
                  before_episode=person_changes if schedule else None)
    estimates = observer.finish() if observer is not None else []
    return OnlineResult(out.returns, estimates, out.steps)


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


# -- pre-training and evaluation -----------------------------------------------------------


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
    combinations: str = attrs.field(default="auto", validator=one_of(COMBINATION_SETS))
    """Which persons get a policy: ``all`` (every combination, the paper), ``designed`` (the
    persons that cover each action's requirement patterns, ``k + 2`` when every action needs
    one capability; another combination is advised by the nearest one's policy) or ``auto``
    (``all`` up to 64 combinations, else ``designed``)."""


def pretrain_policy(task: Task, learner: Learner, params: PretrainParams, episodes: int,
                    rng: random.Random) -> Learner:
    """Epsilon-greedy Q-learning with linearly decaying epsilon; returns the learner."""
    e0, e1 = params.epsilon_start, params.epsilon_end

    def schedule(ep):
        return e0 + (e1 - e0) * (ep / max(1, episodes - 1))

    rollout(task, learner, episodes,
            explorer=EpsilonGreedy(rng, schedule, task.action_space.n))
    return learner


def greedy_return(task: Task, learner: Learner, episodes: int, seed: int,
                  enabled=None) -> float:
    """Mean undiscounted return of the greedy policy (evaluation, no learning)."""
    task.reset_index(seed=seed)
    out = rollout(task, learner, episodes, learn=False, actions=enabled, seed=seed)
    return out.total_reward / episodes
