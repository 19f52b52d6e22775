"""Every capframe hook specification. Results of all ``capframe_register_*`` hooks are
collected (not first-result); each returns a list of :class:`~capframe.registry.ComponentSpec`.

Hooks are called once, when :func:`capframe.plugins.get_plugin_manager` builds the registry.
A plugin module registers through the ``capframe`` entry-point group of its distribution::

    [project.entry-points.capframe]
    my-tasks = "my_package.tasks"      # a module with @capframe.hookimpl functions
"""

from __future__ import annotations

import pluggy

PROJECT = "capframe"

hookspec = pluggy.HookspecMarker(PROJECT)


# --------------------------------------------------------------------------------------
# Registration: one hook per component kind
# --------------------------------------------------------------------------------------


@hookspec
def capframe_register_tasks():
    """Return a list of ``ComponentSpec(kind="task")``.

    ``factory(params, capabilities=None)`` must return a :class:`capframe.interfaces.Task`;
    ``params`` is an instance of the spec's ``params`` attrs class. ``gym_id`` (optional)
    is the gymnasium id the task is also registered under: discovery registers it with
    gymnasium (``gymnasium.make(gym_id, capabilities=..., **params)``, the keyword parameters
    validated like a config table) unless gymnasium already knows the id.
    """


@hookspec
def capframe_register_learners():
    """Return a list of ``ComponentSpec(kind="learner")``.

    ``factory(params, task)`` must return a :class:`capframe.interfaces.Learner` sized for
    ``task`` (its ``n_discrete_states`` / observation space and action space).
    """


@hookspec
def capframe_register_evidence_sources():
    """Return a list of ``ComponentSpec(kind="evidence")``.

    ``factory(params)`` must return a :class:`capframe.interfaces.EvidenceSource`; it is
    bound to an :class:`~capframe.interfaces.EvidenceContext` before its first batch.
    """


@hookspec
def capframe_register_capability_models():
    """Return a list of ``ComponentSpec(kind="capability-model")``.

    ``factory(params, space, log_prior)`` must return a
    :class:`capframe.interfaces.CapabilityModel` over ``space`` starting at ``log_prior``.
    """


# --------------------------------------------------------------------------------------
# A learner's own kind of policy bank
# --------------------------------------------------------------------------------------


@hookspec(firstresult=True)
def capframe_policy_bank(learner: str):
    """Return the :class:`~capframe.bank.BankBuilder` of the learner named ``learner`` when
    its policy bank is not the default (one learner pre-trained per combination plus the
    random-capability one), else ``None``. The first answer that is not ``None`` wins.
    """
