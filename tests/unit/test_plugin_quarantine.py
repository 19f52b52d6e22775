"""A third-party plugin that fails in any way is quarantined: named in a warning, left
out, fatal only with CAPFRAME_STRICT_PLUGINS=1, and never able to stop, fake or silence a
command that does not need it. Hooks are called through pluggy (wrappers and ordering
apply)."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import types
from pathlib import Path

import pytest

import capframe
import capframe.plugins as plugins
from capframe.errors import PluginError
from capframe.registry import ComponentSpec

REPO = Path(__file__).resolve().parents[2]


def _spec(**kw):
    kw.setdefault("name", "theirs")
    kw.setdefault("kind", "learner")
    return ComponentSpec(factory=lambda params, **_: None, **kw)


def _module(name: str, **hooks) -> types.ModuleType:
    mod = types.ModuleType(name)
    for hook, fn in hooks.items():
        setattr(mod, hook, fn)
    return mod


def _raises():
    raise RuntimeError("boom")


def _exits():
    raise SystemExit(0)


BAD_HOOKS = {
    "raises": (capframe.hookimpl(lambda: _raises()), "RuntimeError: boom"),
    "exits": (capframe.hookimpl(lambda: _exits()), "SystemExit"),
    "returns None": (capframe.hookimpl(lambda: None), "got NoneType"),
    "returns one spec": (capframe.hookimpl(lambda: _spec()), "must return a list"),
    "wrong kind": (capframe.hookimpl(lambda: [_spec(kind="task")]),
                   "expected ComponentSpec(kind='learner'"),
}


@pytest.mark.parametrize("case", sorted(BAD_HOOKS))
def test_a_failing_registration_hook_is_quarantined(case, monkeypatch):
    monkeypatch.delenv("CAPFRAME_STRICT_PLUGINS", raising=False)
    hook, cause = BAD_HOOKS[case]
    good = _module("good_plugin", capframe_register_learners=capframe.hookimpl(
        lambda: [_spec(name="good-one")]))
    bad = _module("bad_plugin", capframe_register_learners=hook)
    with pytest.warns(plugins.PluginLoadWarning, match="bad_plugin") as caught:
        reg = plugins.build_registry(extra_plugins=[good, bad])
    assert any(cause in str(w.message) for w in caught), [str(w.message) for w in caught]
    assert "tabular-q" in reg.names("learner") and "good-one" in reg.names("learner")
    assert "theirs" not in reg.names("learner")
    assert any("bad_plugin" in p for p, _ in reg.broken)
    monkeypatch.setenv("CAPFRAME_STRICT_PLUGINS", "1")
    with pytest.raises(PluginError, match="bad_plugin"):
        plugins.build_registry(extra_plugins=[good, bad])


def test_a_misspelled_hook_is_quarantined_not_fatal(monkeypatch):
    monkeypatch.delenv("CAPFRAME_STRICT_PLUGINS", raising=False)
    bad = _module("typo_plugin", capframe_register_task=capframe.hookimpl(lambda: []))
    with pytest.warns(plugins.PluginLoadWarning,
                      match="capframe_register_task.*did you mean 'capframe_register_tasks'"):
        reg = plugins.build_registry(extra_plugins=[bad])
    assert "navigation" in reg.names("task")
    monkeypatch.setenv("CAPFRAME_STRICT_PLUGINS", "1")
    with pytest.raises(PluginError, match="typo_plugin"):
        plugins.build_registry(extra_plugins=[bad])


def test_hooks_go_through_pluggy_so_a_wrapper_sees_every_result(monkeypatch):
    monkeypatch.delenv("CAPFRAME_STRICT_PLUGINS", raising=False)
    seen = []

    @capframe.hookimpl(wrapper=True)
    def capframe_register_tasks():
        result = yield
        seen.extend(s.name for specs in result if specs for s in specs)
        return result

    reg = plugins.build_registry(extra_plugins=[
        _module("watcher", capframe_register_tasks=capframe_register_tasks)])
    assert {"navigation", "manipulation", "scavenger-hunt"} <= set(seen)
    assert "navigation" in reg.names("task")


def test_a_failing_wrapper_is_quarantined(monkeypatch):
    monkeypatch.delenv("CAPFRAME_STRICT_PLUGINS", raising=False)

    @capframe.hookimpl(wrapper=True)
    def capframe_register_tasks():
        yield
        raise RuntimeError("wrapper boom")

    with pytest.warns(plugins.PluginLoadWarning, match="bad_wrapper.*wrapper boom"):
        reg = plugins.build_registry(extra_plugins=[
            _module("bad_wrapper", capframe_register_tasks=capframe_register_tasks)])
    assert "navigation" in reg.names("task")


def test_order_marks_apply(monkeypatch):
    """tryfirst/trylast reach pluggy: with two plugins claiming a name, the conflict
    names them in the order pluggy called them."""
    monkeypatch.delenv("CAPFRAME_STRICT_PLUGINS", raising=False)
    first = _module("p_first", capframe_register_learners=capframe.hookimpl(tryfirst=True)(
        lambda: [_spec(name="same")]))
    last = _module("p_last", capframe_register_learners=capframe.hookimpl(trylast=True)(
        lambda: [_spec(name="same")]))
    for order in ([first, last], [last, first]):
        with pytest.warns(plugins.PluginConflictWarning):
            reg = plugins.build_registry(extra_plugins=order)
        providers = reg.conflicts[("learner", "same")]
        assert "p_first" in providers[0] and "p_last" in providers[1]


PLUGIN_AT_IMPORT = textwrap.dedent("""
    import sys, importlib.metadata as md
    import capframe.plugins as plugins

    class Dist:
        name, version = "their-dist", "0.1"

    class EP:
        name, value, dist = "theirs", "their_mod", Dist()
        def load(self):
            raise SystemExit({code})

    real = list(plugins._entry_points())
    plugins._entry_points = lambda: iter(real + [EP()])
    from capframe.cli import main
    sys.argv = ["capframe", "plugins"]
    main()
""")


@pytest.mark.parametrize("code", [0, 3])
def test_a_plugin_that_exits_at_import_cannot_silence_the_command(code):
    result = subprocess.run([sys.executable, "-c", PLUGIN_AT_IMPORT.format(code=code)],
                            cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "navigation" in result.stdout  # the command did its work
    assert "their-dist" in result.stderr and "SystemExit" in result.stderr


@pytest.mark.parametrize("answer", ["junk", "raises"])
def test_a_failing_or_junk_bank_hook_is_quarantined(answer, monkeypatch):
    monkeypatch.delenv("CAPFRAME_STRICT_PLUGINS", raising=False)

    @capframe.hookimpl
    def capframe_policy_bank(learner):
        if answer == "raises":
            raise RuntimeError("bank boom")
        return object() if learner == "tabular-q" else None

    with pytest.warns(plugins.PluginLoadWarning, match="bank boom|no bank builder"):
        reg = plugins.build_registry(extra_plugins=[
            _module("bank_plugin", capframe_policy_bank=capframe_policy_bank)])
    assert "tabular-q" not in reg.banks  # the default bank stays
    assert "dqn-conditioned" in reg.banks  # the built-in answer still counts
