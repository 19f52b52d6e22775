"""``AgentParams.evidence_min_visits`` in :func:`capframe.agent.run_online`: a greedy pair
counts as evidence only once the learner has updated that state that many times online.

A tiny deterministic chain task, a tabular learner with hand-set values (so the trajectory
is known in advance) and an evidence source that records every batch it is given.
"""

from __future__ import annotations

import functools
import random
from collections import Counter

import numpy as np

from capframe.testing import ChainTask
import pytest

from capframe.agent import AgentParams, run_online
from capframe.bank import PolicyBank
from capframe.interfaces import EvidenceSource
from capframe.session import Session
from capframe_plugins.learners.tabular_q import TabularQ, TabularQParams
from capframe_plugins.models.joint import JointCapabilityModel

LEFT, RIGHT = 0, 1


# states 0..4 in a row; start at 0; reward 1 on reaching 4 (terminal), 0 otherwise;
# `left` at 0 stays at 0; time limit `max_steps` (truncated)
Chain = functools.partial(ChainTask, n=5, max_steps=20)


class Recorder(EvidenceSource):
    """No evidence (L = 0); keeps every batch's pairs and step."""

    name = "recorder"

    def __init__(self):
        self.batches = []

    def log_likelihood(self, batch):
        self.batches.append((list(batch.observations), batch.actions.tolist(), batch.step))
        return np.zeros(2)

    @property
    def pairs(self):
        return [(s, a) for obs, acts, _ in self.batches for s, a in zip(obs, acts)]


class RecordingQ(TabularQ):
    """Tabular Q-learning that logs each greedy choice with the number of updates it had
    made in that state before (its own count, independent of the agent's)."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.updates = Counter()
        self.greedy_log: list[tuple[int, int, int]] = []

    def greedy_action(self, observation, enabled=None):
        a = super().greedy_action(observation, enabled)
        self.greedy_log.append((observation, a, self.updates[observation]))
        return a

    def update(self, observation, *args, **kw):
        self.updates[observation] += 1
        super().update(observation, *args, **kw)


def _learner(q, cls=RecordingQ):
    lr = cls(5, 2, TabularQParams(alpha=0.1, gamma=0.95))
    lr.q = [list(row) for row in q]
    return lr


# greedy "right" everywhere (stays so while learning): 0, 1, 2, 3, terminal, per episode
Q_RIGHT = [[0.0, 1.0]] * 4 + [[0.0, 0.0]]
# right at 0, left at 1: 0 -> 1 -> 0 -> ... until truncated (the learned values decay towards
# 0 but stay positive, so the loop never breaks)
Q_LOOP = [[0.0, 1.0], [2.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]


def _run(q, m, episodes, *, epsilon=0.0, batch_length=1, max_steps=20, seed=0, cls=RecordingQ):
    task = Chain(max_steps=max_steps)
    task.reset_index(seed=seed)
    learner = _learner(q, cls)
    rec = Recorder()
    session = Session.from_task(task, JointCapabilityModel(task.capability_space), [rec],
                                threshold=0.5, batch_length=batch_length)
    params = AgentParams(epsilon=epsilon, evidence_min_visits=m, batch_length=batch_length)
    result = run_online(task, learner, session, None, params, episodes, random.Random(seed))
    n_unflushed = len(session._actions)
    session.flush()
    return result, rec, learner, session, n_unflushed


# ---------------------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------------------


def test_default_is_every_pair_and_negative_is_refused():
    assert AgentParams().evidence_min_visits == 0
    assert AgentParams(evidence_min_visits=3).evidence_min_visits == 3
    with pytest.raises(ValueError, match="evidence_min_visits"):
        AgentParams(evidence_min_visits=-1)


# ---------------------------------------------------------------------------------------
# By hand
# ---------------------------------------------------------------------------------------


def test_right_chain_by_hand():
    """Each episode visits 0, 1, 2, 3 once. With m = 2 the first two episodes give no
    evidence; episodes 3 and 4 give all their pairs."""
    result, rec, learner, session, _ = _run(Q_RIGHT, 2, 4)
    assert result.returns == [1.0] * 4 and result.steps == 16
    assert rec.pairs == [(s, RIGHT) for s in (0, 1, 2, 3)] * 2
    assert [b[2] for b in rec.batches] == list(range(8))  # batch.step counts used pairs
    assert session.n_evidence == 8
    assert len(result.estimates) == 1 + 8  # the prior, then one per batch of l = 1
    # the learner still learned from every step, evidence or not
    assert learner.visits == [4, 4, 4, 4, 0]


def test_right_chain_without_the_option_uses_every_pair():
    result, rec, _, session, _ = _run(Q_RIGHT, 0, 4)
    assert rec.pairs == [(s, RIGHT) for s in (0, 1, 2, 3)] * 4
    assert session.n_evidence == 16 and result.steps == 16


@pytest.mark.parametrize("m, expected", [
    (0, 14),
    # episode 1: state 0 at steps 1, 3, 5, 7 (seen 0, 1, 2, 3 times before); state 1 at
    # steps 2, 4, 6 (0, 1, 2 times): steps 5, 6, 7 pass; episode 2: all 7 steps pass
    (2, [(0, RIGHT), (1, LEFT), (0, RIGHT)] + [(0, RIGHT), (1, LEFT)] * 3 + [(0, RIGHT)]),
    (10, []),
])
def test_loop_by_hand(m, expected):
    result, rec, learner, _, _ = _run(Q_LOOP, m, 2, max_steps=7)
    assert result.steps == 14 and result.returns == [0.0, 0.0]
    trajectory = [(0, RIGHT), (1, LEFT)] * 3 + [(0, RIGHT)]
    assert [(s, a) for s, a, _ in learner.greedy_log] == trajectory * 2  # the loop held
    if isinstance(expected, int):
        assert rec.pairs == trajectory * 2 and len(rec.pairs) == expected
    else:
        assert rec.pairs == expected


def test_loop_m4_pairs_are_the_tail_of_episode_two():
    """m = 4: visits before each step of episode 2 are state 0: 4, state 1: 3, state 0: 5,
    state 1: 4, 0: 6, 1: 5, 0: 7; so steps 1, 3, 4, 5, 6, 7 of episode 2 pass."""
    _, rec, _, _, _ = _run(Q_LOOP, 4, 2, max_steps=7)
    assert rec.pairs == [(0, RIGHT), (0, RIGHT), (1, LEFT), (0, RIGHT), (1, LEFT), (0, RIGHT)]


# ---------------------------------------------------------------------------------------
# Against the learner's own update counts
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("m", [0, 1, 3, 6])
@pytest.mark.parametrize("q", [Q_RIGHT, Q_LOOP], ids=["right", "loop"])
@pytest.mark.parametrize("batch_length", [1, 4])
def test_no_pair_before_the_states_m_plus_first_visit(m, q, batch_length):
    result, rec, learner, session, n_unflushed = _run(q, m, 5, max_steps=9,
                                                      batch_length=batch_length)
    expected = [(s, a) for s, a, n in learner.greedy_log if n >= m]
    assert rec.pairs == expected
    assert session.n_evidence == len(expected)
    # batches of l pairs (the last, flushed one may be shorter)
    sizes = [len(b[1]) for b in rec.batches]
    assert all(x == batch_length for x in sizes[:-1] if sizes)
    assert len(result.estimates) == 1 + len(expected) // batch_length
    assert n_unflushed == len(expected) % batch_length
    if m == 0:
        assert len(expected) == result.steps  # epsilon = 0: every step is evidence
    # per state, every greedy visit but the first m is evidence
    seen = Counter(s for s, _ in rec.pairs)
    for s in {x for x, _, _ in learner.greedy_log}:
        visits = sum(1 for x, _, _ in learner.greedy_log if x == s)
        assert seen[s] == max(0, visits - m)


@pytest.mark.parametrize("m", [0, 2, 5])
def test_exploratory_steps_count_as_visits_but_never_as_evidence(m):
    """With epsilon > 0, random steps are never evidence, but they are learner updates, so
    they count towards a state's visits."""
    result, rec, learner, _, _ = _run(Q_RIGHT, m, 30, epsilon=0.3, max_steps=12, seed=3)
    assert len(learner.greedy_log) < result.steps  # some steps were exploratory
    expected = [(s, a) for s, a, n in learner.greedy_log if n >= m]
    assert rec.pairs == expected
    assert sum(learner.updates.values()) == result.steps
    if m:
        assert len(expected) < len(learner.greedy_log)  # the option removed some
    # the same seed gives the same run
    _, rec2, _, _, _ = _run(Q_RIGHT, m, 30, epsilon=0.3, max_steps=12, seed=3)
    assert rec2.pairs == rec.pairs


def test_guided_advice_is_never_evidence():
    task = Chain(max_steps=6)
    task.reset_index(seed=0)
    space = task.capability_space
    policies = [_learner(Q_RIGHT, TabularQ), _learner(Q_RIGHT, TabularQ)]
    bank = PolicyBank(space, task.action_names, policies, _learner(Q_RIGHT, TabularQ))
    rec = Recorder()
    session = Session.from_task(task, JointCapabilityModel(space), [rec], bank=bank,
                                batch_length=1)
    params = AgentParams(epsilon=1.0, advice=1.0, advice_decay=10_000, evidence_min_visits=0)
    result = run_online(task, _learner(Q_RIGHT), session, bank, params, 3,
                        random.Random(0), guided=True)
    assert result.returns == [1.0] * 3  # the advice (always right) reached the goal
    session.flush()
    assert rec.batches == [] and session.n_evidence == 0


def test_rl_agent_without_a_session_ignores_the_option():
    task = Chain(max_steps=9)
    task.reset_index(seed=0)
    learner = _learner(Q_RIGHT)
    params = AgentParams(epsilon=0.0, evidence_min_visits=3)
    result = run_online(task, learner, None, None, params, 3, random.Random(0))
    assert result.returns == [1.0] * 3 and result.estimates == [] and result.steps == 12
