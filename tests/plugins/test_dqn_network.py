"""The DQN network's hand-written forward pass, backward pass and Adam step
(``capframe_plugins.learners.dqn.network``) against a reference on torch autograd,
``torch.optim.Adam`` and ``clip_grad_norm_`` (defined here, used only by the tests): same
weights, same batches, gradients and updated parameters equal within float32 tolerance. A
test also checks that the comparison fails when the hand-written code is perturbed."""

from __future__ import annotations

import random

import attrs
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from capframe_plugins.learners.dqn import DQNParams, learner, network
from capframe_plugins.learners.dqn.network import QNetwork, forward
from capframe_plugins.tasks.navigation import NavigationTask

from capframe.plugins import get_registry

RTOL, ATOL = 1e-5, 1e-6
"""float32 tolerance: a few units in the last place of values of order one."""
STEPS = 3
"""Gradient steps per comparison (Adam's bias correction differs at every step)."""


# -- the reference: torch autograd ---------------------------------------------------------


def reference_forward(params, table, idx):
    """``Q(idx, .)`` built from torch operations that autograd differentiates."""
    h = params[0][idx] + params[1] if table is None else table[idx] @ params[0] + params[1]
    for j in range(2, len(params), 2):
        h = torch.relu(h) @ params[j] + params[j + 1]
    return h


def reference_targets(target_params, table, s2, masks, m, r, disc):
    """``r + disc * max_{a' in masks[m]} Q_target(s2, a')``."""
    with torch.no_grad():
        q2 = reference_forward(target_params, table, s2)
        return r + disc * q2.masked_fill(~masks[m], float("-inf")).max(dim=1).values


class Reference:
    """A copy of a :class:`QNetwork`'s online weights, trained with autograd + torch.optim."""

    def __init__(self, net: QNetwork, lr: float, max_grad_norm: float):
        self.params = [torch.tensor(a, requires_grad=True) for a in net.arrays()]
        self.opt = torch.optim.Adam(self.params, lr=lr)
        self.max_grad_norm = max_grad_norm

    def gradient(self, table, idx, a, y, delta):
        """The gradients of the mean Huber loss (before clipping), one array per parameter."""
        q = reference_forward(self.params, table, idx)
        loss = torch.nn.functional.huber_loss(q.gather(1, a[:, None])[:, 0], y, delta=delta)
        self.opt.zero_grad()
        loss.backward()
        return [p.grad.detach().numpy().copy() for p in self.params]

    def step(self):
        if self.max_grad_norm > 0:
            torch.nn.utils.clip_grad_norm_(self.params, self.max_grad_norm)
        self.opt.step()

    def arrays(self):
        return [p.detach().numpy() for p in self.params]


def compare(net: QNetwork, table, batches, delta: float, lr: float, clip: float) -> None:
    """Train ``net`` (hand-written) and its :class:`Reference` on the same ``batches`` of
    ``(s, a, y)``; assert gradients and parameters agree after every step."""
    ref = Reference(net, lr, clip)
    for step, (s, a, y) in enumerate(batches):
        want = ref.gradient(table, s, a, y, delta)
        net.gradient(table, s, a, y, delta)
        got = [t.numpy() for wb in net.glayers for t in wb]
        for name, g, w in zip(net.names, got, want):
            np.testing.assert_allclose(g, w, rtol=RTOL, atol=ATOL,
                                       err_msg=f"gradient of {name}, step {step}")
        ref.step()
        net.step()
        for name, p, w in zip(net.names, net.arrays(), ref.arrays()):
            np.testing.assert_allclose(p, w, rtol=RTOL, atol=ATOL,
                                       err_msg=f"{name} after step {step}")


def random_batches(n_states: int, n_actions: int, batch: int, scale: float, seed: int):
    """``STEPS`` batches of ``(s, a, y)``; states repeat within a batch (``batch`` > a few
    states), TD targets of size ``scale`` (beyond the Huber delta: its linear part)."""
    g = torch.Generator().manual_seed(seed)
    return [(torch.randint(0, n_states, (batch,), generator=g),
             torch.randint(0, n_actions, (batch,), generator=g),
             scale * torch.randn(batch, generator=g)) for _ in range(STEPS)]


def _net(sizes, clip=10.0, lr=0.01, seed=0):
    return QNetwork(sizes, seed, torch.device("cpu"), lr, clip)


def _table(n_states, d, seed=1):
    return torch.from_numpy(np.random.default_rng(seed).uniform(
        0, 1, (n_states, d)).astype(np.float32))


# -- the comparisons -----------------------------------------------------------------------

SHAPES = [  # (n_states, input width or None for one-hot, hidden, n_actions)
    (5, None, (32,), 2),  # the chain of the learner tests, one-hot
    (504, 18, (64, 64), 9),  # navigation with its features, the default network
    (504, None, (16, 12), 9),  # navigation one-hot (the first layer is an embedding)
    (40, 7, (8, 8, 8), 3),  # a deeper network
]


@pytest.mark.parametrize("n_states, d, hidden, n_actions", SHAPES)
@pytest.mark.parametrize("batch", [1, 32, 256])
@pytest.mark.parametrize("delta, clip, scale", [(1.0, 10.0, 0.3), (0.5, 0.05, 50.0),
                                                (1.0, 0.0, 5.0)])
def test_gradients_and_adam_steps_equal_autograd(n_states, d, hidden, n_actions, batch, delta,
                                                 clip, scale):
    table = None if d is None else _table(n_states, d)
    net = _net((d or n_states, *hidden, n_actions), clip=clip)
    compare(net, table, random_batches(n_states, n_actions, batch, scale, seed=batch),
            delta, lr=0.01, clip=clip)


def test_forward_equals_the_reference_on_every_state():
    table = _table(504, 18)
    net = _net((18, 64, 64, 9))
    ref = [torch.tensor(a) for a in net.arrays()]
    idx = torch.arange(504)
    np.testing.assert_allclose(forward(net.layers, table, idx).numpy(),
                               reference_forward(ref, table, idx).numpy(), rtol=RTOL, atol=ATOL)
    one_hot = _net((504, 16, 9))
    ref = [torch.tensor(a) for a in one_hot.arrays()]
    np.testing.assert_allclose(forward(one_hot.layers, None, idx).numpy(),
                               reference_forward(ref, None, idx).numpy(), rtol=RTOL, atol=ATOL)


def _filled(params: DQNParams, masks: bool, seed: int = 0):
    """A navigation DQN whose target network differs from its online one, with 300 random
    transitions in its buffer (no training yet), each with a random next-state mask when
    ``masks``."""
    lr = get_registry().get("learner", "dqn").factory(params, task=NavigationTask())
    state = lr.state_dict()
    for n in lr.net.names:
        state["target." + n] = state[n] + np.float32(0.1)
    lr.load_state_dict(state)  # empties the buffer
    rng = random.Random(seed)
    subsets = [list(range(8)), [0, 1, 2, 3], [8], list(range(9)), [4, 8]]
    for _ in range(300):
        lr.update(rng.randrange(504), rng.randrange(9), rng.uniform(-50, 50), rng.randrange(504),
                  rng.random() < 0.1, False,
                  next_enabled=rng.choice(subsets) if masks else None)
    assert lr.gradient_steps == 0
    return lr


BASE = DQNParams(hidden=(16, 12), lr=0.01, batch_size=32, learning_starts=10 ** 9,
                 loaded_learning_starts=10 ** 9, target_update=10 ** 9)


@pytest.mark.parametrize("table_limit", [learner.TABLE_LIMIT, 10])  # 10: per-batch targets
@pytest.mark.parametrize("features", ["task", "one-hot"])
@pytest.mark.parametrize("masks", [False, True])
def test_the_learners_step_with_its_masked_targets_equals_autograd(monkeypatch, table_limit,
                                                                   features, masks):
    monkeypatch.setattr(learner, "TABLE_LIMIT", table_limit)
    p = attrs.evolve(BASE, features=features, huber_delta=0.5, max_grad_norm=0.05)
    lr = _filled(p, masks)
    assert lr._small == (table_limit > 504)
    assert len(lr._buffer.masks) == (5 if masks else 1)
    target = [torch.tensor(a) for a in lr.net.arrays(target=True)]
    batches = []
    for _ in range(STEPS):
        s, a, s2, m, r, disc = lr._batch()
        y = lr._targets(s2, m, r, disc)
        want = reference_targets(target, lr._F, s2, lr._buffer.masks.tensor, m, r, disc)
        np.testing.assert_allclose(y.numpy(), want.numpy(), rtol=RTOL, atol=ATOL)
        batches.append((s, a, y))
    compare(lr.net, lr._F, batches, p.huber_delta, p.lr, p.max_grad_norm)


# -- the comparison can fail ----------------------------------------------------------------


def _bias_off(layers, grads, table, idx, inputs, dq):
    network_backward(layers, grads, table, idx, inputs, dq)
    grads[-1][1].mul_(1.0 + 1e-3)


def _no_relu_mask(layers, grads, table, idx, inputs, dq):
    # zeros of the hidden activations made a tiny positive: the ReLU mask lets all through
    network_backward(layers, grads, table, idx,
                     [inputs[0]] + [h + (h == 0) * 1e-30 for h in inputs[1:]], dq)


network_backward = network.backward


@pytest.mark.parametrize("perturb, what", [
    ("backward", _bias_off), ("backward", _no_relu_mask), ("BETAS", (0.9, 0.99)),
    ("CLIP_EPS", 1e-2)])
def test_the_comparison_fails_when_the_hand_written_code_is_perturbed(monkeypatch, perturb,
                                                                      what):
    monkeypatch.setattr(network, perturb, what)
    table = _table(504, 18)
    net = _net((18, 64, 64, 9), clip=0.05)
    with pytest.raises(AssertionError):
        compare(net, table, random_batches(504, 9, 32, 5.0, seed=0), 1.0, lr=0.01, clip=0.05)
