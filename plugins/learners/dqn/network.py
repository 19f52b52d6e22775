"""The MLP of the DQN learners: parameters in one flat float32 tensor, a hand-written
backward pass and a hand-written Adam step.

``layer{j}.weight`` is an ``(in, out)`` view of the flat tensor, applied as ``x @ W + b``,
with ReLU between layers. The input is a row of a feature table (``table[idx]``), or, when
the table is ``None``, the one-hot code of the index, so that the first layer is a row
lookup (an embedding) and no ``n x n`` matrix is built.

:func:`backward` computes the gradient of the Huber loss by hand (three matrix products
per layer) into a flat gradient tensor, and :class:`Adam` takes one step on the flat
vectors after clipping the gradient's norm: the arithmetic of torch autograd plus
``torch.optim.Adam`` and ``torch.nn.utils.clip_grad_norm_``, in far fewer tensor
operations, which is what costs for a network this small. The test suite checks both
against autograd (tests/plugins/test_dqn_network.py).

torch is imported inside the functions: importing this module does not import it.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

import numpy as np

BETAS = (0.9, 0.999)
"""Adam's moment decays (torch's defaults, as Stable-Baselines3 uses them)."""
ADAM_EPS = 1e-8
"""Adam's denominator term (torch's default)."""
CLIP_EPS = 1e-6
"""Added to the gradient norm before clipping (as ``clip_grad_norm_`` does)."""


def init_weights(sizes: Sequence[int], seed: int) -> list[np.ndarray]:
    """torch's default Linear init, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), from a numpy stream:
    ``[W0, b0, W1, b1, ...]`` with ``Wj`` of shape ``(in, out)``."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0,)))
    out = []
    for fan_in, fan_out in itertools.pairwise(sizes):
        bound = 1.0 / np.sqrt(fan_in)
        out.append(rng.uniform(-bound, bound, (fan_in, fan_out)).astype(np.float32))
        out.append(rng.uniform(-bound, bound, fan_out).astype(np.float32))
    return out


def layer_names(n_arrays: int) -> list[str]:
    """``layer0.weight``, ``layer0.bias``, ``layer1.weight``, ... for ``n_arrays`` arrays."""
    return [f"layer{j // 2}.{'weight' if j % 2 == 0 else 'bias'}" for j in range(n_arrays)]


def layer_views(flat, shapes: Sequence[tuple[int, ...]]) -> list[tuple[Any, Any]]:
    """``[(W0, b0), (W1, b1), ...]``: views of the flat tensor ``flat`` (no copy)."""
    out, at = [], 0
    for j in range(0, len(shapes), 2):
        (i, o), (o2,) = shapes[j], shapes[j + 1]
        w = flat[at:at + i * o].view(i, o)
        at += i * o
        b = flat[at:at + o2]
        at += o2
        out.append((w, b))
    return out


def forward(layers, table, idx, keep: bool = False):
    """Q(s, .) for a long tensor of state indices ``idx``; the input is ``table[idx]``
    (one-hot when ``table`` is ``None``). ``keep``: also return the layers' inputs."""
    import torch

    w, b = layers[0]
    if table is None:
        x = None
        z = torch.index_select(w, 0, idx).add_(b)
    else:
        x = table[idx]
        z = torch.addmm(b, x, w)
    inputs = [x]
    for w, b in layers[1:]:
        h = torch.relu(z)
        inputs.append(h)
        z = torch.addmm(b, h, w)
    return (z, inputs) if keep else z


def huber_output_grad(q, a, y, delta: float):
    """d/dq of ``mean_i Huber(q[i, a[i]] - y[i]; delta)``: nonzero only at the taken actions."""
    import torch

    rows = torch.arange(len(a), device=q.device)
    dq = torch.zeros_like(q)
    dq[rows, a] = (q[rows, a] - y).clamp_(-delta, delta).div_(len(a))
    return dq


def backward(layers, grads, table, idx, inputs, dq) -> None:
    """Back-propagate ``dq`` (the loss's gradient at the output) through the network into
    ``grads`` (views of the flat gradient, shaped like ``layers``); ``inputs`` from
    :func:`forward` with ``keep``."""
    import torch

    dz = dq
    for j in range(len(layers) - 1, 0, -1):
        h = inputs[j]
        gw, gb = grads[j]
        torch.mm(h.t(), dz, out=gw)
        torch.sum(dz, 0, out=gb)
        dz = torch.mm(dz, layers[j][0].t()).mul_(h > 0)
    gw, gb = grads[0]
    if table is None:
        gw.zero_()
        gw.index_add_(0, idx, dz)
    else:
        torch.mm(inputs[0].t(), dz, out=gw)
    torch.sum(dz, 0, out=gb)


class Adam:
    """``clip_grad_norm_`` then one ``torch.optim.Adam`` step, on flat tensors."""

    def __init__(self, theta, lr: float, max_grad_norm: float):
        self.theta, self.lr, self.max_grad_norm = theta, lr, max_grad_norm
        self.reset()

    def reset(self) -> None:
        """Zero moments: a fresh optimiser."""
        import torch

        self.m1 = torch.zeros_like(self.theta)
        self.m2 = torch.zeros_like(self.theta)
        self.t = 0
        """Steps taken since the last reset."""

    def step(self, g) -> None:
        """One step along the gradient ``g`` (clipped in place)."""
        import torch

        if self.max_grad_norm > 0:
            norm = torch.linalg.vector_norm(g) + CLIP_EPS
            g.mul_((self.max_grad_norm / norm).clamp_(max=1.0))
        b1, b2 = BETAS
        self.t = t = self.t + 1
        self.m1.lerp_(g, 1.0 - b1)
        self.m2.mul_(b2).addcmul_(g, g, value=1.0 - b2)
        denom = (self.m2.sqrt() / ((1.0 - b2 ** t) ** 0.5)).add_(ADAM_EPS)
        self.theta.addcdiv_(self.m1, denom, value=-self.lr / (1.0 - b1 ** t))


class QNetwork:
    """The online and the target parameters of one MLP of layer widths ``sizes``, its flat
    gradient and its optimiser. Initial weights from ``seed`` (:func:`init_weights`); the
    target starts as a copy of the online network."""

    def __init__(self, sizes: Sequence[int], seed: int, device, lr: float,
                 max_grad_norm: float):
        import torch

        self.sizes = tuple(sizes)
        init = init_weights(self.sizes, seed)
        self.shapes = [w.shape for w in init]
        self.names = layer_names(len(init))
        self.theta = torch.from_numpy(np.concatenate([w.ravel() for w in init])).to(device)
        self.grad = torch.zeros_like(self.theta)
        self.theta_t = self.theta.clone()
        self.layers = layer_views(self.theta, self.shapes)
        self.glayers = layer_views(self.grad, self.shapes)
        self.tlayers = layer_views(self.theta_t, self.shapes)
        self.adam = Adam(self.theta, lr, max_grad_norm)

    def gradient(self, table, idx, a, y, delta: float) -> None:
        """Gradient of ``mean Huber(Q(idx, a) - y; delta)`` into :attr:`grad`."""
        q, inputs = forward(self.layers, table, idx, keep=True)
        backward(self.layers, self.glayers, table, idx, inputs, huber_output_grad(q, a, y, delta))

    def step(self) -> None:
        """One Adam step along :attr:`grad`."""
        self.adam.step(self.grad)

    def sync_target(self) -> None:
        self.theta_t.copy_(self.theta)

    def arrays(self, target: bool = False) -> list[np.ndarray]:
        """Copies of the weights and biases, in the order of :attr:`names`."""
        return [t.cpu().numpy().copy() for wb in (self.tlayers if target else self.layers)
                for t in wb]

    def load(self, online: np.ndarray, target: np.ndarray) -> None:
        """Set both parameter vectors (flat float32 arrays) and reset the optimiser."""
        import torch

        self.theta.copy_(torch.from_numpy(online))
        self.theta_t.copy_(torch.from_numpy(target))
        self.adam.reset()
