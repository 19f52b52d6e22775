"""The one rollout loop (:func:`capframe.agent.rollout`) behind pre-training, online runs
and evaluation: seeded results as before the three loops became one, what each switch does,
and the ``[agent]`` names (``advice``, ``epsilon_final`` without a sentinel)."""

from __future__ import annotations

import hashlib
import json
import random
import re
from pathlib import Path

import numpy as np
import pytest

from capframe import agent as ag
from capframe.agent import AgentParams, EpsilonGreedy, rollout
from capframe.bank import PolicyBank
from capframe.config import config_from_mapping
from capframe.errors import ConfigError
from capframe.session import Session
from capframe.testing import ChainTask
from capframe_plugins.evidence.outcome import OutcomeEvidence
from capframe_plugins.evidence.policy import PolicyEvidence, PolicyEvidenceParams
from capframe_plugins.learners.tabular_q import TabularQ
from capframe_plugins.models.joint import JointCapabilityModel
from capframe_plugins.tasks.navigation import NavigationTask
from capframe_plugins.tasks.scavenger_hunt import ScavengerHuntTask

CONFIGS = Path(__file__).resolve().parents[2] / "configs"

# -- seeded results: digests taken with the three separate loops (commit 89316e8) ---------

GOLDEN = {
    "navigation": {
        "greedy": [-100.0, 39.333333333333336, 40.0, 42.0], "greedy_enabled": -100.0,
        "pretrain0": "4a08e41202924d39", "pretrain1": "f42649b7beadf0b9",
        "pretrain2": "c7256e1f4c7857ce", "pretrain3": "e67ee8f2c197e731",
        "pretrain_one": "decdf3f331d0824f",
        "rl-full": "07f24e542648c446", "rl-paper": "bc112e2c17454b83",
        "rlc-full": "7ce1b43692560c0e", "rlc-paper": "0b0f2d69f922ba82",
        "rlc-kexp-full": "84ef76681ca6a255", "rlc-kexp-paper": "f83cbdd9d211c298",
    },
    "scavenger-hunt": {
        "greedy": [620.0, 629.0, 620.0, 627.0, 612.0, 638.0, 620.0, 614.6666666666666,
                   620.0, 641.3333333333334, 630.0, 626.0, 620.0, 627.0, 620.0, 629.0],
        "greedy_enabled": 365.0,
        "pretrain0": "2501d62a18a09c32", "pretrain1": "53b1491b5117edb1",
        "pretrain2": "2f0b670038aa5239", "pretrain3": "584d22a9b4f1ebb6",
        "pretrain4": "6455f3d1549a7078", "pretrain5": "f04ba051b9dbde99",
        "pretrain6": "cdae9642eb64bdbf", "pretrain7": "7b037b0a8a598549",
        "pretrain8": "81a3d54f3b577845", "pretrain9": "379bdb991e1426eb",
        "pretrain10": "0ff51596c5369f62", "pretrain11": "0358744fb6bcea4e",
        "pretrain12": "3a14c39b18b9939b", "pretrain13": "ae56f09bcd48e794",
        "pretrain14": "b869502f07db2011", "pretrain15": "583551ccd4e6da95",
        "pretrain_one": "dcf80d9620316f41",
        "rl-full": "033e0913a15875b0", "rl-paper": "2cca039f3d66eaf7",
        "rlc-full": "0ad3415847178ac6", "rlc-paper": "36a92b2eb850dd39",
        "rlc-kexp-full": "c304cc98d7d7bdfa", "rlc-kexp-paper": "0ec3fa43b66d620d",
    },
}

PAPER = dict(epsilon=0.4, advice=0.75, advice_decay=2000, probe=0.0)
FULL = dict(epsilon=0.5, epsilon_final=0.2, epsilon_decay_episodes=6, advice=0.9,
            advice_decay=40, probe=0.6, probe_decay=5, evidence_min_visits=1, batch_length=5)


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=repr).encode()).hexdigest()[:16]


def _session(task, space, bank, learner, make, outcome: bool, batch_length: int) -> Session:
    sources = [PolicyEvidence(PolicyEvidenceParams(
        repeats="learned", variant="masked-combination", temperature=3.0))]
    if outcome:
        sources.insert(0, OutcomeEvidence())
    model = JointCapabilityModel(space, space.independent_log_prior(0.8), change_rate=1e-3)
    return Session.from_task(task, model, sources, bank=bank, rng=np.random.default_rng(4),
                             weights=[1, 0.05][-len(sources):], batch_length=batch_length,
                             simulator=make, initial_policy=learner.copy())


def _seeded_results(make, outcome: bool, episodes: int) -> dict:
    """Pre-training, evaluation and every agent (the paper's settings, and one with epsilon
    decay, probing, advice decay, evidence_min_visits and a changing person)."""
    out = {}
    probe = make(None)
    space, n = probe.capability_space, probe.action_space.n
    pols = []
    for c in range(space.n_combinations):
        task = make(c)
        task.reset_index(seed=10 + c)
        lr, rng = TabularQ(task.n_discrete_states, n), random.Random(c)
        ag.pretrain_policy(task, lr, ag.PretrainParams(episodes=episodes), episodes, rng)
        pols.append(lr)
        out[f"pretrain{c}"] = _digest([lr.q, rng.getstate()])
    task = make(None)
    task.reset_index(seed=99)
    rnd = TabularQ(task.n_discrete_states, n)
    ag.pretrain_policy(task, rnd, ag.PretrainParams(epsilon_start=0.7, epsilon_end=0.7), 1,
                       random.Random(99))
    out["pretrain_one"] = _digest(rnd.q)
    bank = PolicyBank(space, probe.action_names, pols, rnd.copy())
    out["greedy"] = [ag.greedy_return(make(c), p, 3, seed=5) for c, p in enumerate(pols)]
    out["greedy_enabled"] = ag.greedy_return(make(0), pols[-1], 2, seed=6, enabled=[0, 1, 2])
    last = space.n_combinations - 1
    for agent in ("rl", "rlc", "rlc-kexp"):
        for variant, kw in (("paper", PAPER), ("full", FULL)):
            task = make(last)
            task.reset_index(seed=3)
            learner = bank.initial_policy("random")
            session = None if agent == "rl" else _session(
                task, space, bank, learner, make, outcome, kw.get("batch_length", 10))
            rng = random.Random(7)
            res = ag.run_online(task, learner, session, bank, AgentParams(**kw), 12, rng,
                                guided=agent == "rlc-kexp", record_every=2,
                                changes=[(4, 0), (8, last)] if variant == "full" else ())
            # the estimates as the (step, marginals) pairs they read as (a Trace's repr
            # is not its content)
            out[f"{agent}-{variant}"] = _digest([res.returns, list(res.estimates),
                                                 res.steps, learner.q, rng.getstate()])
    return out


@pytest.mark.parametrize("name, make, outcome, episodes", [
    ("navigation", lambda c: NavigationTask(capabilities=c), True, 300),
    ("scavenger-hunt", lambda c: ScavengerHuntTask(capabilities=c), False, 15),  # validity
])
def test_seeded_results_are_those_of_the_three_loops_it_replaced(name, make, outcome,
                                                                 episodes):
    assert _seeded_results(make, outcome, episodes) == GOLDEN[name]


# -- the loop's switches -------------------------------------------------------------------


class Spy(TabularQ):
    def __init__(self, n_states, n_actions):
        super().__init__(n_states, n_actions)
        self.calls = []

    def greedy_action(self, observation, enabled=None):
        self.calls.append(("greedy", observation, enabled))
        return super().greedy_action(observation, enabled)

    def update(self, *args):
        self.calls.append(("update",) + args)
        super().update(*args)


class CountingRandom(random.Random):
    draws = 0

    def random(self):
        self.draws += 1
        return super().random()


def test_evaluation_draws_nothing_and_learns_nothing():
    task, learner = ChainTask(n=4, max_steps=6), Spy(4, 2)
    learner.q[0] = [1.0, 0.0]  # left at the start: never reaches the end
    out = rollout(task, learner, 3, learn=False, seed=1)
    assert out.returns == [0.0, 0.0, 0.0] and out.steps == 18 and out.total_reward == 0.0
    assert {c[0] for c in learner.calls} == {"greedy"}
    assert all(enabled is None for _, _, enabled in learner.calls)  # no mask: None


@pytest.mark.parametrize("epsilon, per_step", [(0.0, 1), (1.0, 2)])
def test_every_step_draws_once_and_an_exploratory_step_once_more(epsilon, per_step):
    task, learner, rng = ChainTask(n=4, max_steps=5), Spy(4, 2), CountingRandom(0)
    out = rollout(task, learner, 3, explorer=EpsilonGreedy(rng, lambda ep: epsilon, 2))
    assert rng.draws == per_step * out.steps
    greedy = [c for c in learner.calls if c[0] == "greedy"]
    assert len(greedy) == (out.steps if epsilon == 0.0 else 0)
    assert sum(c[0] == "update" for c in learner.calls) == out.steps


def test_an_observer_changes_the_choices_from_the_next_step_on():
    class Mask:
        enabled = [0, 1]

        def __init__(self):
            self.seen = []

        def observe(self, s, a, explored, choices, s2, r, terminated, truncated):
            self.seen.append((s, list(choices), explored))
            if len(self.seen) == 2:
                self.enabled = [1]
                return True
            return False

    task, learner, mask = ChainTask(n=6, max_steps=8), Spy(6, 2), Mask()
    learner.q = [[1.0, 0.0] for _ in range(6)]  # left, where it may
    rollout(task, learner, 1, observer=mask)
    assert [c for _, c, _ in mask.seen][:3] == [[0, 1], [0, 1], [1]]
    updates = [c for c in learner.calls if c[0] == "update"]
    assert updates[0][-1] == [0, 1] and updates[1][-1] == [1]  # bootstrap: the new mask


def test_before_episode_runs_before_each_reset_and_the_seed_only_seeds_the_first():
    task, order = ChainTask(n=3), []
    reset = task.reset_index

    def spy(**kw):
        order.append(("reset", kw))
        return reset(**kw)

    task.reset_index = spy
    learner = TabularQ(3, 2)
    learner.q = [[0.0, 1.0] for _ in range(3)]
    rollout(task, learner, 2, before_episode=lambda ep: order.append(("before", ep)), seed=4)
    assert order == [("before", 0), ("reset", {"seed": 4}), ("before", 1), ("reset", {})]


def test_the_online_explorer_probes_first_then_advises():
    task = NavigationTask(capabilities=3)
    task.reset_index(seed=0)
    space = task.capability_space
    pols = [TabularQ(task.n_discrete_states, 9) for _ in range(4)]
    bank = PolicyBank(space, task.action_names, pols, pols[3].copy())
    model = JointCapabilityModel(space, space.independent_log_prior(0.2))
    session = Session.from_task(task, model, [PolicyEvidence()], bank=bank)
    params = AgentParams(epsilon=1.0, probe=0.5, probe_decay=10**6, advice=1.0)
    explorer = ag.online_explorer(task, session, bank, params, random.Random(0), guided=True)
    probing, advice = explorer.moves
    assert isinstance(probing, ag.Probing) and isinstance(advice, ag.Advice)
    rollout(task, TabularQ(task.n_discrete_states, 9), 2, explorer=explorer, observer=None,
            actions=session.enabled_actions)
    assert probing.probes > 0 and advice.taken > 0
    assert ag.online_explorer(task, None, None, params, random.Random(0), False).moves == ()


# -- [agent] names -------------------------------------------------------------------------


def test_epsilon_final_is_absent_for_constant_epsilon():
    assert AgentParams().epsilon_final is None and AgentParams().epsilon_at(10**6) == 0.4
    decaying = AgentParams(epsilon=0.5, epsilon_final=0.1, epsilon_decay_episodes=4)
    assert [decaying.epsilon_at(e) for e in (0, 2, 4, 9)] == pytest.approx([0.5, 0.3, 0.1, 0.1])
    with pytest.warns(FutureWarning, match="omit the key for constant epsilon"):
        assert AgentParams(epsilon_final=-1.0) == AgentParams()  # the old marker
    with pytest.raises(ValueError, match=r"lie in \[0, 1\]"):
        AgentParams(epsilon_final=1.5, epsilon_decay_episodes=3)
    with pytest.raises(ValueError, match="go together"):
        AgentParams(epsilon_final=0.1)


def test_a_config_with_the_old_epsilon_final_marker_loads_with_a_warning():
    with pytest.warns(FutureWarning, match="epsilon_final = -1 is deprecated"):
        cfg = config_from_mapping({"task": {"name": "navigation"},
                                   "agent": {"epsilon_final": -1, "epsilon_decay_episodes": 0}})
    assert cfg.agent.epsilon_final is None
    with pytest.raises(ConfigError, match="omit the key for constant epsilon"):
        config_from_mapping({"task": {"name": "navigation"}, "agent": {"epsilon_final": -0.5}})


def test_the_old_advice_names_still_work():
    old = AgentParams(k=0.6, k_decay=300)
    assert old == AgentParams(advice=0.6, advice_decay=300)
    assert (old.k, old.k_decay) == (0.6, 300)
    with pytest.raises(TypeError, match="give advice or its old name k, not both"):
        AgentParams(k=0.6, advice=0.5)
    cfg = config_from_mapping({"task": {"name": "navigation"},
                               "agent": {"k": 0.7, "k_decay": 50}})
    assert (cfg.agent.advice, cfg.agent.advice_decay) == (0.7, 50)
    with pytest.raises(ConfigError, match="the old name of agent.advice"):
        config_from_mapping({"task": {"name": "navigation"},
                             "agent": {"k": 0.7, "advice": 0.7}})
    with pytest.raises(ConfigError, match="advice must lie in"):
        config_from_mapping({"task": {"name": "navigation"}, "agent": {"k": 2.0}})


def test_the_shipped_configs_use_the_new_names():
    for path in CONFIGS.glob("*.toml"):
        text = path.read_text()
        assert not re.search(r"^\s*k(_decay)?\s*=", text, re.M), path.name
        assert not re.search(r"^\s*epsilon_final\s*=\s*-1", text, re.M), path.name
    assert AgentParams.renamed_keys == {"k": "advice", "k_decay": "advice_decay"}
