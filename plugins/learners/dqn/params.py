"""The parameters of the DQN learners and the torch import they need."""

from __future__ import annotations

import attrs

from capframe.errors import ConfigError
from capframe.validators import (
    at_least_one,
    non_negative,
    one_of,
    positive,
    unit_interval,
)

DEVICES = ("cpu", "cuda", "auto")
FEATURES = ("task", "one-hot")


def _hidden(instance, attribute, value):
    if not value or any(not isinstance(h, int) or isinstance(h, bool) or h < 1 for h in value):
        raise ValueError(f"{attribute.name} must be a non-empty list of positive layer widths, "
                         f"got {value!r}")


@attrs.frozen
class DQNParams:
    """DQN parameters. The paper has no DQN; defaults are Stable-Baselines3's DQN (batch 32,
    train_freq 4, MLP 64-64, Huber, clipping 10) except the paper's gamma (§VI-B) and, for
    tasks of a few hundred states, lr 1e-3 (SB3: 1e-4), buffer 50 000 (1 M),
    learning_starts 500 (100) and target_update 500 (10 000); loaded_learning_starts (32,
    one batch) is capframe's own (see its field)."""

    gamma: float = attrs.field(default=0.95, validator=unit_interval)
    """Discount factor (paper Fig. 2b)."""
    lr: float = attrs.field(default=1e-3, validator=positive)
    """Adam learning rate."""
    hidden: tuple[int, ...] = attrs.field(default=(64, 64), converter=tuple, validator=_hidden)
    """Widths of the hidden layers (ReLU) of the MLP."""
    batch_size: int = attrs.field(default=32, validator=at_least_one)
    """Transitions per gradient step."""
    buffer_size: int = attrs.field(default=50_000, validator=at_least_one)
    """Replay buffer capacity (oldest transitions are overwritten)."""
    learning_starts: int = attrs.field(default=500, validator=non_negative)
    """Transitions in the buffer before the first gradient step of a fresh network."""
    loaded_learning_starts: int = attrs.field(default=32, validator=non_negative)
    """The same for a network loaded from a checkpoint or copied (online learning starts
    from a copy of a pre-trained policy, with an empty buffer): its values are a policy
    already, so it learns once one batch is there (32) instead of staying frozen for
    ``learning_starts`` steps (docs/results/dqn.md)."""
    train_freq: int = attrs.field(default=4, validator=at_least_one)
    """Env steps per gradient step."""
    target_update: int = attrs.field(default=500, validator=at_least_one)
    """Env steps between copies of the online network into the target network."""
    huber_delta: float = attrs.field(default=1.0, validator=positive)
    """Huber loss: quadratic below this TD error, linear above."""
    max_grad_norm: float = attrs.field(default=10.0, validator=non_negative)
    """Clip the gradient's global norm to this (0: no clipping)."""
    features: str = attrs.field(default="task", validator=one_of(FEATURES))
    """Network input: the task's ``state_features`` (one-hot if it has none) or ``one-hot``."""
    seed: int = attrs.field(default=0, validator=non_negative)
    """Seeds the initial weights and the minibatch draws."""
    device: str = attrs.field(default="cpu", validator=one_of(DEVICES))
    """``cpu`` (default), ``cuda`` (an error if none is present) or ``auto`` (CUDA if
    present)."""
    threads: int = attrs.field(default=1, validator=non_negative)
    """``torch.set_num_threads`` when the learner is built (a process-wide setting; 1: one
    thread per worker process, so parallel workers do not contend; 0: leave it alone)."""
    ensemble: int = attrs.field(default=1, validator=at_least_one)
    """``dqn`` only: networks per policy. Above 1, each policy is an ensemble of this many
    DQNs (initial weights and minibatches from seeds derived from ``seed``) that learn from
    the same transitions, each sampling its own minibatches, and act on, and answer the
    bank with, the mean of their values: the approximation errors of independently
    initialised networks partly cancel (docs/results/dqn.md). Costs that many times the
    gradient steps; 1 is a plain DQN."""
    unknown_fraction: float = attrs.field(default=0.2, validator=unit_interval)
    """``dqn-conditioned`` only: share of pre-training episodes in which the network is not
    told the person's combination (trains the random-capability policy); 0.2 gives each of
    navigation's 4 combinations and "unknown" a fifth."""


def require_torch():
    """The ``torch`` module, or a :class:`ConfigError` saying how to install it."""
    try:
        import torch
    except ImportError:
        raise ConfigError("the dqn learners need torch: pip install -c constraints.txt "
                          "'capframe[dqn]'") from None
    return torch


def resolve_device(name: str) -> str:
    """``cpu``/``cuda``/``auto`` -> the torch device string, with a clear error."""
    torch = require_torch()
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("learner.device = 'cuda' but torch sees no CUDA device; use 'cpu' "
                          "or 'auto'")
    return name
