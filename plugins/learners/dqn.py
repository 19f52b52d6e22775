r"""A torch DQN on a task's discrete state index, and a capability-conditioned variant.

Two learners, swappable with ``tabular-q`` by the config's ``[learner] name`` alone:

* ``dqn``: one network per policy; the bank holds one per combination plus the
  random-capability one, exactly as with tabular Q-learning.
* ``dqn-conditioned``: one network ``Q(s, c)`` whose input is the state's features and the
  capability vector; it *is* the whole policy bank (:class:`ConditionedBank`).

With ``ensemble = M`` (``dqn`` only) each policy is a :class:`DQNEnsemble` of ``M`` such
networks acting on their mean: the bank's approximation errors, which decide the policy
evidence where the exact values nearly tie, partly cancel (docs/results/dqn.md,
"Replicates").

torch is imported only when a learner is built (``pip install 'capframe[dqn]'``).

**Observations.** The agent loop works on the task's state index (``reset_index`` /
``step_index``); the learner turns an index into a network input through a feature table
built once from :meth:`Task.state_features <capframe.interfaces.Task.state_features>`
(``features = "task"``) or a one-hot code of the index (``features = "one-hot"``, also the
fallback when the task has no features; a one-hot input times a weight matrix is a row
lookup, so the first layer is then an embedding and no ``n x n`` matrix is built). A batch
of inputs is one index op into that table. The choice keeps the loop and every evidence
source unchanged and gives every task with a state index DQN for free.

**Update** (Mnih et al. 2015, with the choices of Stable-Baselines3's DQN where the paper
is silent, so that the benchmark compares like with like)::

    every train_freq env steps, once the buffer holds learning_starts transitions
    (loaded_learning_starts for a network loaded from a checkpoint or copied):
        sample batch_size transitions uniformly from the replay buffer (with replacement)
        y = r                                                    if terminated
          = r + gamma * max_{a' in next mask} Q_target(s', a')   otherwise (also truncated)
        minimise Huber(Q(s, a) - y; delta = huber_delta) with Adam (lr), gradient norm
        clipped to max_grad_norm
    every target_update env steps: Q_target <- Q

The mask of the next state is stored with each transition (as an id into a small table of
distinct masks) and applied to the target's max: a masked action is never bootstrapped from.

**Exploration** is not the learner's: capframe's loops choose exploratory actions
(pre-training: epsilon linear from ``epsilon_start`` to ``epsilon_end`` over the episodes;
online: the paper's constant epsilon or ``epsilon_final``), so one schedule serves every
learner. The learner's :meth:`DQN.greedy_action` chooses only among enabled actions.

**Per-step cost.** The navigation experiment takes ~10 M steps, so acting must not run the
network per step. For tasks of at most ``TABLE_LIMIT`` states the learner caches
``Q(s, .)`` for every state, recomputed by blocks of states (one forward pass per block)
only when the weights changed and a value of that block is asked for; a greedy choice is
then a Python ``max`` over a cached row, like ``tabular-q``. The target network is kept as
a table, for every state and every distinct next-state mask, of the max of the target values
over the mask's actions, recomputed at each target sync (and when a new mask appears), so a
training step runs one forward and one backward pass (no target forward). Larger tasks evaluate the
target network per batch and cache acting values per state until the weights change.
Transitions go into preallocated numpy arrays (no per-step tensor allocation).

**Checkpoints.** :meth:`DQN.state_dict` holds the online and target weights (float32), the
env steps taken and the updates per state (``visits``, as ``tabular-q``, for the policy
evidence's ``min_state_visits``). The Adam moments and the replay buffer are not saved: a
checkpoint is a policy, and loading one starts a fresh optimiser and an empty buffer; a
loaded (or copied) network takes its first gradient step once the buffer holds
``loaded_learning_starts`` transitions (default one batch), not ``learning_starts``: online
learning from a pre-trained bank adapts to the person from the first episodes, as tabular
Q-learning does (waiting 500 steps left the random-capability policy frozen for the first
~30 evidence batches of the navigation experiment and lost present ``fast``, see
docs/results/dqn.md). :meth:`DQN.save` writes ``.safetensors`` or ``.npz`` by suffix, beside a JSON
manifest with the task, spaces, capability and action names, parameters, a checksum of the
feature table and the SHA-256 of the file; loading into another task or shapes fails with
saved against expected.

**Determinism.** Weights are initialised from a numpy generator seeded by ``seed`` (torch's
default ``Linear`` scheme, U(+-1/sqrt(fan_in))), minibatches are drawn from another stream
of the same seed, and no global RNG is touched (no ``torch.manual_seed``). On CPU with
``threads = 1`` two runs with one seed give bit-identical weights. Every policy of a bank
starts from the same initial network (common random numbers across combinations).

**Capability conditioning** (``dqn-conditioned``). The input is ``[features(s), code(c)]``
with ``code(c)_j = +1`` if capability ``j`` is present, ``-1`` if absent, and ``0`` for all
``j`` when the person is unknown (the random-capability policy). Pre-training runs the
random-capability episodes (``pretrain.random_episodes``, default ``episodes * 2**k``) once:
each episode the person is drawn uniformly, and the network is told their combination, or,
with probability ``unknown_fraction``, nothing (``code = 0``), which trains the random-
capability policy within the same network. ``policies[c]`` and ``random_policy`` are views of
the one network with a fixed code; ``bank.values`` answers all combinations with one forward
pass. Online learning starts from a copy of a view (an ordinary ``dqn`` learner whose code
is fixed).
"""

from __future__ import annotations

import hashlib
import itertools
import random
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import attrs
import numpy as np

import capframe
from capframe.bank import PolicyBank, add_outcomes, read_outcomes
from capframe.checkpoint import load_arrays, save_arrays
from capframe.errors import CheckpointError, ConfigError
from capframe.interfaces import Learner
from capframe.outcomes import OutcomeCounts, RecordingTask
from capframe.registry import ComponentSpec
from capframe.validators import (
    at_least_one,
    non_negative,
    one_of,
    positive,
    unit_interval,
)

DEVICES = ("cpu", "cuda", "auto")
FEATURES = ("task", "one-hot")
TABLE_LIMIT = 65536
"""Tasks with at most this many states keep acting and target values for every state."""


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
    ``learning_starts`` steps; measured on navigation in docs/results/dqn.md."""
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
    initialised networks partly cancel (measured on navigation, docs/results/dqn.md). Costs
    that many times the gradient steps; 1 is a plain DQN."""
    unknown_fraction: float = attrs.field(default=0.2, validator=unit_interval)
    """``dqn-conditioned`` only: share of pre-training episodes in which the network is not
    told the person's combination (trains the random-capability policy); 0.2 gives each of
    navigation's 4 combinations and "unknown" a fifth."""


def _torch():
    try:
        import torch
    except ImportError:
        raise ConfigError("the dqn learners need torch: pip install -c constraints.txt "
                          "'capframe[dqn]'") from None
    return torch


def resolve_device(name: str) -> str:
    """``cpu``/``cuda``/``auto`` -> the torch device string, with a clear error."""
    torch = _torch()
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("learner.device = 'cuda' but torch sees no CUDA device; use 'cpu' "
                          "or 'auto'")
    return name


def _init_weights(sizes: Sequence[int], seed: int) -> list[np.ndarray]:
    """torch's default Linear init, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), from a numpy stream."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0,)))
    out = []
    for fan_in, fan_out in itertools.pairwise(sizes):
        bound = 1.0 / np.sqrt(fan_in)
        out.append(rng.uniform(-bound, bound, (fan_in, fan_out)).astype(np.float32))
        out.append(rng.uniform(-bound, bound, fan_out).astype(np.float32))
    return out


def _digest(a: np.ndarray | None) -> str:
    return "one-hot" if a is None else hashlib.sha256(np.ascontiguousarray(a).tobytes()
                                                      ).hexdigest()[:16]


class _RowLearner(Learner):
    """What :class:`DQN` and :class:`DQNEnsemble` share: acting on a cached value row per
    state (``_row``, ``_all``) and checkpoint files with the learner's manifest (``meta``)."""

    def action_values(self, observation) -> np.ndarray:
        return np.array(self._row(int(observation)), dtype=np.float64)

    def greedy_action(self, observation, enabled: Sequence[int] | None = None) -> int:
        row = self._row(observation)
        # max() returns the first maximal element: ties go to the earliest enabled action
        return max(self._all if enabled is None else enabled, key=row.__getitem__)

    def save(self, path: str | Path) -> Path:
        """``.safetensors`` or ``.npz`` (by suffix) plus a JSON manifest (see module doc)."""
        return save_arrays(path, self.state_dict(), self.meta)

    def load(self, path: str | Path) -> None:
        arrays, _ = load_arrays(path, expected_meta=self.meta)
        self.load_state_dict(arrays)


class DQN(_RowLearner):
    """DQN over ``n_states`` state indices with a feature table (``features``: ``(n_states,
    d)`` or ``None`` for one-hot) and ``n_actions`` discrete actions.

    The MLP's parameters live in one flat float32 tensor (``layer{j}.weight`` is an
    ``(in, out)`` view, applied as ``x @ W + b``); a training step computes the gradient of
    the Huber loss by hand (three matrix products per layer) into a flat gradient tensor and
    takes one Adam step on the flat vectors: the same arithmetic as torch autograd plus
    ``torch.optim.Adam`` and ``clip_grad_norm_`` (a test checks them against each other),
    with far fewer tensor operations, which for a network this small is what costs: a
    training step took a third of the CPU time of the autograd version (one side-by-side
    measurement on the navigation network, 605 against 1849 microseconds).
    """

    observation_kind = "index"
    BETAS = (0.9, 0.999)
    """Adam's moment decays (torch's defaults, as Stable-Baselines3 uses them)."""
    ADAM_EPS = 1e-8

    def __init__(self, n_states: int, n_actions: int, params: DQNParams | None = None,
                 features: np.ndarray | None = None, meta: dict[str, Any] | None = None,
                 block: int | None = None):
        torch = _torch()
        if n_states <= 0 or n_actions <= 0:
            raise ValueError(f"need n_states > 0 and n_actions > 0, got {n_states}, {n_actions}")
        self.params = p = params or DQNParams()
        if p.threads and torch.get_num_threads() != p.threads:
            torch.set_num_threads(p.threads)
        self.device = torch.device(resolve_device(p.device))
        self.n_states, self.n_actions = n_states, n_actions
        if features is not None:
            features = np.asarray(features, dtype=np.float32)
            if features.ndim != 2 or features.shape[0] != n_states:
                raise ConfigError(f"state features must be ({n_states}, d), "
                                  f"got {features.shape}")
            if not np.all(np.isfinite(features)):
                raise ConfigError("state features contain non-finite values")
        self.features = features
        self.in_dim = n_states if features is None else features.shape[1]
        self.meta = {"learner": type(self).__name__, "n_states": int(n_states),
                     "n_actions": int(n_actions), "input": int(self.in_dim),
                     "features": _digest(features), "params": attrs.asdict(p)}
        self.meta.update(meta or {})
        self._sizes = (self.in_dim, *p.hidden, n_actions)
        dev = self.device
        self._F = None if features is None else torch.from_numpy(features).to(dev)
        init = _init_weights(self._sizes, p.seed)
        self._shapes = [w.shape for w in init]
        self._theta = torch.from_numpy(np.concatenate([w.ravel() for w in init])).to(dev)
        self._grad = torch.zeros_like(self._theta)
        self._theta_t = self._theta.clone()
        self._layers = self._views(self._theta)
        self._glayers = self._views(self._grad)
        self._tlayers = self._views(self._theta_t)
        self._small = n_states <= TABLE_LIMIT
        self._block = block or min(n_states, 512)
        """Acting values are recomputed by blocks of this many states, when first asked
        for after the weights changed (an episode of the conditioned network stays in the
        block of one capability code)."""
        self._all_idx = torch.arange(n_states, device=dev) if self._small else None
        self._all = list(range(n_actions))
        self.steps = 0
        """Env steps (transitions) seen by :meth:`update`."""
        self.visits: list[int] = [0] * n_states
        """Updates made in each state (saved with the weights)."""
        self._starts = p.learning_starts
        self._reset_optimiser()
        self._reset_buffer()
        self._sync_target()
        self._dirty = True
        self._rows: Any = None
        self._qtab: np.ndarray | None = None

    @property
    def _torch(self):
        import torch

        return torch

    # -- the network ----------------------------------------------------------------------
    def _views(self, flat) -> list[tuple[Any, Any]]:
        out, at = [], 0
        for j in range(0, len(self._shapes), 2):
            (i, o), (o2,) = self._shapes[j], self._shapes[j + 1]
            w = flat[at:at + i * o].view(i, o)
            at += i * o
            b = flat[at:at + o2]
            at += o2
            out.append((w, b))
        return out

    def _forward(self, layers, idx, keep: bool = False):
        """Q(s, .) for a long tensor of state indices; ``keep``: also the layer inputs."""
        torch = self._torch
        w, b = layers[0]
        if self._F is None:
            x = None
            z = torch.index_select(w, 0, idx).add_(b)
        else:
            x = self._F[idx]
            z = torch.addmm(b, x, w)
        inputs = [x]
        for w, b in layers[1:]:
            h = torch.relu(z)
            inputs.append(h)
            z = torch.addmm(b, h, w)
        return (z, inputs) if keep else z

    def _sync_target(self) -> None:
        self._theta_t.copy_(self._theta)
        if self._small:
            with self._torch.no_grad():
                self._target_q = self._forward(self._tlayers, self._all_idx)
            self._masked_max()

    def _masked_max(self) -> None:
        """``(masks, n_states)``: max target value over each stored mask's actions."""
        q = self._target_q.unsqueeze(0).masked_fill(~self._masks.unsqueeze(1), float("-inf"))
        self._target_max = q.max(dim=2).values

    def _refresh(self) -> None:
        """After the weights changed: every cached acting value is stale."""
        if self._small:
            if self._qtab is None:
                self._qtab = np.empty((self.n_states, self.n_actions), dtype=np.float32)
            self._stale = [True] * -(-self.n_states // self._block)
            self._rows = [None] * self.n_states
        else:
            self._rows = {}
        self._dirty = False

    def _fill(self, b: int) -> None:
        """Acting values of block ``b``: one forward pass (small tasks)."""
        lo = b * self._block
        hi = min(self.n_states, lo + self._block)
        self._qtab[lo:hi] = self._forward(self._layers, self._all_idx[lo:hi]).cpu().numpy()
        self._stale[b] = False

    def _row(self, s: int) -> list[float]:
        if self._dirty:
            self._refresh()
        row = self._rows[s] if self._small else self._rows.get(s)
        if row is None:
            if self._small:
                b = s // self._block
                if self._stale[b]:
                    self._fill(b)
                row = self._qtab[s].tolist()
            else:
                idx = self._torch.tensor([s], device=self.device)
                row = self._forward(self._layers, idx)[0].cpu().tolist()
            self._rows[s] = row
        return row

    # -- acting (action_values, greedy_action: _RowLearner) ---------------------------------
    def batch_action_values(self, observations: Sequence) -> np.ndarray:
        idx = np.asarray(observations, dtype=np.intp)
        if self._small:
            if self._dirty:
                self._refresh()
            for b in np.unique(idx // self._block).tolist():
                if self._stale[b]:
                    self._fill(b)
            return self._qtab[idx].astype(np.float64)
        t = self._torch.from_numpy(idx.astype(np.int64)).to(self.device)
        return self._forward(self._layers, t).cpu().numpy().astype(np.float64)

    # -- learning ---------------------------------------------------------------------------
    def _reset_optimiser(self) -> None:
        self._m1 = self._torch.zeros_like(self._theta)
        self._m2 = self._torch.zeros_like(self._theta)
        self._adam_t = 0

    def _reset_buffer(self) -> None:
        p = self.params
        cap = p.buffer_size
        self._ints = np.zeros((4, cap), dtype=np.int64)  # s, a, s', next-mask id
        self._floats = np.zeros((2, cap), dtype=np.float32)  # r, gamma * (1 - terminated)
        self._pos = self._size = 0
        self._rng = np.random.default_rng(np.random.SeedSequence(p.seed, spawn_key=(1,)))
        # distinct next-state masks: id 0 is "all actions"
        self._mask_rows = [np.ones(self.n_actions, dtype=bool)]
        self._mask_of: dict[bytes, int] = {self._mask_rows[0].tobytes(): 0}
        self._mask_by_obj: dict[int, tuple[Any, int]] = {}
        self._masks = self._torch.from_numpy(np.stack(self._mask_rows)).to(self.device)
        if self._small and hasattr(self, "_target_q"):
            self._masked_max()

    def _mask_id(self, enabled) -> int:
        hit = self._mask_by_obj.get(id(enabled))
        if hit is not None and hit[0] is enabled:  # the loops pass cached lists
            return hit[1]
        row = np.zeros(self.n_actions, dtype=bool)
        row[np.asarray(list(enabled), dtype=np.intp)] = True
        if not row.any():
            raise ValueError("next_enabled is empty: a state needs at least one action")
        key = row.tobytes()
        mid = self._mask_of.get(key)
        if mid is None:
            mid = self._mask_of[key] = len(self._mask_rows)
            self._mask_rows.append(row)
            self._masks = self._torch.from_numpy(np.stack(self._mask_rows)).to(self.device)
            if self._small:
                self._masked_max()
        if len(self._mask_by_obj) > 4096:  # callers that build a new list every step
            self._mask_by_obj.clear()
        self._mask_by_obj[id(enabled)] = (enabled, mid)  # the reference keeps the id unique
        return mid

    def update(self, observation, action, reward, next_observation, terminated, truncated,
               next_enabled=None) -> None:
        i = self._pos
        ints, floats = self._ints, self._floats
        ints[0, i] = observation
        ints[1, i] = action
        ints[2, i] = next_observation
        ints[3, i] = 0 if next_enabled is None else self._mask_id(next_enabled)
        floats[0, i] = reward
        floats[1, i] = 0.0 if terminated else self.params.gamma
        i += 1
        cap = ints.shape[1]
        self._pos = 0 if i == cap else i
        if self._size < cap:
            self._size += 1
        self.visits[observation] += 1
        self.steps = n = self.steps + 1
        p = self.params
        if n % p.train_freq == 0 and self._size >= self._starts:
            self._train_step()
        if n % p.target_update == 0:
            self._sync_target()

    def _batch(self):
        """A minibatch: (s, a, s', mask id, r, discount) tensors."""
        torch = self._torch
        idx = self._rng.integers(0, self._size, size=self.params.batch_size)
        ints = torch.from_numpy(self._ints[:, idx]).to(self.device)
        floats = torch.from_numpy(self._floats[:, idx]).to(self.device)
        return ints[0], ints[1], ints[2], ints[3], floats[0], floats[1]

    def _targets(self, s2, m, r, disc):
        """``r + gamma * max_{a' in mask} Q_target(s', a')`` (0 bootstrap when terminated)."""
        if self._small:
            best = self._target_max[m, s2]
        else:
            q2 = self._forward(self._tlayers, s2)
            best = q2.masked_fill(~self._masks[m], float("-inf")).max(dim=1).values
        return self._torch.addcmul(r, disc, best)

    def _gradient(self, s, a, y) -> None:
        """Gradient of ``mean Huber(Q(s, a) - y)`` into the flat gradient tensor."""
        torch = self._torch
        q, inputs = self._forward(self._layers, s, keep=True)
        rows = torch.arange(len(a), device=self.device)
        delta = self.params.huber_delta
        dq = torch.zeros_like(q)
        dq[rows, a] = (q[rows, a] - y).clamp_(-delta, delta).div_(len(a))
        dz = dq
        for j in range(len(self._layers) - 1, 0, -1):
            h = inputs[j]
            gw, gb = self._glayers[j]
            torch.mm(h.t(), dz, out=gw)
            torch.sum(dz, 0, out=gb)
            dz = torch.mm(dz, self._layers[j][0].t()).mul_(h > 0)
        gw, gb = self._glayers[0]
        if self._F is None:
            gw.zero_()
            gw.index_add_(0, s, dz)
        else:
            torch.mm(inputs[0].t(), dz, out=gw)
        torch.sum(dz, 0, out=gb)

    def _adam_step(self) -> None:
        """``clip_grad_norm_`` then one ``torch.optim.Adam`` step, on the flat vectors."""
        torch = self._torch
        p = self.params
        g = self._grad
        if p.max_grad_norm > 0:
            coef = (p.max_grad_norm / (torch.linalg.vector_norm(g) + 1e-6)).clamp_(max=1.0)
            g.mul_(coef)
        b1, b2 = self.BETAS
        self._adam_t = t = self._adam_t + 1
        self._m1.lerp_(g, 1.0 - b1)
        self._m2.mul_(b2).addcmul_(g, g, value=1.0 - b2)
        denom = (self._m2.sqrt() / ((1.0 - b2 ** t) ** 0.5)).add_(self.ADAM_EPS)
        self._theta.addcdiv_(self._m1, denom, value=-p.lr / (1.0 - b1 ** t))

    def _train_step(self) -> None:
        s, a, s2, m, r, disc = self._batch()
        self._gradient(s, a, self._targets(s2, m, r, disc))
        self._adam_step()
        self._dirty = True

    # -- parameters ---------------------------------------------------------------------
    def _names(self) -> list[str]:
        return [f"layer{j // 2}.{'weight' if j % 2 == 0 else 'bias'}" for j in
                range(len(self._shapes))]

    def _arrays(self, layers) -> list[np.ndarray]:
        return [t.cpu().numpy().copy() for wb in layers for t in wb]

    def state_dict(self) -> dict[str, np.ndarray]:
        out = {}
        names = self._names()
        out.update(zip(names, self._arrays(self._layers)))
        out.update(zip(["target." + n for n in names], self._arrays(self._tlayers)))
        out["steps"] = np.array([self.steps], dtype=np.int64)  # 1-d (older checkpoints store it so)
        out["visits"] = np.array(self.visits, dtype=np.int64)
        return out

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        torch = self._torch
        names = self._names()
        want = names + ["target." + n for n in names]
        missing = [k for k in want if k not in state]
        if missing:
            raise CheckpointError(f"dqn state lacks arrays {missing}; saved {sorted(state)}")
        arrays = {}
        for k in want:
            v = np.asarray(state[k])
            shape = tuple(self._shapes[names.index(k.removeprefix("target."))])
            if v.shape != shape:
                raise CheckpointError(f"dqn array {k!r}: saved shape {v.shape}, expected "
                                      f"{shape} (network {list(self._sizes)})")
            if not np.all(np.isfinite(v)):
                raise CheckpointError(f"dqn array {k!r} contains non-finite values")
            arrays[k] = v.astype(np.float32)
        visits = state.get("visits")
        if visits is not None and np.shape(visits) != (self.n_states,):
            raise CheckpointError(f"dqn visit counts: saved shape {np.shape(visits)}, "
                                  f"expected ({self.n_states},)")
        for prefix, flat in (("", self._theta), ("target.", self._theta_t)):
            flat.copy_(torch.from_numpy(np.concatenate([arrays[prefix + n].ravel()
                                                        for n in names])))
        if self._small:
            self._target_q = self._forward(self._tlayers, self._all_idx)
        self.steps = int(np.asarray(state.get("steps", 0)).ravel()[0])
        self.visits = [0] * self.n_states if visits is None else [int(v) for v in visits]
        self._reset_optimiser()
        self._reset_buffer()
        self._starts = self.params.loaded_learning_starts
        self._dirty = True

    def copy(self) -> DQN:
        new = DQN(self.n_states, self.n_actions, self.params, self.features, self.meta,
                  self._block if self._block < self.n_states else None)
        new.load_state_dict(self.state_dict())
        return new


# ------------------------------------------------------------------------------------------
# building from a task
# ------------------------------------------------------------------------------------------


def task_meta(task) -> dict[str, Any]:
    """What a checkpoint must match: the task, its spaces and names."""
    return {"task": type(task).__name__,
            "capabilities": list(task.capability_space.names),
            "actions": list(task.action_names),
            "observation_space": repr(getattr(task, "observation_space", None))}


def task_features(params: DQNParams, task) -> np.ndarray | None:
    n = getattr(task, "n_discrete_states", 0)
    if not n:
        raise ConfigError(f"dqn needs a task with a discrete state index (n_discrete_states "
                          f"> 0); {type(task).__name__} has none")
    if params.features == "one-hot":
        return None
    feats = task.state_features() if hasattr(task, "state_features") else None
    return None if feats is None else np.asarray(feats, dtype=np.float32)


def _factory(params: DQNParams, task) -> DQN | DQNEnsemble:
    feats = task_features(params, task)
    if params.ensemble > 1:
        return DQNEnsemble(task.n_discrete_states, task.action_space.n, params, feats,
                           task_meta(task))
    return DQN(task.n_discrete_states, task.action_space.n, params, feats, task_meta(task))


def member_seeds(seed: int, m: int) -> list[int]:
    """Seeds of an ensemble's ``m`` networks, derived from ``seed`` (distinct from the seeds
    of other ensembles' members, unlike ``seed + i``)."""
    return [int(x) for x in np.random.SeedSequence(seed, spawn_key=(2,)).generate_state(m)]


class DQNEnsemble(_RowLearner):
    """``params.ensemble`` DQNs trained on the same transitions, acting on their mean.

    Every transition goes to every member (each keeps its replay buffer and draws its own
    minibatches, from its own seed); :meth:`action_values` and the bank's values are the
    members' mean, greedy choices the argmax of the mean over the enabled actions. The
    checkpoint holds each member's arrays under ``member{i}.``. Costs ``ensemble`` times
    the gradient steps of one DQN, the same environment steps."""

    observation_kind = "index"

    def __init__(self, n_states: int, n_actions: int, params: DQNParams,
                 features: np.ndarray | None = None, meta: dict[str, Any] | None = None):
        if params.ensemble < 2:
            raise ConfigError(f"DQNEnsemble needs ensemble >= 2, got {params.ensemble}")
        self.params = params
        self.n_states, self.n_actions = n_states, n_actions
        self.features = features
        self.members = [DQN(n_states, n_actions, attrs.evolve(params, seed=sd), features, meta)
                        for sd in member_seeds(params.seed, params.ensemble)]
        self.meta = dict(self.members[0].meta, learner=type(self).__name__,
                         params=attrs.asdict(params))
        self._all = list(range(n_actions))
        self._rows: dict[int, list[float]] = {}
        self._version = self._adam_t

    @property
    def _adam_t(self) -> int:
        """Gradient steps of the first member (0: the ensemble has not learned yet). The
        members see the same transitions with the same schedule, so they take their
        gradient steps together: this changes exactly when the mean's weights do."""
        return self.members[0]._adam_t

    @property
    def steps(self) -> int:
        return self.members[0].steps

    @property
    def visits(self) -> list[int]:
        return self.members[0].visits

    def _row(self, s: int) -> list[float]:
        row = self._rows.get(s)
        if row is None:
            row = self._rows[s] = [sum(v) / len(self.members) for v in
                                   zip(*(m._row(s) for m in self.members))]
        return row

    def batch_action_values(self, observations: Sequence) -> np.ndarray:
        return np.mean([m.batch_action_values(observations) for m in self.members], axis=0)

    def update(self, observation, action, reward, next_observation, terminated, truncated,
               next_enabled=None) -> None:
        for m in self.members:
            m.update(observation, action, reward, next_observation, terminated, truncated,
                     next_enabled)
        version = self._adam_t
        if version != self._version:
            self._version = version
            self._rows = {}

    def state_dict(self) -> dict[str, np.ndarray]:
        return {f"member{i}.{k}": v for i, m in enumerate(self.members)
                for k, v in m.state_dict().items()}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        saved = sorted({k.split(".", 1)[0] for k in state if k.startswith("member")})
        want = [f"member{i}" for i in range(len(self.members))]
        if set(saved) != set(want):
            raise CheckpointError(f"dqn ensemble: saved members {saved}, expected {want} "
                                  f"(ensemble = {len(self.members)})")
        for i, m in enumerate(self.members):
            prefix = f"member{i}."
            m.load_state_dict({k[len(prefix):]: v for k, v in state.items()
                               if k.startswith(prefix)})
        self._rows = {}
        self._version = self._adam_t

    def copy(self) -> DQNEnsemble:
        new = DQNEnsemble(self.n_states, self.n_actions, self.params, self.features,
                          self.members[0].meta)
        new.load_state_dict(self.state_dict())
        return new


# ------------------------------------------------------------------------------------------
# the capability-conditioned network and its bank
# ------------------------------------------------------------------------------------------


def condition_codes(k: int) -> np.ndarray:
    """``(2**k + 1, k)``: row ``c`` codes combination ``c`` (+1 present, -1 absent); the last
    row (zeros) codes an unknown person."""
    combos = np.arange(2 ** k)[:, None]
    bits = (combos >> np.arange(k)[None, :]) & 1
    return np.vstack([2.0 * bits - 1.0, np.zeros((1, k))]).astype(np.float32)


def conditioned_features(params: DQNParams, task) -> np.ndarray:
    """``((2**k + 1) * n, d + k)``: row ``slot * n + s`` is ``[features(s), code(slot)]``."""
    n = task.n_discrete_states
    feats = task_features(params, task)
    if feats is None:
        if n > 4096:
            raise ConfigError(f"dqn-conditioned needs state features for a task of {n} states "
                              "(a one-hot input would be n x n); give the task state_features()")
        feats = np.eye(n, dtype=np.float32)
    codes = condition_codes(task.capability_space.k)
    slots = len(codes)
    return np.hstack([np.tile(feats, (slots, 1)), np.repeat(codes, n, axis=0)])


def conditioned_master(params: DQNParams, task) -> tuple[DQN, int]:
    """The one network, over the augmented index ``slot * n + s``, and ``n``."""
    if params.ensemble != 1:
        raise ConfigError(f"learner.ensemble = {params.ensemble}: dqn-conditioned is one "
                          "network; ensembles are for dqn (one ensemble per policy)")
    n = task.n_discrete_states
    feats = conditioned_features(params, task)
    meta = task_meta(task)
    meta["conditioned"] = True
    return DQN(len(feats), task.action_space.n, params, feats, meta, block=n), n


def view(master: DQN, slot: int, n: int) -> DQN:
    """A learner over the base index with the condition fixed to ``slot``, sharing the
    master's weights (read-only use: build views of a finished network)."""
    v = DQN.__new__(DQN)
    v.__dict__.update(master.__dict__)
    part = slice(slot * n, (slot + 1) * n)
    v.n_states = n
    v.features = master.features[part]
    v._F = master._F[part]
    v._all_idx = v._torch.arange(n, device=master.device) if master._small else None
    v.visits = master.visits[part]
    v.meta = dict(master.meta, n_states=n, features=_digest(v.features), slot=slot)
    v._dirty, v._rows, v._qtab = True, None, None
    if master._small:
        v._target_q = master._target_q[part]
    v._reset_buffer()
    return v


class ConditionedBank(PolicyBank):
    """A policy bank answered by one network ``Q(s, c)``: ``policies[c]`` and
    ``random_policy`` are views with a fixed capability code; :meth:`values` is one forward
    pass for every combination."""

    def __init__(self, space, action_names, master: DQN, n_states: int,
                 meta: dict[str, Any] | None = None, outcomes=None):
        self.master, self.n_states = master, n_states
        slots = space.n_combinations
        super().__init__(space, action_names, [view(master, c, n_states) for c in range(slots)],
                         view(master, slots, n_states), meta, outcomes)

    def values(self, observations: Sequence) -> np.ndarray:
        obs = np.asarray(observations, dtype=np.intp)
        slots = self.space.n_combinations
        idx = (np.arange(slots)[:, None] * self.n_states + obs[None, :]).ravel()
        return self.master.batch_action_values(idx).reshape(slots, len(obs), self.n_actions)

    def save(self, path: str | Path) -> Path:
        meta = dict(self.meta)
        meta.update(capabilities=list(self.space.names), actions=list(self.action_names),
                    learner="DQN", bank="conditioned")
        arrays = {f"conditioned.{k}": v for k, v in self.master.state_dict().items()}
        add_outcomes(arrays, meta, self.outcomes)
        return save_arrays(path, arrays, meta)

    @classmethod
    def load_for(cls, path, space, action_names, params: DQNParams, task,
                 expected_meta: dict[str, Any] | None = None) -> ConditionedBank:
        expected = {"capabilities": list(space.names), "actions": list(action_names),
                    "learner": "DQN", "bank": "conditioned"}
        expected.update(expected_meta or {})
        arrays, meta = load_arrays(path, expected_meta=expected)
        outcomes = read_outcomes(arrays, meta, path)
        master, n = conditioned_master(params, task)
        state = {k.removeprefix("conditioned."): v for k, v in arrays.items()
                 if k.startswith("conditioned.")}
        master.load_state_dict(state)
        return cls(space, action_names, master, n, meta, outcomes)


class _ConditionedTask:
    """Pre-training adapter: the task's episodes with random persons, indices shifted to the
    slot of the person's combination (or the unknown slot with ``unknown_fraction``)."""

    def __init__(self, task, fraction: float, rng: random.Random):
        self.task, self.fraction, self.rng = task, fraction, rng
        self.n = task.n_discrete_states
        self.action_space = task.action_space
        self.has_action_validity = getattr(task, "has_action_validity", False)
        self.unknown = task.capability_space.n_combinations
        self.offset = 0

    def valid_actions(self, state):
        return self.task.valid_actions(state % self.n)

    def reset_index(self, *, seed=None):
        s = self.task.reset_index(seed=seed)
        slot = self.unknown if self.rng.random() < self.fraction else self.task.combination
        self.offset = slot * self.n
        return s + self.offset

    def step_index(self, action):
        s, r, te, tr = self.task.step_index(action)
        return s + self.offset, r, te, tr


class ConditionedBankBuilder:
    """``ComponentSpec.bank`` of ``dqn-conditioned``: pre-train and load the one network."""

    @staticmethod
    def pretrain(cfg, workers=None) -> ConditionedBank:
        from capframe import seeding
        from capframe.agent import pretrain_policy
        from capframe.experiment import bank_meta, bank_quality, make_task

        task = make_task(cfg, capabilities=None)
        space = task.capability_space
        n_comb = space.n_combinations
        episodes = cfg.pretrain.random_episodes or cfg.pretrain.episodes * n_comb
        task.reset_index(seed=seeding.int_seed(cfg.seed, seeding.PRETRAIN, n_comb, 0))
        master, n = conditioned_master(cfg.learner.params, task)
        outcomes = OutcomeCounts(n_comb)
        adapter = _ConditionedTask(RecordingTask(task, outcomes),
                                   cfg.learner.params.unknown_fraction,
                                   seeding.python_rng(cfg.seed, seeding.PRETRAIN, n_comb, 2))
        pretrain_policy(adapter, master, cfg.pretrain, episodes,
                        seeding.python_rng(cfg.seed, seeding.PRETRAIN, n_comb, 1))
        meta = bank_meta(cfg)
        meta.update(pretrain=attrs.asdict(cfg.pretrain), seed=cfg.seed,
                    pretrain_env_steps=master.steps)
        bank = ConditionedBank(space, task.action_names, master, n, meta, outcomes)
        bank.meta["greedy_returns"] = bank_quality(cfg, space, bank.policies, bank.random_policy)
        return bank

    @staticmethod
    def load(cfg, path) -> ConditionedBank:
        from capframe.experiment import bank_meta, make_task

        task = make_task(cfg)
        return ConditionedBank.load_for(path, task.capability_space, task.action_names,
                                        cfg.learner.params, task, expected_meta=bank_meta(cfg))


def _conditioned_factory(params: DQNParams, task) -> DQN:
    """A ``dqn-conditioned`` learner on its own: the network with an unknown person (the
    random-capability policy), an ordinary DQN over the task's state index."""
    master, n = conditioned_master(params, task)
    return view(master, task.capability_space.n_combinations, n).copy()


@capframe.hookimpl
def capframe_register_learners():
    return [
        ComponentSpec(name="dqn", kind="learner", factory=_factory, params=DQNParams,
                      description="torch DQN on the task's state features (one network per "
                                  "policy)"),
        ComponentSpec(name="dqn-conditioned", kind="learner", factory=_conditioned_factory,
                      params=DQNParams, bank=ConditionedBankBuilder,
                      description="torch DQN Q(s, c): one capability-conditioned network as "
                                  "the whole policy bank"),
    ]
