"""Broken and switched-off third-party plugins (capframe.plugins)."""

from __future__ import annotations

import types

import pytest

import capframe.plugins as plugins
from capframe.errors import PluginError, UnknownComponentError


class _Dist:
    def __init__(self, name, version="1.2.3"):
        self.name, self.version = name, version


class _EP:
    def __init__(self, name, value, dist, target=None, error=None):
        self.name, self.value, self.dist = name, value, _Dist(dist)
        self._target, self._error = target, error

    def load(self):
        if self._error:
            raise self._error
        return self._target


@pytest.fixture
def fake_entry_points(monkeypatch):
    real = list(plugins._entry_points())
    extra: list = []
    monkeypatch.setattr(plugins, "_entry_points", lambda: iter(real + extra))
    return extra


def test_a_broken_plugin_warns_and_is_named_when_a_lookup_fails(fake_entry_points, monkeypatch):
    monkeypatch.delenv("CAPFRAME_STRICT_PLUGINS", raising=False)
    fake_entry_points.append(_EP("grid", "their_pkg.grid", "their-dist",
                                 error=ImportError("No module named 'their_pkg'")))
    with pytest.warns(plugins.PluginLoadWarning, match="their-dist 1.2.3"):
        reg = plugins.build_registry()
    # the rest still works: the built-in tasks load, the broken one is absent
    assert "navigation" in reg.names("task") and "grid" not in reg.names("task")
    (provider, cause), = reg.broken
    assert "entry point grid = their_pkg.grid" in provider
    assert "No module named 'their_pkg'" in cause
    with pytest.raises(UnknownComponentError) as exc:
        reg.get("task", "grid")
    assert "failed to load" in str(exc.value) and "their-dist" in str(exc.value)


def test_strict_switch_makes_a_broken_plugin_fatal(fake_entry_points, monkeypatch):
    monkeypatch.setenv("CAPFRAME_STRICT_PLUGINS", "1")
    fake_entry_points.append(_EP("grid", "their_pkg.grid", "their-dist",
                                 error=RuntimeError("boom")))
    with pytest.raises(PluginError, match=r"their-dist 1\.2\.3 \(entry point grid = "
                                          r"their_pkg\.grid\) failed to load: RuntimeError: boom"):
        plugins.build_registry()


def test_autoload_switch_loads_only_capframes_own_plugins(fake_entry_points, monkeypatch):
    module = types.ModuleType("their_tasks")
    called = []

    def capframe_register_tasks():
        called.append(True)
        return []

    import capframe

    module.capframe_register_tasks = capframe.hookimpl(capframe_register_tasks)
    fake_entry_points.append(_EP("their", "their_tasks", "their-dist", target=module))
    monkeypatch.setenv("CAPFRAME_DISABLE_PLUGIN_AUTOLOAD", "1")
    reg = plugins.build_registry()
    assert called == [] and reg.broken == []
    assert "navigation" in reg.names("task")
    monkeypatch.delenv("CAPFRAME_DISABLE_PLUGIN_AUTOLOAD")
    plugins.build_registry()
    assert called == [True]  # loaded once the switch is off


def test_a_source_tree_that_was_never_installed_finds_the_builtins(fake_entry_points,
                                                                   monkeypatch):
    # no entry point of capframe's own distribution: the built-ins come from pyproject.toml
    monkeypatch.setattr(plugins, "_entry_points", lambda: iter([]))
    reg = plugins.build_registry()
    assert {"navigation", "manipulation", "scavenger-hunt"} <= set(reg.names("task"))
    assert "tabular-q" in reg.names("learner") and "policy" in reg.names("evidence")
    assert all("source tree" in s.provider for s in reg.all())
