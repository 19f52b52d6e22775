"""The lock-step DQN (capframe/lockstep/dqn.py): the batched network against separate
networks, the batched learner against the loop's learner, determinism, and the lock-step
engine's DQN runs against the loop engine's, statistically (batched float ops are not the
separate networks' bit for bit, and the minibatch streams differ)."""

from __future__ import annotations

import copy
import tomllib

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from capframe import experiment as ex  # noqa: E402
from capframe.config import config_from_mapping  # noqa: E402
from capframe.lockstep.dqn import BatchedDQN, StackedMLP  # noqa: E402
from capframe.lockstep.engine import run_lockstep  # noqa: E402
from capframe.lockstep.run import choose_engine, engine_problems  # noqa: E402
from capframe_plugins.learners.dqn import DQN, DQNParams  # noqa: E402
from capframe_plugins.learners.dqn.network import forward  # noqa: E402


def _nets(features, n=4, clip=0.5):
    params = [DQNParams(seed=i, hidden=(16, 16), max_grad_norm=clip) for i in range(n)]
    return [DQN(50, 5, p, features) for p in params]


@pytest.mark.parametrize("one_hot,fused", [(False, True), (True, True), (False, False)])
def test_the_stacked_network_is_n_separate_networks(one_hot, fused, monkeypatch):
    if not fused:  # the Adam by hand, for a torch without the fused one
        monkeypatch.delattr(torch, "_fused_adam_", raising=False)
    rng = np.random.default_rng(0)
    feats = None if one_hot else rng.normal(size=(50, 7)).astype(np.float32)
    nets = _nets(feats)
    stacked = StackedMLP(nets[0].net.sizes, np.stack([d.net.theta.numpy() for d in nets]),
                         np.stack([d.net.theta_t.numpy() for d in nets]), nets[0]._F,
                         1e-3, 0.5)
    idx = rng.integers(0, 50, (4, 32))
    a = rng.integers(0, 5, (4, 32))
    y = (5 * rng.normal(size=(4, 32))).astype(np.float32)  # large errors: clipping acts
    q = stacked.forward(torch.from_numpy(idx))
    for i, d in enumerate(nets):
        ref = forward(d.net.layers, d._F, torch.from_numpy(idx[i]))
        np.testing.assert_allclose(q[i].numpy(), ref.numpy(), rtol=1e-5, atol=1e-6)
    for _ in range(3):
        stacked.gradient(torch.from_numpy(idx), torch.from_numpy(a), torch.from_numpy(y), 1.0)
        stacked.step()
        for i, d in enumerate(nets):
            d.net.gradient(d._F, torch.from_numpy(idx[i]), torch.from_numpy(a[i]),
                           torch.from_numpy(y[i]), 1.0)
            d.net.step()
    want = np.stack([d.net.theta.numpy() for d in nets])
    np.testing.assert_allclose(stacked.flat(), want, rtol=1e-5, atol=1e-6)
    stacked.select([2, 0])  # compaction keeps each network's weights and moments
    stacked.gradient(*(torch.from_numpy(x[[2, 0]]) for x in (idx, a, y)), 1.0)
    stacked.step()
    for j in (2, 0):
        d = nets[j]
        d.net.gradient(d._F, *(torch.from_numpy(x[j]) for x in (idx, a, y)), 1.0)
        d.net.step()
    np.testing.assert_allclose(stacked.flat(), np.stack([nets[j].net.theta.numpy()
                                                         for j in (2, 0)]),
                               rtol=1e-5, atol=1e-6)


def test_clipping_is_per_network():
    """One network's large gradient does not shrink another's step."""
    rng = np.random.default_rng(1)
    nets = _nets(None, n=2, clip=1.0)
    stacked = StackedMLP(nets[0].net.sizes, np.stack([d.net.theta.numpy() for d in nets]),
                         np.stack([d.net.theta_t.numpy() for d in nets]), None, 1e-3, 1.0)
    idx = rng.integers(0, 50, (2, 8))
    a = rng.integers(0, 5, (2, 8))
    y = np.stack([np.full(8, 1e4), np.zeros(8)]).astype(np.float32)
    stacked.gradient(torch.from_numpy(idx), torch.from_numpy(a), torch.from_numpy(y), 1e4)
    g = stacked.grad.clone()
    stacked.step()
    per_net = [np.sqrt(sum(float((t[i] ** 2).sum()) for wb in stacked.glayers for t in wb))
               for i in range(2)]
    assert per_net[0] == pytest.approx(1.0, rel=1e-4)  # clipped to its own norm
    small = [np.sqrt(sum(float((t[1] ** 2).sum()) for wb in stacked._views(g) for t in wb))]
    assert per_net[1] == pytest.approx(min(1.0, small[0]), rel=1e-4)  # untouched


class _Mirror:
    """Minibatch uniforms that pick the indices a loop learner's buffer draws."""

    def __init__(self, ref, batched):
        self.rng = copy.deepcopy(ref._buffer.rng)
        self.batched, self.batch = batched, ref.params.batch_size

    def take(self, rows):
        size = int(self.batched.buffer.size[rows[0]])
        idx = self.rng.integers(0, size, size=self.batch)
        return np.tile((idx + 0.5) / size, (len(rows), 1))


def test_the_batched_learner_learns_as_the_loops_copied_learner():
    """Same transitions and minibatch indices: the same weights, gradient steps and target
    syncs as :meth:`DQN.update` on a copy (steps carried over, ``loaded_learning_starts``)."""
    rng = np.random.default_rng(2)
    feats = rng.normal(size=(40, 6)).astype(np.float32)
    p = DQNParams(hidden=(16, 16), target_update=50, loaded_learning_starts=8, batch_size=8)
    pre = DQN(40, 5, p, feats)
    for _ in range(23):  # a pre-trained step count that is not a multiple of anything
        pre.update(int(rng.integers(40)), int(rng.integers(5)), 1.0, int(rng.integers(40)),
                   False, False)
    ref = pre.copy()
    batched = BatchedDQN.tiled(pre.copy(), [np.random.SeedSequence(i) for i in range(2)])
    batched.streams = _Mirror(ref, batched)
    rows = np.arange(2)
    for _ in range(400):
        s, a, s2 = int(rng.integers(40)), int(rng.integers(5)), int(rng.integers(40))
        r, term = float(rng.normal()), bool(rng.random() < 0.1)
        mask = rng.random(5) < 0.6
        mask[rng.integers(5)] = True
        ref.update(s, a, r, s2, term, False, np.flatnonzero(mask).tolist())
        batched.update(rows, np.full(2, s), np.full(2, a), np.full(2, r), np.full(2, s2),
                       np.full(2, term), np.tile(mask, (2, 1)))
    assert batched.net.t == ref.gradient_steps > 90
    for i in range(2):
        np.testing.assert_allclose(batched.net.flat()[i], ref.net.theta.numpy(), rtol=1e-4,
                                   atol=1e-5)
        np.testing.assert_allclose(batched.net.flat(target=True)[i], ref.net.theta_t.numpy(),
                                   rtol=1e-4, atol=1e-5)
    q = batched.values(rows, np.array([3, 17]))
    np.testing.assert_allclose(q, [ref.action_values(3), ref.action_values(17)], rtol=1e-4,
                               atol=1e-5)


DQN_SMALL = """
seed = 5
[experiment]
trials = 2
episodes = 25
agents = ["rl", "rlc", "rlc-kexp"]
init = "random"
[task]
name = "navigation"
[learner]
name = "dqn"
hidden = [32, 32]
[agent]
epsilon = 0.4
advice = 0.75
advice_decay = 2000
[pretrain]
episodes = 40
random_episodes = 60
"""


@pytest.fixture(scope="module")
def small():
    cfg = config_from_mapping(tomllib.loads(DQN_SMALL))
    return cfg, ex.pretrain(cfg, workers=1)


def test_dqn_is_covered_and_runs_numpy_lock_step(small):
    cfg, _ = small
    task = ex.make_person(cfg, 0)
    assert engine_problems(cfg, task) == []
    said = []
    assert choose_engine(cfg, task, 360, said.append) == "lockstep"  # never compiled
    data = tomllib.loads(DQN_SMALL)
    data["learner"]["ensemble"] = 2
    problems = engine_problems(config_from_mapping(data), task)
    assert any("ensemble" in p for p in problems)
    data["learner"] = {"name": "dqn-conditioned"}
    assert any("'dqn-conditioned'" in p for p in engine_problems(config_from_mapping(data), task))


def test_lock_step_dqn_runs_are_deterministic_and_chunk_independent(small):
    data = tomllib.loads(DQN_SMALL)
    data["experiment"]["episodes"] = 10
    cfg, bank = config_from_mapping(data), small[1]
    jobs = [(t, c) for t in range(2) for c in (0, 3)]
    whole = run_lockstep(cfg, bank, jobs, ex.make_person, ex.make_session)
    again = run_lockstep(cfg, bank, jobs, ex.make_person, ex.make_session)
    assert again == whole
    split = {}
    for part in (jobs[:3], jobs[3:]):  # as with more workers: other chunks
        split.update(run_lockstep(cfg, bank, part, ex.make_person, ex.make_session))
    assert split == whole


def _summary(results, cfg, space):
    """Per agent: each run's mean return; per rlc agent: right-at-the-end per capability."""
    returns, right = {}, {}
    d = cfg.agent.threshold
    for (_, combo), agents in results.items():
        for agent, (rets, est) in agents.items():
            returns.setdefault(agent, []).append(np.mean(rets))
            if est:
                marg = np.array(est[-1][1])
                truth = np.array([bool(combo >> j & 1) for j in range(space.k)])
                right.setdefault(agent, []).extend(((marg >= d) == truth).tolist())
    return returns, right


def _agree(cfg, bank, jobs):
    lock = run_lockstep(cfg, bank, jobs, ex.make_person, ex.make_session)
    loop = {job: ex.run_job(cfg, bank, *job) for job in jobs}
    (r1, c1), (r2, c2) = _summary(loop, cfg, bank.space), _summary(lock, cfg, bank.space)
    for agent in r1:
        x, y = np.array(r1[agent]), np.array(r2[agent])
        se = np.sqrt(x.var(ddof=1) / len(x) + y.var(ddof=1) / len(y))
        assert abs(x.mean() - y.mean()) <= 1.96 * se + 1e-9, (agent, x.mean(), y.mean(), se)
    for agent in c1:
        p1, p2, n = np.mean(c1[agent]), np.mean(c2[agent]), len(c1[agent])
        pool = (p1 + p2) / 2
        half = 1.96 * np.sqrt(max(pool * (1 - pool), 1.0 / n) * 2 / n) + 1.0 / n
        assert abs(p1 - p2) <= half, (agent, p1, p2)
    return r1, r2


def test_lock_step_dqn_agrees_with_the_loop_statistically(small):
    cfg, bank = small
    _agree(cfg, bank, [(t, c) for t in range(2) for c in range(4)])


@pytest.mark.slow
def test_lock_step_dqn_agrees_with_the_loop_statistically_at_more_episodes(small):
    data = tomllib.loads(DQN_SMALL)
    data["experiment"].update(trials=8, episodes=120)
    cfg = config_from_mapping(data)
    _agree(cfg, small[1], [(t, c) for t in range(8) for c in range(4)])
