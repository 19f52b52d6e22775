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

from capframe.checkpoint import ArraySpec, check_arrays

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


def state_schema(net: QNetwork, n_states: int) -> dict[str, ArraySpec]:
    """What a checkpoint's arrays must be: float, finite weights of the network's shapes
    (online and target), a non-empty non-negative integer step count, and non-negative
    integer visit counts, one per state."""
    schema = {}
    for name, shape in zip(net.names, net.shapes):
        spec = ArraySpec(kind="f", shape=tuple(shape), finite=True)
        schema[name] = schema[TARGET + name] = spec
    schema["steps"] = ArraySpec(kind="iu", ndim=1, min_length=1, minimum=0, required=False)
    schema["visits"] = ArraySpec(kind="iu", shape=(n_states,), minimum=0, required=False)
    return schema


def read_network_state(state: dict[str, np.ndarray], net: QNetwork, n_states: int):
    """``(online, target, steps, visits)`` from checkpoint arrays fit for ``net`` over
    ``n_states`` states: the two flat float32 parameter vectors, the step count and the
    visit counts (a list of ints; zeros if the checkpoint has none)."""
    check_arrays(state, state_schema(net, n_states),
                 where=f"dqn state (network {[int(n) for n in net.sizes]})")
    online, target = (np.concatenate([np.asarray(state[prefix + n], dtype=np.float32).ravel()
                                      for n in net.names]) for prefix in ("", TARGET))
    steps = int(np.asarray(state["steps"])[0]) if "steps" in state else 0
    visits = state.get("visits")
    return online, target, steps, [0] * n_states if visits is None else [int(v) for v in visits]
