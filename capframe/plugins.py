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

import difflib
import importlib
import os
import warnings
from importlib import metadata

import pluggy

from capframe import diagnostics, hookspecs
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


def _dist_name(ep) -> str:
    """An entry point's distribution name ("?" when its metadata has none)."""
    return (getattr(ep.dist, "name", None) or "?") if ep.dist else "?"


def _entry_points():
    eps = metadata.entry_points(group=GROUP)
    seen = set()
    for ep in sorted(eps, key=lambda e: (_dist_name(e), e.name)):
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


def _quarantine(provider: str, what: str, cause: BaseException | str, strict: bool,
                own: bool, broken: list) -> None:
    """A third-party plugin failed: a warning naming it, and it is left out (fatal with
    ``CAPFRAME_STRICT_PLUGINS=1``, and always for capframe's own plugins: a bug)."""
    if isinstance(cause, BaseException):
        cause = f"{type(cause).__name__}: {cause}"
    if strict or own:
        raise PluginError(f"plugin {provider} {what}: {cause}")
    warnings.warn(f"capframe plugin {provider} {what} and is left out: {cause}",
                  PluginLoadWarning, stacklevel=3)
    broken.append((provider, cause))


PLUGIN_FAILURES = (Exception, SystemExit)
"""What a plugin may raise that is its failure, not the user's wish to stop (a plugin that
calls ``sys.exit`` at import must not end ``capframe plugins`` with exit 0 and no output)."""


def get_plugin_manager(extra_plugins=()) -> tuple[pluggy.PluginManager, dict, list]:
    """Build a plugin manager. Returns ``(pm, provider_of_plugin, broken)``: every plugin
    that failed to load or to validate is in ``broken`` and not registered."""
    pm = pluggy.PluginManager(hookspecs.PROJECT)
    pm.add_hookspecs(hookspecs)
    providers: dict[int, str] = {}
    broken: list[tuple[str, str]] = []
    strict = _flag("CAPFRAME_STRICT_PLUGINS")
    no_auto = _flag("CAPFRAME_DISABLE_PLUGIN_AUTOLOAD")
    found_own = False
    for ep in _entry_points():
        dist = _dist_name(ep)
        version = (getattr(ep.dist, "version", None) or "?") if ep.dist else "?"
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
        except PLUGIN_FAILURES as exc:  # a broken plugin must not take the host down
            shadow = diagnostics.shadowing_problem()
            if shadow:  # not the plugin's fault: a folder named capframe hides capframe
                raise PluginError(shadow) from exc
            _quarantine(provider, "failed to load", exc, strict, own, broken)
            continue
        for problem in diagnostics.unmarked_hooks(
                module, f" (entry point {ep.name} = {ep.value} of {dist} {version})"):
            warnings.warn(problem, PluginLoadWarning, stacklevel=2)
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
    _drop_unknown_hooks(pm, providers, strict, broken)
    return pm, providers, broken


def _is_own(provider: str) -> bool:
    return provider.startswith(f"{OWN_DISTRIBUTION} ")


def _drop_unknown_hooks(pm, providers, strict: bool, broken: list) -> None:
    """``pm.check_pending()``, one plugin at a time: a plugin implementing a hook that no
    spec declares (a misspelled name) is left out, named, instead of failing every command."""
    for name in list(vars(pm.hook)):
        hook = getattr(pm.hook, name)
        if name.startswith("_") or not isinstance(hook, pluggy.HookCaller) or hook.has_spec():
            continue
        for impl in hook.get_hookimpls():
            if impl.optionalhook or not pm.is_registered(impl.plugin):
                continue
            provider = providers.get(id(impl.plugin), impl.plugin_name)
            known = [n for n in vars(pm.hook) if getattr(pm.hook, n).has_spec()]
            close = difflib.get_close_matches(name, known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            _quarantine(provider, f"implements {name!r}, which is no capframe hook{hint}",
                        f"known hooks: {', '.join(sorted(known))}", strict,
                        _is_own(provider), broken)
            pm.unregister(impl.plugin)


def _guard(impl, provider: str, kind: str, hook_name: str, strict: bool, broken: list,
           failed: set) -> None:
    """Wrap one registration hookimpl so that, called through pluggy, a plugin that
    raises, returns no list, or returns something else than its kind's ``ComponentSpec``
    answers nothing and is quarantined; each spec gets its provider."""
    function = impl.function
    own = _is_own(provider)

    def guarded(*args, **kwargs):
        if id(impl.plugin) in failed:
            return None
        try:
            specs = function(*args, **kwargs)
        except PLUGIN_FAILURES as exc:
            problem = f"{hook_name}() raised {type(exc).__name__}: {exc}"
        else:
            problem = _specs_problem(specs, kind, hook_name)
        if problem:
            failed.add(id(impl.plugin))
            _quarantine(provider, "registered nothing usable", problem, strict, own, broken)
            return None
        return [_with_provider(spec, provider) for spec in specs]

    impl.function = guarded


def _specs_problem(specs, kind: str, hook_name: str) -> str | None:
    if not isinstance(specs, (list, tuple)):
        return (f"{hook_name}() must return a list of ComponentSpec, got "
                f"{type(specs).__name__}")
    for spec in specs:
        if not isinstance(spec, ComponentSpec) or spec.kind != kind:
            return f"{hook_name}() returned {spec!r}; expected ComponentSpec(kind={kind!r}, ...)"
    return None


def build_registry(extra_plugins=()) -> Registry:
    """Call every registration hook through pluggy and collect the component records by
    kind. A third-party plugin that fails is quarantined (:func:`_quarantine`): the
    components of every other plugin stay usable."""
    pm, providers, broken = get_plugin_manager(extra_plugins)
    strict = _flag("CAPFRAME_STRICT_PLUGINS")
    registry = Registry()
    registry.broken = broken
    failed: set[int] = set()
    for kind, hook_name in HOOK_FOR_KIND.items():
        caller = getattr(pm.hook, hook_name)
        for impl in caller.get_hookimpls():
            provider = providers.get(id(impl.plugin), impl.plugin_name)
            if impl.hookwrapper or getattr(impl, "wrapper", False):
                continue
            _guard(impl, provider, kind, hook_name, strict, broken, failed)
        for specs in _call(caller, pm, providers, strict, broken):
            for spec in specs:
                registry.add(spec, on_conflict="raise" if strict else "defer")
    _collect_banks(pm, providers, registry, strict, broken)
    _register_gym_ids(registry)
    for problem in diagnostics.misspelled_groups():
        warnings.warn(problem, PluginLoadWarning, stacklevel=2)
    for kind, name in registry.conflicts:
        warnings.warn(registry.conflict_message(kind, name) + "; runs that use it will fail",
                      PluginConflictWarning, stacklevel=2)
    return registry


def _collect_banks(pm, providers, registry: Registry, strict: bool, broken: list) -> None:
    """Ask the ``capframe_policy_bank`` hook, through pluggy, for each learner's bank; a
    plugin whose answer raises is quarantined, and the learner keeps the default bank."""
    caller = pm.hook.capframe_policy_bank
    for impl in caller.get_hookimpls():
        if impl.hookwrapper or getattr(impl, "wrapper", False):
            continue
        provider = providers.get(id(impl.plugin), impl.plugin_name)
        function = impl.function

        def guarded(*args, _function=function, _provider=provider, **kwargs):
            try:
                return _function(*args, **kwargs)
            except PLUGIN_FAILURES as exc:
                _quarantine(_provider, "failed in capframe_policy_bank()", exc, strict,
                            _is_own(_provider), broken)
                return None

        impl.function = guarded
    for name in registry.names("learner"):
        builder = caller(learner=name)
        if builder is None:
            continue
        if not all(callable(getattr(builder, m, None)) for m in ("pretrain", "load")):
            provider = next(s.provider for s in registry.all("learner") if s.name == name)
            _quarantine(provider,
                        "answered capframe_policy_bank() with no bank builder",
                        f"{builder!r} lacks pretrain(cfg, workers) and load(cfg, path)",
                        strict, False, broken)
            continue
        registry.banks[name] = builder


def _call(caller, pm, providers, strict: bool, broken: list) -> list:
    """``caller()`` through pluggy; a hook wrapper that fails is quarantined and the call
    made again without it."""
    while True:
        try:
            return [specs for specs in caller() if specs is not None]
        except PluginError:
            raise  # a guarded impl made its failure fatal (strict, or capframe's own)
        except PLUGIN_FAILURES as exc:
            wrappers = [i for i in caller.get_hookimpls()
                        if i.hookwrapper or getattr(i, "wrapper", False)]
            if not wrappers:
                raise
            for impl in wrappers:
                provider = providers.get(id(impl.plugin), impl.plugin_name)
                _quarantine(provider, f"wraps {caller.name}() and failed", exc, strict,
                            _is_own(provider), broken)
                pm.unregister(impl.plugin)


def _register_gym_ids(registry: Registry) -> None:
    """Register the ``gym_id`` of every task not yet known to gymnasium (a third party's),
    so that ``gymnasium.make(gym_id, capabilities=..., **params)`` builds it."""
    for spec in registry.all("task"):
        register_gym_id(spec)


def register_gym_id(spec: ComponentSpec) -> None:
    """Register a task spec's ``gym_id`` with gymnasium unless gymnasium knows it: the
    keyword parameters of ``gymnasium.make`` are validated like the task's config table.
    A task module may call this at import, so that importing it is enough for
    ``gymnasium.make``; discovery calls it for every task."""
    import functools

    import gymnasium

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
