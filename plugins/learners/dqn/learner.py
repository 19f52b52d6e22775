r"""The ``dqn`` learner: a DQN on a task's discrete state index.

**Observations.** The agent loop works on the task's state index (``reset_index`` /
``step_index``); the learner turns an index into a network input through a feature table
built once from :meth:`Task.state_features <capframe.interfaces.Task.state_features>`
(``features = "task"``) or a one-hot code of the index (``features = "one-hot"``, also the
fallback when the task has no features; the first layer is then an embedding). A batch of
inputs is one index op into that table, so the loop and every evidence source stay
unchanged and every task with a state index gets DQN for free.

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

**Exploration** is not the learner's: capframe's loops choose exploratory actions, so one
schedule serves every learner. :meth:`DQN.greedy_action` chooses only among enabled actions.

**Per-step cost.** Acting reads cached values (:mod:`.values`). For tasks of at most
``TABLE_LIMIT`` states the target network is kept as a table, for every state and every
distinct next-state mask, of the max of the target values over the mask's actions,
recomputed at each target sync (and when a new mask appears), so a training step runs one
forward and one backward pass. Larger tasks evaluate the target network per batch.

**Determinism.** Weights are initialised from a numpy generator seeded by ``seed`` (torch's
default ``Linear`` scheme), minibatches are drawn from another stream of the same seed, and
no global RNG is touched (no ``torch.manual_seed``). On CPU with ``threads = 1`` two runs
with one seed give bit-identical weights.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import attrs
import numpy as np

from capframe.checkpoint import load_arrays, save_arrays
from capframe.errors import ConfigError
from capframe.interfaces import Learner

from .checkpoint import network_state, read_network_state
from .network import QNetwork, forward
from .params import DQNParams, require_torch, resolve_device
from .replay import ReplayBuffer
from .values import TABLE_LIMIT, VALUE_BLOCK, ValueCache


def feature_digest(a: np.ndarray | None) -> str:
    """A short checksum of a feature table for the manifest (``one-hot`` for none)."""
    return "one-hot" if a is None else hashlib.sha256(np.ascontiguousarray(a).tobytes()
                                                      ).hexdigest()[:16]


def _checked_features(features, n_states: int) -> np.ndarray | None:
    if features is None:
        return None
    features = np.asarray(features, dtype=np.float32)
    if features.ndim != 2 or features.shape[0] != n_states:
        raise ConfigError(f"state features must be ({n_states}, d), got {features.shape}")
    if not np.all(np.isfinite(features)):
        raise ConfigError("state features contain non-finite values")
    return features


class RowLearner(Learner):
    """What the DQN learners share: acting on a cached value row per state (``_row``,
    ``_all``) and checkpoint files with the learner's manifest (``meta``)."""

    def action_values(self, observation) -> np.ndarray:
        return np.array(self._row(int(observation)), dtype=np.float64)

    def greedy_action(self, observation, enabled: Sequence[int] | None = None) -> int:
        row = self._row(observation)
        # max() returns the first maximal element: ties go to the earliest enabled action
        return max(self._all if enabled is None else enabled, key=row.__getitem__)

    def save(self, path: str | Path) -> Path:
        """``.safetensors`` or ``.npz`` (by suffix) plus a JSON manifest (:mod:`.checkpoint`)."""
        return save_arrays(path, self.state_dict(), self.meta)

    def load(self, path: str | Path) -> None:
        arrays, _ = load_arrays(path, expected_meta=self.meta)
        self.load_state_dict(arrays)


class DQN(RowLearner):
    """DQN over ``n_states`` state indices with a feature table (``features``: ``(n_states,
    d)`` or ``None`` for one-hot) and ``n_actions`` discrete actions; the network, its
    hand-written gradient and Adam step are :class:`~.network.QNetwork`'s. ``block``: states
    per forward pass when acting values are refilled (default ``VALUE_BLOCK``). ``rows``:
    instead of a table, an object that builds the input rows of a tensor of indices on
    demand (``rows[idx]``, ``rows.width``, ``rows.digest``; ``dqn-conditioned`` at large
    ``k``); the learner then keeps no table over its states (acting and target values per
    batch, as for a task of more than ``TABLE_LIMIT`` states)."""

    def __init__(self, n_states: int, n_actions: int, params: DQNParams | None = None,
                 features: np.ndarray | None = None, meta: dict[str, Any] | None = None,
                 block: int | None = None, rows=None):
        torch = require_torch()
        if n_states <= 0 or n_actions <= 0:
            raise ValueError(f"need n_states > 0 and n_actions > 0, got {n_states}, {n_actions}")
        self.params = p = params or DQNParams()
        if p.threads and torch.get_num_threads() != p.threads:
            torch.set_num_threads(p.threads)
        self.device = dev = torch.device(resolve_device(p.device))
        self.n_states, self.n_actions = n_states, n_actions
        self.features = features = _checked_features(features, n_states)
        if rows is not None and features is not None:
            raise ValueError("give a feature table or a row source, not both")
        self._row_source = rows
        self.in_dim = rows.width if rows is not None else \
            n_states if features is None else features.shape[1]
        self.meta = {"learner": type(self).__name__, "n_states": int(n_states),
                     "n_actions": int(n_actions), "input": int(self.in_dim),
                     "features": rows.digest if rows is not None else feature_digest(features),
                     "params": attrs.asdict(p)}
        self.meta.update(meta or {})
        self.net = QNetwork((self.in_dim, *p.hidden, n_actions), p.seed, dev, p.lr,
                            p.max_grad_norm)
        self._F = rows if rows is not None else \
            None if features is None else torch.from_numpy(features).to(dev)
        self._small = rows is None and n_states <= TABLE_LIMIT
        self._block = block or min(n_states, VALUE_BLOCK)
        self._all_idx = torch.arange(n_states, device=dev) if self._small else None
        self._values = ValueCache(self.net.layers, self._F, n_states, n_actions,
                                  self._all_idx, self._block, dev)
        self._all = list(range(n_actions))
        self.steps = 0
        """Env steps (transitions) seen by :meth:`update`."""
        self.visits: list[int] = [0] * n_states
        """Updates made in each state (saved with the weights)."""
        self._starts = p.learning_starts
        self._buffer = self._new_buffer()
        self._sync_target()

    @property
    def gradient_steps(self) -> int:
        """Gradient steps since the network was built, loaded or copied."""
        return self.net.adam.t

    @property
    def _adam_t(self) -> int:
        # the old name, read by experiments/dqn_fast_trace.py: remove once it reads
        # gradient_steps
        return self.gradient_steps

    def _new_buffer(self) -> ReplayBuffer:
        p = self.params
        return ReplayBuffer(p.buffer_size, self.n_actions, p.seed, self.device)

    # -- acting (action_values, greedy_action: RowLearner) ----------------------------------
    def _row(self, s: int) -> list[float]:
        return self._values.row(s)

    def batch_action_values(self, observations: Sequence) -> np.ndarray:
        return self._values.batch(observations)

    # -- the target network ----------------------------------------------------------------
    def _sync_target(self) -> None:
        self.net.sync_target()
        if self._small:
            import torch

            with torch.no_grad():
                self._target_q = forward(self.net.tlayers, self._F, self._all_idx)
            self._masked_max()

    def _masked_max(self) -> None:
        """``(masks, n_states)``: max target value over each stored mask's actions."""
        masks = self._buffer.masks.tensor
        q = self._target_q.unsqueeze(0).masked_fill(~masks.unsqueeze(1), float("-inf"))
        self._target_max = q.max(dim=2).values
        self._target_masks = masks

    def _targets(self, s2, m, r, disc):
        """``r + gamma * max_{a' in mask} Q_target(s', a')`` (0 bootstrap when terminated)."""
        import torch

        masks = self._buffer.masks.tensor
        if self._small:
            if masks is not self._target_masks:  # a new mask since the last sync
                self._masked_max()
            best = self._target_max[m, s2]
        else:
            q2 = forward(self.net.tlayers, self._F, s2)
            best = q2.masked_fill(~masks[m], float("-inf")).max(dim=1).values
        return torch.addcmul(r, disc, best)

    # -- learning ---------------------------------------------------------------------------
    def update(self, observation, action, reward, next_observation, terminated, truncated,
               next_enabled=None) -> None:
        p = self.params
        buf = self._buffer
        mid = 0 if next_enabled is None else buf.masks.id_of(next_enabled)
        buf.add(observation, action, reward, next_observation,
                0.0 if terminated else p.gamma, mid)
        self.visits[observation] += 1
        self.steps = n = self.steps + 1
        if n % p.train_freq == 0 and buf.size >= self._starts:
            self._train_step()
        if n % p.target_update == 0:
            self._sync_target()

    def _batch(self):
        """A minibatch: (s, a, s', mask id, r, discount) tensors."""
        return self._buffer.sample(self.params.batch_size)

    def _train_step(self) -> None:
        s, a, s2, m, r, disc = self._batch()
        self.net.gradient(self._F, s, a, self._targets(s2, m, r, disc), self.params.huber_delta)
        self.net.step()
        self._values.invalidate()

    # -- parameters (see .checkpoint) -------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        return network_state(self.net, self.steps, self.visits)

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        online, target, self.steps, self.visits = read_network_state(state, self.net,
                                                                     self.n_states)
        self.net.load(online, target)
        self._buffer = self._new_buffer()
        if self._small:
            self._target_q = forward(self.net.tlayers, self._F, self._all_idx)
            self._masked_max()
        self._starts = self.params.loaded_learning_starts
        self._values.invalidate()

    def copy(self) -> DQN:
        new = DQN(self.n_states, self.n_actions, self.params, self.features, self.meta,
                  self._block if self._block < self.n_states else None, self._row_source)
        new.load_state_dict(self.state_dict())
        return new


# -- building from a task ------------------------------------------------------------------


def task_meta(task) -> dict[str, Any]:
    """What a checkpoint must match: the task, its spaces and names."""
    return {"task": type(task).__name__,
            "capabilities": list(task.capability_space.names),
            "actions": list(task.action_names),
            "observation_space": repr(getattr(task, "observation_space", None))}


def task_features(params: DQNParams, task) -> np.ndarray | None:
    """The task's feature table as float32, or ``None`` for a one-hot input."""
    n = getattr(task, "n_discrete_states", 0)
    if not n:
        raise ConfigError(f"dqn needs a task with a discrete state index (n_discrete_states "
                          f"> 0); {type(task).__name__} has none")
    if params.features == "one-hot":
        return None
    feats = task.state_features() if hasattr(task, "state_features") else None
    return None if feats is None else np.asarray(feats, dtype=np.float32)
