"""The arrays of a DQN learner's checkpoint, and their checks on loading.

A checkpoint holds the online and target weights (float32, ``layer{j}.weight`` /
``layer{j}.bias`` and ``target.layer{j}...``), the env steps taken (``steps``) and the
updates per state (``visits``, as ``tabular-q``, for the policy evidence's
``min_state_visits``). The Adam moments and the replay buffer are not saved: a checkpoint is
a policy, and loading one starts a fresh optimiser and an empty buffer; the loaded network
takes its first gradient step once the buffer holds ``loaded_learning_starts`` transitions.
:meth:`DQN.save <capframe_plugins.learners.dqn.learner.RowLearner.save>` writes
``.safetensors`` or ``.npz`` by suffix, beside a JSON manifest with the task, spaces,
capability and action names, parameters, a checksum of the feature table and the SHA-256 of
the file; loading into another task or shapes fails with saved against expected.
"""

from __future__ import annotations

import numpy as np

from capframe.errors import CheckpointError

from .network import QNetwork

TARGET = "target."
"""Prefix of the target network's arrays."""


def network_state(net: QNetwork, steps: int, visits) -> dict[str, np.ndarray]:
    """The arrays of a checkpoint (copies)."""
    out = {}
    out.update(zip(net.names, net.arrays()))
    out.update(zip([TARGET + n for n in net.names], net.arrays(target=True)))
    out["steps"] = np.array([steps], dtype=np.int64)  # 1-d (older checkpoints store it so)
    out["visits"] = np.array(visits, dtype=np.int64)
    return out


def _checked(state: dict[str, np.ndarray], net: QNetwork) -> dict[str, np.ndarray]:
    """The weight arrays of ``state`` as float32, after checking names, shapes and values."""
    names = net.names
    want = names + [TARGET + n for n in names]
    missing = [k for k in want if k not in state]
    if missing:
        raise CheckpointError(f"dqn state lacks arrays {missing}; saved {sorted(state)}")
    arrays = {}
    for k in want:
        v = np.asarray(state[k])
        shape = tuple(net.shapes[names.index(k.removeprefix(TARGET))])
        if v.shape != shape:
            raise CheckpointError(f"dqn array {k!r}: saved shape {v.shape}, expected "
                                  f"{shape} (network {list(net.sizes)})")
        if not np.all(np.isfinite(v)):
            raise CheckpointError(f"dqn array {k!r} contains non-finite values")
        arrays[k] = v.astype(np.float32)
    return arrays


def read_network_state(state: dict[str, np.ndarray], net: QNetwork, n_states: int):
    """``(online, target, steps, visits)`` from checkpoint arrays fit for ``net`` over
    ``n_states`` states: the two flat float32 parameter vectors, the step count and the
    visit counts (a list of ints; zeros if the checkpoint has none)."""
    arrays = _checked(state, net)
    visits = state.get("visits")
    if visits is not None and np.shape(visits) != (n_states,):
        raise CheckpointError(f"dqn visit counts: saved shape {np.shape(visits)}, "
                              f"expected ({n_states},)")
    online, target = (np.concatenate([arrays[prefix + n].ravel() for n in net.names])
                      for prefix in ("", TARGET))
    steps = int(np.asarray(state.get("steps", 0)).ravel()[0])
    return online, target, steps, [0] * n_states if visits is None else [int(v) for v in visits]
