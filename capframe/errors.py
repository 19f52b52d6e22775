"""The exceptions capframe raises. Every user-facing failure is a :class:`CapframeError`."""

from __future__ import annotations

import pickle


class CapframeError(Exception):
    """Base class of every error capframe raises on purpose."""


MAX_LISTED_PROBLEMS = 50
"""An error message lists at most this many problems, then how many more there are."""


class ConfigError(CapframeError, ValueError):
    """A configuration is invalid. ``problems`` lists every problem found, not just the first
    (the message shows the first :data:`MAX_LISTED_PROBLEMS`)."""

    def __init__(self, problems: list[str] | str, source: str | None = None):
        if isinstance(problems, str):
            problems = [problems]
        self.problems = list(problems)
        self.source = source
        where = f"{source}: " if source else ""
        if len(self.problems) == 1:
            msg = f"{where}{self.problems[0]}"
        else:
            shown = self.problems[:MAX_LISTED_PROBLEMS]
            lines = "\n".join(f"  - {p}" for p in shown)
            more = len(self.problems) - len(shown)
            tail = f"\n  ... and {more} more problem(s)" if more else ""
            msg = f"{where}{len(self.problems)} problems:\n{lines}{tail}"
        super().__init__(msg)


class PluginError(CapframeError):
    """A plugin failed to load, registered something malformed, or claimed a taken name."""


class PluginDefinitionError(PluginError, ConfigError, TypeError):
    """A component declares something malformed (a task's ``action_requirements`` of the wrong
    length, a capability it uses but does not declare, a factory that cannot be pickled).
    The message names the class or component, the field and the likely fix. A
    :class:`ConfigError` (a usage error, exit status 2 from the command line) and, as the
    ``Task`` constructor always raised, a ``TypeError``."""


class PluginPicklingError(PluginDefinitionError, pickle.PicklingError):
    """A component's factory or params cannot be pickled, so worker processes cannot
    receive it (a lambda factory, a class defined inside a function)."""


class UnknownComponentError(CapframeError, LookupError):
    """A component name that no plugin registered."""


class CheckpointError(CapframeError):
    """A saved file is missing, corrupt, altered, or made for another task or shape."""


class EvidenceError(CapframeError, ValueError):
    """Evidence that cannot be used: NaN, +inf, wrong shape, or ruling out every combination."""
