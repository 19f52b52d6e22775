"""Discovery: hook specs -> the ``capframe`` entry-point group -> a :class:`Registry`.

Environment switches:

* ``CAPFRAME_STRICT_PLUGINS=1``: any plugin that fails to load is fatal at discovery.
* ``CAPFRAME_DISABLE_PLUGIN_AUTOLOAD=1``: load no entry points except this distribution's own
  (the built-in plugins), like pytest's ``PYTEST_DISABLE_PLUGIN_AUTOLOAD``.

Otherwise a broken third-party plugin gives a warning and is reported, with its distribution
and entry point, when a run asks for a name it might have provided; a name claimed by two
plugins gives a warning, and an error naming both (distribution and entry point) when a run
asks for it.
"""

from __future__ import annotations

import importlib
import os
import warnings
from importlib import metadata

import pluggy

from capframe import hookspecs
from capframe.errors import PluginError
from capframe.registry import HOOK_FOR_KIND, ComponentSpec, Registry

GROUP = "capframe"
OWN_DISTRIBUTION = "capframe"


class PluginLoadWarning(UserWarning):
    """A plugin failed to load and was skipped."""


class PluginConflictWarning(PluginLoadWarning):
    """Two plugins claim one name; the name is unusable until one goes."""


def _flag(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes", "on")


def _entry_points():
    eps = metadata.entry_points(group=GROUP)
    seen = set()
    for ep in sorted(eps, key=lambda e: (e.dist.name if e.dist else "", e.name)):
        key = (ep.name, ep.value)
        if key in seen:  # the same distribution found twice on sys.path
            continue
        seen.add(key)
        yield ep


def _source_tree_plugins() -> list[str]:
    """The built-in plugin modules, read from the source tree's ``pyproject.toml`` (the one
    list of them) when capframe runs from a checkout that was never installed."""
    import tomllib
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "pyproject.toml"
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError):
        return []
    return list(data.get("project", {}).get("entry-points", {}).get(GROUP, {}).values())


def get_plugin_manager(extra_plugins=()) -> tuple[pluggy.PluginManager, dict, list]:
    """Build a plugin manager. Returns ``(pm, provider_of_plugin, broken)``."""
    pm = pluggy.PluginManager(hookspecs.PROJECT)
    pm.add_hookspecs(hookspecs)
    providers: dict[int, str] = {}
    broken: list[tuple[str, str]] = []
    strict = _flag("CAPFRAME_STRICT_PLUGINS")
    no_auto = _flag("CAPFRAME_DISABLE_PLUGIN_AUTOLOAD")
    found_own = False
    for ep in _entry_points():
        dist = ep.dist.name if ep.dist else "?"
        version = ep.dist.version if ep.dist else "?"
        own = dist.lower() == OWN_DISTRIBUTION
        found_own |= own
        if no_auto and not own:
            continue
        provider = f"{dist} {version} (entry point {ep.name} = {ep.value})"
        try:
            module = ep.load()
            if pm.is_registered(module):
                continue
            pm.register(module, name=f"{dist}:{ep.name}")
        except Exception as exc:  # a broken plugin must not take the host down silently
            cause = f"{type(exc).__name__}: {exc}"
            if strict or own:
                raise PluginError(f"plugin {provider} failed to load: {cause}") from exc
            warnings.warn(f"capframe plugin {provider} failed to load and is skipped: {cause}",
                          PluginLoadWarning, stacklevel=2)
            broken.append((provider, cause))
            continue
        providers[id(module)] = provider
    if not found_own:  # running from a source tree that was not installed
        for mod in _source_tree_plugins():
            module = importlib.import_module(mod)
            if not pm.is_registered(module):
                pm.register(module, name=mod)
                providers[id(module)] = f"capframe (source tree, module {mod})"
    for plugin in extra_plugins:
        pm.register(plugin)
        providers[id(plugin)] = f"in-process plugin {getattr(plugin, '__name__', plugin)!r}"
    pm.check_pending()
    return pm, providers, broken


def build_registry(extra_plugins=()) -> Registry:
    """Call every registration hook and collect the component records by kind."""
    pm, providers, broken = get_plugin_manager(extra_plugins)
    strict = _flag("CAPFRAME_STRICT_PLUGINS")
    registry = Registry()
    registry.broken = broken
    for kind, hook_name in HOOK_FOR_KIND.items():
        caller = getattr(pm.hook, hook_name)
        for impl in caller.get_hookimpls():
            provider = providers.get(id(impl.plugin), impl.plugin_name)
            try:
                specs = impl.function()
            except Exception as exc:
                raise PluginError(f"{provider}: {hook_name}() raised {type(exc).__name__}: {exc}") from exc
            if not isinstance(specs, (list, tuple)):
                raise PluginError(f"{provider}: {hook_name}() must return a list of ComponentSpec, "
                                  f"got {type(specs).__name__}")
            for spec in specs:
                if not isinstance(spec, ComponentSpec) or spec.kind != kind:
                    raise PluginError(
                        f"{provider}: {hook_name}() returned {spec!r}; expected "
                        f"ComponentSpec(kind={kind!r}, ...)")
                registry.add(_with_provider(spec, provider),
                             on_conflict="raise" if strict else "defer")
    _register_gym_ids(registry)
    for kind, name in registry.conflicts:
        warnings.warn(registry.conflict_message(kind, name) + "; runs that use it will fail",
                      PluginConflictWarning, stacklevel=2)
    return registry


def _register_gym_ids(registry: Registry) -> None:
    """Register the ``gym_id`` of every task not yet known to gymnasium (a third party's),
    so that ``gymnasium.make(gym_id, capabilities=..., **params)`` builds it."""
    import functools

    import gymnasium

    for spec in registry.all("task"):
        if spec.gym_id and spec.gym_id not in gymnasium.registry:
            gymnasium.register(id=spec.gym_id, entry_point=functools.partial(_make_task, spec),
                               max_episode_steps=None)


def _make_task(spec: ComponentSpec, capabilities=None, **params):
    """``gymnasium.make`` entry point of a registered task: keyword parameters are validated
    like the task's config table."""
    return spec.factory(spec.parse_params(params, spec.gym_id or spec.name),
                        capabilities=capabilities)


def _with_provider(spec: ComponentSpec, provider: str) -> ComponentSpec:
    import attrs

    return attrs.evolve(spec, provider=provider)


_cached: Registry | None = None


def get_registry(refresh: bool = False) -> Registry:
    """The process-wide registry, built on first use (never at import time)."""
    global _cached
    if _cached is None or refresh:
        _cached = build_registry()
    return _cached
