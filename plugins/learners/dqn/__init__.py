"""A torch DQN on a task's discrete state index, and a capability-conditioned variant.

Two learners, swappable with ``tabular-q`` by the config's ``[learner] name`` alone:

* ``dqn``: one network per policy (:mod:`.learner`); the bank holds one per combination plus
  the random-capability one, exactly as with tabular Q-learning. With ``ensemble = M`` each
  policy is ``M`` networks acting on their mean (:mod:`.ensemble`).
* ``dqn-conditioned``: one network ``Q(s, c)`` whose input is the state's features and the
  capability vector; it *is* the whole policy bank (:mod:`.bank`).

The modules: :mod:`.params` (the parameters), :mod:`.network` (the MLP, its hand-written
backward pass and Adam), :mod:`.values` (cached acting values), :mod:`.replay` (the replay
buffer), :mod:`.learner` (the learner), :mod:`.checkpoint` (its arrays), :mod:`.ensemble` and
:mod:`.bank` with :mod:`.slots` (the conditioned network beyond k = 6). torch is imported
only when a learner is built (``pip install 'capframe[dqn]'``).
"""

from __future__ import annotations

import capframe
from capframe.registry import ComponentSpec

from .bank import (
    ConditionedBank,
    ConditionedBankBuilder,
    ConditionedView,
    condition_codes,
    conditioned_features,
    conditioned_learner,
    conditioned_master,
    slot_master,
)
from .ensemble import DQNEnsemble, member_seeds
from .learner import DQN, task_features, task_meta
from .params import DQNParams, resolve_device
from .slots import SlotRows, combination_code

__all__ = ["DQN", "ConditionedBank", "ConditionedBankBuilder", "ConditionedView",
           "DQNEnsemble", "DQNParams", "SlotRows", "combination_code", "condition_codes",
           "conditioned_features", "conditioned_master", "member_seeds", "resolve_device",
           "slot_master", "task_features", "task_meta"]


def dqn_learner(params: DQNParams, task) -> DQN | DQNEnsemble:
    """A ``dqn`` learner for ``task``: one network, or an ensemble for ``ensemble > 1``."""
    feats = task_features(params, task)
    if params.ensemble > 1:
        return DQNEnsemble(task.n_discrete_states, task.action_space.n, params, feats,
                           task_meta(task))
    return DQN(task.n_discrete_states, task.action_space.n, params, feats, task_meta(task))


@capframe.hookimpl
def capframe_register_learners():
    return [
        ComponentSpec(name="dqn", kind="learner", factory=dqn_learner, params=DQNParams,
                      description="torch DQN on the task's state features (one network per "
                                  "policy)"),
        ComponentSpec(name="dqn-conditioned", kind="learner", factory=conditioned_learner,
                      params=DQNParams,
                      description="torch DQN Q(s, c): one capability-conditioned network as "
                                  "the whole policy bank"),
    ]


@capframe.hookimpl
def capframe_policy_bank(learner: str):
    """``dqn-conditioned`` is its own bank: one network for every combination."""
    return ConditionedBankBuilder if learner == "dqn-conditioned" else None
