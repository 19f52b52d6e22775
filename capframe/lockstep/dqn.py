"""``N`` independent DQNs as one batched network, for the lock-step engine.

:class:`StackedMLP` holds ``N`` MLPs of one shape as stacked parameters: layer ``j``'s
weights are an ``(N, in, out)`` block and its biases an ``(N, 1, out)`` block of one flat
float32 tensor, applied with ``torch.bmm`` (network ``n`` sees only its own block). Its
backward pass is the hand-written one of :mod:`capframe_plugins.learners.dqn.network`, batched;
the loss is the sum over networks of each network's mean Huber loss, so that each network's
gradient is its own. One Adam step over the flat tensor is ``N`` independent Adams (Adam is
per element); the gradient-norm clipping is per network (each network's norm, by hand), as
``clip_grad_norm_`` does for one network.

:class:`BatchedDQN` is ``N`` copies of a :class:`~capframe_plugins.learners.dqn.DQN` learner as
the loop uses them online: each with its own replay buffer (rows of preallocated arrays),
target network, step counter and minibatch stream, the same ``learning_starts`` /
``loaded_learning_starts``, ``train_freq``, ``target_update``, ``gamma``, masked bootstrap
(the next state's mask, stored per transition as a bit field) and Huber loss. Floating-point
results are those of separate networks up to rounding (batched matrix products and the
per-network norm sum in another order; tests/unit/test_lockstep_dqn.py: ~1e-6): a lock-step
DQN run is the loop's run in distribution, not bit for bit. Each network's numbers depend
only on its own data and stream, not on which or how many networks share the batch (the
products are per matrix), so results do not depend on the chunking or the workers.

The learner is read by its attributes (``net.theta``, ``net.theta_t``, ``net.sizes``,
``params``, ``steps``, ``_F``, ``_starts``): the core imports no plugin. torch is imported
when a network is built.
"""

from __future__ import annotations

import numpy as np


BETAS = (0.9, 0.999)
"""Adam's moment decays (torch's defaults, as the dqn learner's Adam)."""
ADAM_EPS = 1e-8
"""Adam's denominator term (torch's default)."""
CLIP_EPS = 1e-6
"""Added to each network's gradient norm before clipping (as ``clip_grad_norm_`` does)."""
TABLE_LIMIT = 65536
"""Tasks of at most this many states keep the target networks' values of every state (as
the dqn learner does), refreshed at each target sync."""
TINY = float(np.finfo(np.float32).tiny)
"""The smallest normal float32."""
MAX_ACTIONS = 62
"""Actions at most: each transition's next-state mask is kept as the bits of one int64."""
SAMPLE_BLOCK = 256
"""Minibatches of uniforms drawn per network at a refill of its stream."""


class StackedMLP:
    """``N`` MLPs of layer widths ``sizes`` (online and target parameters, gradient, Adam
    moments), from ``online`` and ``target``: ``(N, P)`` float32 arrays, each row one
    network's flat parameters in :class:`~capframe_plugins.learners.dqn.network.QNetwork`'s
    order (``W0`` as ``(in, out)``, ``b0``, ``W1``, ...). ``table``: the ``(n_states, d)``
    input features (a tensor), or ``None`` for one-hot inputs (the first layer a lookup)."""

    def __init__(self, sizes, online, target, table, lr: float, max_grad_norm: float):
        import torch

        self.torch = torch
        self.sizes = tuple(sizes)
        self.table, self.lr, self.max_grad_norm = table, lr, max_grad_norm
        self.shapes = []
        for i, o in zip(self.sizes[:-1], self.sizes[1:]):
            self.shapes += [(i, o), (1, o)]
        self._load(np.asarray(online, dtype=np.float32), np.asarray(target, dtype=np.float32))
        self.t = 0
        """Adam steps taken (every network steps together)."""

    def _load(self, online, target, m1=None, m2=None) -> None:
        torch = self.torch
        self.n = n = online.shape[0]
        self.theta = torch.from_numpy(self._stacked(online))
        self.theta_t = torch.from_numpy(self._stacked(target))
        self.grad = torch.zeros_like(self.theta)
        self.m1 = torch.zeros_like(self.theta) if m1 is None else m1
        self.m2 = torch.zeros_like(self.theta) if m2 is None else m2
        self.layers, self.tlayers, self.glayers = (self._views(t) for t in
                                                   (self.theta, self.theta_t, self.grad))
        self.rows = torch.arange(n)
        self._step = torch.zeros((), dtype=torch.float32)

    def _stacked(self, flat) -> np.ndarray:
        """Per-network flat rows ``(N, P)`` -> the stacked layout (each block ``(N, ...)``)."""
        blocks, at = [], 0
        for i, o in self.shapes:
            blocks.append(flat[:, at:at + i * o].reshape(-1))
            at += i * o
        return np.ascontiguousarray(np.concatenate(blocks))

    def _views(self, flat) -> list:
        out, at, n = [], 0, self.n
        for i, o in self.shapes:
            out.append(flat[at:at + n * i * o].view(n, i, o))
            at += n * i * o
        return [(out[j], out[j + 1]) for j in range(0, len(out), 2)]

    def flat(self, target: bool = False) -> np.ndarray:
        """``(N, P)``: each network's flat parameters in QNetwork's order."""
        layers = self.tlayers if target else self.layers
        return np.concatenate([t.reshape(self.n, -1).numpy() for wb in layers for t in wb],
                              axis=1)

    def select(self, keep) -> None:
        """Keep only networks ``keep`` (indices, in that order), with their Adam moments."""
        keep = np.asarray(keep, dtype=np.intp)
        on, tg = self.flat()[keep], self.flat(target=True)[keep]
        m = [self._per_net(x)[keep] for x in (self.m1, self.m2)]
        self._load(on, tg, *(self.torch.from_numpy(self._stacked(x)) for x in m))

    def _per_net(self, flat) -> np.ndarray:
        return np.concatenate([t.reshape(self.n, -1).numpy() for wb in self._views(flat)
                               for t in wb], axis=1)

    def forward(self, idx, target: bool = False, keep: bool = False):
        """``Q(s, .)`` of each network at its own states ``idx`` (a long tensor ``(N,
        B)``): ``(N, B, n_actions)``. ``keep``: also the layers' inputs (for
        :meth:`gradient`)."""
        torch = self.torch
        layers = self.tlayers if target else self.layers
        w, b = layers[0]
        if self.table is None:
            x = None
            z = w[self.rows[:, None], idx] + b
        else:
            x = self.table[idx]
            z = torch.bmm(x, w).add_(b)
        inputs = [x]
        for w, b in layers[1:]:
            h = torch.relu(z)
            inputs.append(h)
            z = torch.bmm(h, w).add_(b)
        return (z, inputs) if keep else z

    def gradient(self, idx, a, y, delta: float) -> None:
        """Into :attr:`grad`: the gradient of ``sum_n mean_b Huber(Q_n(idx[n, b], a[n, b])
        - y[n, b]; delta)``: each network's own mean-loss gradient."""
        torch = self.torch
        q, inputs = self.forward(idx, keep=True)
        a = a.unsqueeze(2)
        err = (q.gather(2, a).squeeze(2) - y).clamp_(-delta, delta).div_(idx.shape[1])
        dz = torch.zeros_like(q).scatter_(2, a, err.unsqueeze(2))
        for j in range(len(self.layers) - 1, 0, -1):
            h = inputs[j]
            gw, gb = self.glayers[j]
            torch.bmm(h.transpose(1, 2), dz, out=gw)
            torch.sum(dz, 1, keepdim=True, out=gb)
            dz = torch.ops.aten.threshold_backward(torch.bmm(dz, self.layers[j][0]
                                                             .transpose(1, 2)), h, 0)
        gw, gb = self.glayers[0]
        if self.table is None:
            n_in = gw.shape[1]
            gw.zero_()
            flat_idx = (self.rows[:, None] * n_in + idx).reshape(-1)
            gw.view(-1, gw.shape[2]).index_add_(0, flat_idx, dz.reshape(-1, dz.shape[2]))
        else:
            torch.bmm(inputs[0].transpose(1, 2), dz, out=gw)
        torch.sum(dz, 1, keepdim=True, out=gb)

    def step(self) -> None:
        """One Adam step of every network along :attr:`grad`, each network's gradient
        clipped to its own norm first."""
        torch = self.torch
        g = self.grad
        if self.max_grad_norm > 0:
            sq = sum(t.reshape(self.n, -1).square().sum(1) for wb in self.glayers for t in wb)
            scale = (self.max_grad_norm / (sq.sqrt_() + CLIP_EPS)).clamp_(max=1.0)
            for wb in self.glayers:
                for t in wb:
                    t.mul_(scale.view(-1, 1, 1))
        self.t = t = self.t + 1
        b1, b2 = BETAS
        fused = getattr(torch, "_fused_adam_", None)
        if fused is not None:  # torch.optim.Adam's arithmetic in one pass over the stack
            self._step.fill_(t)
            fused([self.theta], [g], [self.m1], [self.m2], [], [self._step], amsgrad=False,
                  lr=self.lr, beta1=b1, beta2=b2, weight_decay=0.0, eps=ADAM_EPS,
                  maximize=False)
            return
        self.m1.lerp_(g, 1.0 - b1)  # network.Adam's steps (a torch without the fused one)
        self.m2.mul_(b2).addcmul_(g, g, value=1.0 - b2)
        # sqrt of a denormal is slow on x86; below the smallest normal float it cannot move
        # ``+ ADAM_EPS`` (the same bits)
        denom = torch.clamp_min(self.m2, TINY).sqrt_().div_((1.0 - b2 ** t) ** 0.5)
        self.theta.addcdiv_(self.m1, denom.add_(ADAM_EPS), value=-self.lr / (1.0 - b1 ** t))

    def sync_target(self) -> None:
        self.theta_t.copy_(self.theta)


class SampleStreams:
    """Each network's own stream of minibatch uniforms (``seeds``: a SeedSequence each),
    read ``batch`` at a time; independent of which networks share the batch."""

    def __init__(self, seeds, batch: int, block: int = SAMPLE_BLOCK):
        self._gens = [np.random.default_rng(s) for s in seeds]
        self.batch, self.width = batch, batch * block
        self._buf = np.stack([g.random(self.width) for g in self._gens])
        self._pos = np.zeros(len(self._gens), dtype=np.intp)

    def take(self, rows) -> np.ndarray:
        """``(len(rows), batch)``: the next minibatch of uniforms of each row."""
        pos = self._pos[rows]
        out = self._buf.reshape(-1).take(rows[:, None] * self.width + pos[:, None]
                                         + np.arange(self.batch))
        pos += self.batch
        self._pos[rows] = pos
        for i in rows[pos >= self.width].tolist():  # once per ``block`` minibatches
            self._buf[i] = self._gens[i].random(self.width)
            self._pos[i] = 0
        return out

    def select(self, keep) -> None:
        self._gens = [self._gens[i] for i in keep]
        self._buf, self._pos = self._buf[keep], self._pos[keep]


class BatchedReplay:
    """One replay buffer per network, as rows of arrays (``capacity`` transitions each, the
    oldest overwritten; storage grows by doubling up to it)."""

    FIELDS = (("s", np.int32), ("a", np.int32), ("s2", np.int32), ("mask", np.int64),
              ("r", np.float32), ("disc", np.float32))

    def __init__(self, n: int, capacity: int, start: int = 4096):
        self.capacity = capacity
        width = min(capacity, start)
        self.data = {k: np.zeros((n, width), dtype=t) for k, t in self.FIELDS}
        self.pos = np.zeros(n, dtype=np.intp)
        self.size = np.zeros(n, dtype=np.intp)

    def add(self, rows, **values) -> None:
        width = self.data["s"].shape[1]
        if width < self.capacity and self.pos[rows].max(initial=0) >= width:
            grow = min(self.capacity, 2 * width) - width
            for k in self.data:
                self.data[k] = np.pad(self.data[k], ((0, 0), (0, grow)))
        pos = self.pos[rows]
        for k, v in values.items():
            self.data[k][rows, pos] = v
        pos += 1
        self.pos[rows] = np.where(pos == self.capacity, 0, pos)
        self.size[rows] = np.minimum(self.size[rows] + 1, self.capacity)

    def sample(self, rows, u) -> dict:
        """Each row's minibatch at uniforms ``u`` ``(len(rows), B)`` (uniform, with
        replacement): field -> ``(len(rows), B)`` array."""
        idx = (u * self.size[rows, None]).astype(np.intp)
        flat = rows[:, None] * self.data["s"].shape[1] + idx  # no copy of whole rows
        return {k: v.reshape(-1).take(flat) for k, v in self.data.items()}

    def select(self, keep) -> None:
        self.data = {k: v[keep] for k, v in self.data.items()}
        self.pos, self.size = self.pos[keep], self.size[keep]


class BatchedDQN:
    """``len(learners)`` DQN learners (:class:`~capframe_plugins.learners.dqn.DQN`, one
    parameter set and task) learning side by side as the loop's online copies do, one row
    each; ``seeds``: each row's minibatch stream (a SeedSequence). Rows step together:
    every row given to :meth:`update` has taken as many steps as every other live row (the
    lock-step engine's runs do); a row that is done is :meth:`retire`\\ d."""

    def __init__(self, learners, seeds):
        first = learners[0]
        p = self.params = first.params
        if first.n_actions > MAX_ACTIONS:
            raise ValueError(f"the batched DQN holds at most {MAX_ACTIONS} actions")
        self.n_states, self.n_actions = first.n_states, first.n_actions
        net = first.net
        online = np.stack([lr.net.theta.numpy() for lr in learners])
        target = np.stack([lr.net.theta_t.numpy() for lr in learners])
        self.net = StackedMLP(net.sizes, online, target, first._F, p.lr, p.max_grad_norm)
        self.n = n = len(learners)
        self.steps = np.array([lr.steps for lr in learners], dtype=np.int64)
        self.starts = first._starts
        self.buffer = BatchedReplay(n, p.buffer_size)
        self.streams = SampleStreams(seeds, p.batch_size)
        self.slot = np.arange(n)  # row -> its network's index in the stack
        self.live = np.ones(n, dtype=bool)  # per slot
        self._bits = 1 << np.arange(self.n_actions, dtype=np.int64)
        self._small = self.n_states <= TABLE_LIMIT
        self._tq = None
        self._target_table()

    @classmethod
    def tiled(cls, learner, seeds) -> "BatchedDQN":
        """``len(seeds)`` copies of ``learner`` (its weights, target, step count)."""
        return cls([learner] * len(seeds), seeds)

    def _target_table(self) -> None:
        """Small tasks: the target networks' values of every state ``(N, S, A)``."""
        if self._small:
            torch = self.net.torch
            idx = torch.arange(self.n_states).expand(self.net.n, -1)
            self._tq = self.net.forward(idx, target=True)

    def values(self, rows, s) -> np.ndarray:
        """``Q(s, .)`` of each row's online network at its state: ``(len(rows), A)``."""
        torch = self.net.torch
        slots = self.slot[rows]
        idx = np.zeros((self.net.n, 1), dtype=np.int64)
        idx[slots, 0] = s
        q = self.net.forward(torch.from_numpy(idx))
        return q[torch.from_numpy(slots), 0].numpy().astype(np.float64)

    def update(self, rows, s, a, r, s2, terminated, next_enabled) -> None:
        """One transition of each row (``next_enabled``: the ``(len, A)`` mask the next
        state bootstraps over), then each row's gradient step and target sync where due."""
        p = self.params
        slots = self.slot[rows]
        self.buffer.add(slots, s=s, a=a, s2=s2, mask=next_enabled.astype(np.int64) @ self._bits,
                        r=r, disc=np.where(terminated, 0.0, p.gamma))
        self.steps[rows] += 1
        n = self.steps[rows]
        train = (n % p.train_freq == 0) & (self.buffer.size[slots] >= self.starts)
        if train.any():
            self._all_live(slots[train], "gradient step")
            self._train()
        sync = n % p.target_update == 0
        if sync.any():
            self._all_live(slots[sync], "target sync")
            self.net.sync_target()
            self._target_table()

    def _all_live(self, slots, what: str) -> None:
        if len(slots) != self.live.sum() or not self.live[slots].all():
            raise RuntimeError(f"BatchedDQN: a {what} for some live rows but not all (rows "
                               "must step together)")

    def _train(self) -> None:
        """One gradient step of every network (retired ones too: they are never read)."""
        torch = self.net.torch
        every = np.arange(self.net.n)
        b = self.buffer.sample(every, self.streams.take(every))
        s, a, s2 = (torch.from_numpy(b[k]).long() for k in ("s", "a", "s2"))
        mask = ((torch.from_numpy(b["mask"]).unsqueeze(2) >> torch.from_numpy(
            np.arange(self.n_actions))) & 1).bool()
        q2 = self._tq[self.net.rows[:, None], s2] if self._small else \
            self.net.forward(s2, target=True)
        best = q2.masked_fill(~mask, float("-inf")).amax(2)
        y = torch.addcmul(torch.from_numpy(b["r"]), torch.from_numpy(b["disc"]), best)
        self.net.gradient(s, a, y, self.params.huber_delta)
        self.net.step()

    def retire(self, rows) -> None:
        """``rows`` are done; once a quarter of the stack is, it is compacted."""
        self.live[self.slot[rows]] = False
        n = self.net.n
        if self.live.sum() > 0.75 * n or n < 8 or not self.live.any():
            return
        keep = np.flatnonzero(self.live)
        new = np.full(n, -1, dtype=np.intp)
        new[keep] = np.arange(len(keep))
        self.slot = new[self.slot]
        self.net.select(keep)
        self.buffer.select(keep)
        self.streams.select(keep)
        self.live = np.ones(len(keep), dtype=bool)
        if self._tq is not None:
            self._tq = self._tq[self.net.torch.from_numpy(keep)]
