"""The online person apart from the simulator ([person]), capabilities that change during a
run, the change model that lets the estimate follow them, and probing masked actions."""

from __future__ import annotations

import random

import numpy as np
import pytest

from capframe.agent import AgentParams, run_online
from capframe.capabilities import CapabilitySpace
from capframe.config import config_from_mapping
from capframe.errors import ConfigError
from capframe.experiment import make_person, make_task
from capframe.interfaces import EvidenceSource
from capframe.session import Session
from capframe_plugins.learners.tabular_q import TabularQ
from capframe_plugins.models.joint import JointCapabilityModel
from capframe_plugins.tasks.navigation import NavigationTask

BASE = {"task": {"name": "navigation"}, "experiment": {"episodes": 100}}


def cfg_with(person):
    return config_from_mapping({**BASE, "person": person})


def test_person_task_params_override_the_simulator_only_online():
    cfg = cfg_with({"task": {"slow_step_p": 0.2, "refuse_p": 0.15}})
    online, sim = make_person(cfg, 3), make_task(cfg, 3)
    assert online.params.slow_step_p == 0.2 and online.params.refuse_p == 0.15
    assert online.params.door_open_p == sim.params.door_open_p == 0.1
    assert sim.params.slow_step_p == 0.05  # pre-training's person is the paper's


@pytest.mark.parametrize("person, message", [
    ({"task": {"slow_step": 0.2}}, "person.task.slow_step"),
    ({"task": {"slow_step_p": 2.0}}, "slow_step_p"),
    ({"task": 3}, "person.task: expected a table"),
    ({"changes": [{"episode": 50, "lose": ["flying"]}]}, "unknown capability"),
    ({"changes": [{"episode": 500, "lose": ["fast"]}]}, "not below experiment.episodes"),
    ({"changes": [{"episode": -1, "lose": ["fast"]}]}, "non-negative integer"),
    ({"changes": [{"episode": 10}]}, "changes nothing"),
    ({"changes": [{"episode": 10, "lose": ["fast"], "gain": ["fast"]}]}, "both lost"),
    ({"changes": [{"episode": 10, "lose": ["fast"], "when": 3}]}, "unknown key"),
    ({"colour": 1}, "person.colour: unknown key"),
])
def test_bad_person_tables_list_the_problem(person, message):
    with pytest.raises(ConfigError, match=message):
        cfg_with(person)


def test_a_schedule_follows_the_changes_in_order():
    cfg = cfg_with({"changes": [{"episode": 60, "gain": ["open"]},
                                {"episode": 20, "lose": ["fast", "open"]}]})
    space = NavigationTask().capability_space
    assert cfg.person.schedule(space, 3) == [(20, 0), (60, 2)]
    assert cfg.person.final(space, 3) == 2
    assert cfg.person.final(space, 1) == 2
    assert config_from_mapping(BASE).person.final(space, 1) == 1


class Counter(EvidenceSource):
    reads = frozenset({"outcomes", "exploratory"})

    def __init__(self):
        self.seen = []

    def log_likelihood(self, batch):
        self.seen.extend(zip(batch.actions.tolist(), batch.exploratory.tolist()))
        return np.zeros(self.context.capability_space.n_combinations)


def session_for(task, source, prior):
    space = task.capability_space
    model = JointCapabilityModel(space, space.independent_log_prior(prior))
    return Session.from_task(task, model, [source], threshold=0.5, batch_length=10)


def test_the_person_changes_at_the_scheduled_episode():
    task = NavigationTask(capabilities=3)
    task.reset_index(seed=0)
    seen = []
    original = task.reset_index

    def spy(**kw):
        s = original(**kw)
        seen.append(task.combination)
        return s

    task.reset_index = spy
    learner = TabularQ(task.n_discrete_states, 9)
    run_online(task, learner, None, None, AgentParams(), 6, random.Random(0),
               changes=[(2, 1), (4, 0)])
    assert seen == [3, 3, 1, 1, 0, 0]


@pytest.mark.parametrize("probe", [0.0, 1.0])
def test_probing_tries_masked_actions_only_when_asked(probe):
    task = NavigationTask(capabilities=3)
    task.reset_index(seed=0)
    src = Counter()
    session = session_for(task, src, prior=0.2)  # both capabilities masked from the start
    assert session.enabled_actions == [0, 1, 2, 3]
    learner = TabularQ(task.n_discrete_states, 9)
    params = AgentParams(epsilon=1.0, probe=probe, probe_decay=1_000_000)
    run_online(task, learner, session, None, params, 5, random.Random(1))
    masked = [a for a, explored in src.seen if a >= 4]
    assert all(explored for a, explored in src.seen if a >= 4)  # a probe is exploratory
    if probe:
        assert len(masked) > 0.9 * len(src.seen)
    else:
        assert masked == []


def test_probes_go_where_the_outcome_differs():
    """With the outcome source, open_door is worth probing next to a closed door (or with
    the person behind, where a fast one catches up), not elsewhere."""
    from capframe_plugins.evidence.outcome import OutcomeEvidence

    task = NavigationTask(capabilities=2)
    task.reset_index(seed=0)
    space = task.capability_space
    model = JointCapabilityModel(space, space.independent_log_prior(0.2))
    src = OutcomeEvidence()
    session = Session.from_task(task, model, [src], batch_length=10_000,
                                simulator=lambda c: NavigationTask(capabilities=c))
    states = list(range(task.n_discrete_states))
    near = [s for s in states if src.informativeness(s, 8) > 0.5]
    far = [s for s in states if src.informativeness(s, 8) < 1e-3]
    assert near and far and len(near) < len(far)
    for s in near:
        cell, distance, doors = s // 12, s // 4 % 3, s % 4
        # a closed door next to the robot (open), or the person behind (fast catches up)
        assert task._adjacent[cell] & ~doors or distance > 0
    assert session.informativeness(near[0], 8) == src.informativeness(near[0], 8)


# -- the change model ----------------------------------------------------------------------

SPACE = CapabilitySpace(("a", "b"))


def test_change_rate_zero_is_exact_bayes():
    exact = JointCapabilityModel(SPACE, SPACE.independent_log_prior(0.8))
    same = JointCapabilityModel(SPACE, SPACE.independent_log_prior(0.8), change_rate=0.0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        ll = rng.normal(size=4) * 3
        exact.update(ll)
        same.update(ll)
    assert np.allclose(exact.log_probabilities, same.log_probabilities)


def test_with_a_change_rate_the_estimate_follows_a_lost_capability():
    evidence_for_a = np.array([-2.0, 0.0, -2.0, 0.0])  # bit 0 (a) present: 2 nats a batch
    exact = JointCapabilityModel(SPACE, SPACE.independent_log_prior(0.8))
    hmm = JointCapabilityModel(SPACE, SPACE.independent_log_prior(0.8), change_rate=1e-4)
    for _ in range(500):
        exact.update(evidence_for_a)
        hmm.update(evidence_for_a)
    for model in (exact, hmm):  # the person loses a: 20 batches against
        for _ in range(20):
            model.update(-evidence_for_a)
    assert exact.marginals[0] > 0.99  # exact Bayes still believes 1000 nats of old evidence
    assert hmm.marginals[0] < 0.01
    # confidence is bounded by about log(1 / (change_rate (1 - prior))) + one update's
    # evidence: a present capability is redrawn absent at rate change_rate * (1 - prior)
    for _ in range(500):
        hmm.update(evidence_for_a)
    log_odds = np.log(hmm.marginals[0] / (1 - hmm.marginals[0]))
    bound = 2.0 + np.log(1 / (1e-4 * 0.2))
    assert bound - 1 < log_odds < bound + 1


def test_an_untested_capability_drifts_back_to_its_prior_and_ruled_out_stays_out():
    model = JointCapabilityModel(SPACE, SPACE.independent_log_prior([0.8, 0.3]),
                                 change_rate=0.01)
    model.update(np.array([0.0, -50.0, 0.0, -50.0]))
    assert model.marginals[0] < 1e-10
    for _ in range(3000):
        model.update(np.zeros(4))
    assert np.allclose(model.marginals, [0.8, 0.3], atol=1e-3)
    prior = SPACE.independent_log_prior(0.8)
    prior[3] = -np.inf  # a and b never together
    model = JointCapabilityModel(SPACE, prior, change_rate=0.01)
    for _ in range(100):
        model.update(np.array([-1.0, 0.0, 0.0, 5.0]))
    assert np.isneginf(model.log_probabilities[3])


def test_the_small_pure_python_change_step_equals_the_numpy_one():
    space = CapabilitySpace(("a", "b", "c"))
    rng = np.random.default_rng(1)
    prior = space.independent_log_prior([0.8, 0.3, 0.6])
    small = JointCapabilityModel(space, prior, change_rate=0.01)
    vector = JointCapabilityModel(space, prior, change_rate=0.01)
    vector._small = False  # the numpy path of large k
    for _ in range(50):
        ll = rng.normal(size=8) * 3
        small.update(ll)
        vector.update(ll)
    np.testing.assert_allclose(small.log_probabilities, vector.log_probabilities, atol=1e-12)
