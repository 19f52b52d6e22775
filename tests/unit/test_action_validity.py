"""Tasks that declare which actions are valid where: choices, bootstraps and evidence masks
use only actions that are valid *and* enabled."""

from __future__ import annotations

import random

import numpy as np

from capframe.agent import AgentParams, PretrainParams, pretrain_policy, run_online
from capframe.capabilities import CapabilitySpace
from capframe.interfaces import EvidenceSource
from capframe.session import Session
from capframe.testing import ChainTask
from capframe_plugins.learners.tabular_q import TabularQ, TabularQParams
from capframe_plugins.models.joint import JointCapabilityModel

WALK = (0, 1)
WALK_OR_JUMP = (0, 1, 2)


class JumpChain(ChainTask):
    """The chain, plus ``jump`` (straight to the end) that is valid only in state 2."""

    action_names = ("left", "right", "jump")
    action_requirements = ((), (), ())
    has_action_validity = True

    def __init__(self, capabilities=None):
        super().__init__(capabilities, n=5, max_steps=20)
        import gymnasium as gym

        self.action_space = gym.spaces.Discrete(3)
        self.taken: list[tuple[int, int]] = []

    def valid_actions(self, state_index):
        return WALK_OR_JUMP if state_index == 2 else WALK

    def step_index(self, action):
        self.taken.append((self.pos, action))
        if action == 2:
            assert self.pos == 2, f"jump taken in state {self.pos}, where it is invalid"
            self.pos = self.n - 1
            self.t += 1
            return self.pos, 1.0, True, False
        return super().step_index(action)


def test_random_exploration_and_greedy_choice_use_only_valid_actions():
    task = JumpChain(capabilities=0)
    task.reset_index(seed=1)
    learner = TabularQ(5, 3)
    learner.q = [[0.0, 0.0, 9.0] for _ in range(5)]  # jump looks best everywhere
    run_online(task, learner, None, None, AgentParams(epsilon=0.5), 200, random.Random(2))
    states_jumped = {s for s, a in task.taken if a == 2}
    assert states_jumped == {2}  # tried, but only where valid
    assert any(a == 0 for s, a in task.taken) and any(a == 1 for s, a in task.taken)


def test_bootstrap_never_uses_an_invalid_next_action():
    task = JumpChain(capabilities=0)
    task.reset_index(seed=0)
    learner = TabularQ(5, 3, TabularQParams(alpha=1.0, gamma=0.5))
    learner.q = [[0.0, 1.0, 0.0], [0.0, 0.0, 100.0]] + [[0.0] * 3 for _ in range(3)]
    run_online(task, learner, None, None, AgentParams(epsilon=0.0), 1, random.Random(0))
    # first step: right from 0 to 1; with alpha = 1 the target is r + gamma * max over the
    # valid actions of state 1 (left, right: 0), not the invalid jump's 100
    assert task.taken[0] == (0, 1)
    assert learner.q[0][1] == 0.0


def test_pretraining_respects_validity():
    task = JumpChain(capabilities=0)
    task.reset_index(seed=3)
    learner = TabularQ(5, 3)
    pretrain_policy(task, learner, PretrainParams(episodes=50), 50, random.Random(3))
    assert {s for s, a in task.taken if a == 2} == {2}
    assert learner.greedy_action(2, WALK_OR_JUMP) == 2  # the shortcut was learned


def test_gymnasium_info_carries_the_action_mask():
    task = JumpChain(capabilities=0)
    _, info = task.reset(seed=0)
    assert info["action_mask"].tolist() == [1, 1, 0]
    task.step(1)
    _, _, _, _, info = task.step(1)
    assert info["state_index"] == 2 and info["action_mask"].tolist() == [1, 1, 1]


class Recorder(EvidenceSource):
    name = "recorder"

    def __init__(self):
        self.rows = []

    def log_likelihood(self, batch):
        self.rows.extend(zip(batch.observations, batch.enabled.tolist()))
        return np.zeros(2)


def test_evidence_sees_the_valid_and_enabled_actions_at_choice_time():
    task = JumpChain(capabilities=0)
    task.reset_index(seed=5)
    space = CapabilitySpace(("help",))
    rec = Recorder()
    session = Session(space, task.requirement_matrix, JointCapabilityModel(space), [rec],
                      batch_length=1)
    learner = TabularQ(5, 3)
    run_online(task, learner, session, None, AgentParams(epsilon=0.0), 3, random.Random(5))
    assert rec.rows
    for state, row in rec.rows:
        assert row == [True, True, state == 2]
