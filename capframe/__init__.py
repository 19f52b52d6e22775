"""capframe: estimate a person's capabilities online, as a side effect of a robot's RL.

Public API; plugins use :data:`hookimpl` to implement the hooks in :mod:`capframe.hookspecs`.
"""

from __future__ import annotations

import pluggy

hookimpl = pluggy.HookimplMarker("capframe")

from capframe.capabilities import CapabilitySpace, enabled_from_marginals  # noqa: E402
from capframe.errors import (  # noqa: E402
    CapframeError,
    CheckpointError,
    ConfigError,
    EvidenceError,
    PluginError,
    UnknownComponentError,
)
from capframe.registry import ComponentSpec  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "CapabilitySpace",
    "CapframeError",
    "CheckpointError",
    "ComponentSpec",
    "ConfigError",
    "EvidenceError",
    "PluginError",
    "Session",
    "UnknownComponentError",
    "enabled_from_marginals",
    "get_registry",
    "hookimpl",
]


def __getattr__(name):  # lazy: importing capframe loads no plugin
    if name == "Session":
        from capframe.session import Session

        return Session
    if name == "get_registry":
        from capframe.plugins import get_registry

        return get_registry
    raise AttributeError(f"module 'capframe' has no attribute {name!r}")
