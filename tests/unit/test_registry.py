"""Registry and plugin discovery."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import types

import attrs
import pytest

import capframe
from capframe.errors import ConfigError, PluginError, UnknownComponentError
from capframe.plugins import build_registry
from capframe.registry import ComponentSpec, Registry


def _spec(name="thing", kind="task", provider="?", **kw) -> ComponentSpec:
    return ComponentSpec(name=name, kind=kind, factory=lambda params, **k: (params, k),
                         provider=provider, **kw)


def _plugin_module(name: str, **hooks) -> types.ModuleType:
    """An in-process plugin module whose hooks return the given lists."""
    mod = types.ModuleType(name)
    for hook, result in hooks.items():
        def impl(_result=result):
            return _result
        impl.__name__ = hook
        setattr(mod, hook, capframe.hookimpl(impl))
    return mod


def test_duplicate_name_names_both_providers():
    reg = Registry()
    reg.add(_spec(provider="dist-a 1.0 (entry point x = a.mod)"))
    with pytest.raises(PluginError) as exc:
        reg.add(_spec(provider="dist-b 2.3 (entry point y = b.mod)"))
    msg = str(exc.value)
    assert "'thing'" in msg
    assert "dist-a 1.0 (entry point x = a.mod)" in msg
    assert "dist-b 2.3 (entry point y = b.mod)" in msg


def test_same_name_in_different_kinds_is_fine():
    reg = Registry()
    reg.add(_spec(kind="task"))
    reg.add(_spec(kind="learner"))
    assert reg.names("task") == ["thing"] and reg.names("learner") == ["thing"]


def test_a_taken_name_warns_and_fails_only_the_runs_that_need_it(monkeypatch):
    from capframe.plugins import PluginConflictWarning

    monkeypatch.delenv("CAPFRAME_STRICT_PLUGINS", raising=False)
    dup = _plugin_module("dup_plugin", capframe_register_tasks=[_spec(name="navigation")])
    with pytest.warns(PluginConflictWarning, match="'navigation' is claimed twice"):
        reg = build_registry(extra_plugins=[dup])
    assert reg.get("learner", "tabular-q").name == "tabular-q"  # other runs unaffected
    with pytest.raises(PluginError) as exc:
        reg.get("task", "navigation")
    msg = str(exc.value)
    assert "'navigation'" in msg
    assert "capframe_plugins.tasks.navigation" in msg  # the built-in provider
    assert "in-process plugin 'dup_plugin'" in msg
    with pytest.raises(ConfigError, match="claimed twice"):  # a config that needs it
        from capframe.config import config_from_mapping

        config_from_mapping({"task": {"name": "navigation"}}, registry=reg)


def test_strict_switch_makes_a_taken_name_fatal_at_discovery(monkeypatch):
    monkeypatch.setenv("CAPFRAME_STRICT_PLUGINS", "1")
    dup = _plugin_module("dup_plugin", capframe_register_tasks=[_spec(name="navigation")])
    with pytest.raises(PluginError, match="claimed twice.*in-process plugin 'dup_plugin'"):
        build_registry(extra_plugins=[dup])


def test_unknown_name_suggests_the_closest():
    reg = build_registry()
    with pytest.raises(UnknownComponentError) as exc:
        reg.get("task", "navigaton")
    msg = str(exc.value)
    assert "did you mean 'navigation'?" in msg
    listed = msg.split("registered task names: ")[1].split(" (")[0].split(", ")
    assert "navigation" in listed and listed == reg.names("task")  # every task, sorted
    with pytest.raises(UnknownComponentError, match="did you mean 'tabular-q'"):
        reg.get("learner", "tabular_q")
    with pytest.raises(UnknownComponentError) as exc:
        reg.get("task", "zzzzzz")
    assert "did you mean" not in str(exc.value)
    with pytest.raises(UnknownComponentError, match="unknown component kind 'tsk'"):
        reg.get("tsk", "navigation")


def test_builtin_components_are_discovered_with_their_provider():
    reg = build_registry()
    assert "navigation" in reg.names("task")
    assert "tabular-q" in reg.names("learner")
    assert "policy" in reg.names("evidence")
    assert "joint" in reg.names("capability-model")
    spec = reg.get("evidence", "policy")
    assert "capframe" in spec.provider and "capframe_plugins.evidence.policy" in spec.provider


@attrs.frozen
class _EchoParams:
    gain: float = 1.0


class _EchoTask:
    def __init__(self, params, capabilities=None):
        self.params, self.capabilities = params, capabilities


def test_extra_in_process_plugin_registers_new_task_and_evidence():
    extra = _plugin_module(
        "my_extra_plugin",
        capframe_register_tasks=[ComponentSpec(name="echo", kind="task", factory=_EchoTask,
                                               params=_EchoParams, description="test task")],
        capframe_register_evidence_sources=[_spec(name="echo-evidence", kind="evidence")],
    )
    reg = build_registry(extra_plugins=[extra])
    assert "echo" in reg.names("task") and "navigation" in reg.names("task")
    assert "echo-evidence" in reg.names("evidence") and "policy" in reg.names("evidence")
    spec = reg.get("task", "echo")
    assert spec.provider == "in-process plugin 'my_extra_plugin'"
    task = spec.build({"gain": 2.5}, capabilities="fast")
    assert task.params == _EchoParams(gain=2.5) and task.capabilities == "fast"
    assert spec.build().params == _EchoParams()
    with pytest.raises(ConfigError, match="echo.gian: unknown key.*did you mean 'gain'"):
        spec.build({"gian": 2.0})
    with pytest.raises(ConfigError, match="echo.gain: expected float, got str"):
        spec.build({"gain": "high"})
    # the process-wide registry does not see it
    assert "echo" not in build_registry().names("task")


@pytest.mark.parametrize("kw", [{"name": "Bad Name"}, {"name": ""}, {"kind": "sensor"}])
def test_component_spec_validation(kw):
    with pytest.raises(ValueError):
        _spec(**kw)


DISCOVERY = textwrap.dedent("""
    import sys

    attempted = []

    class Watch:
        def find_spec(self, name, path=None, target=None):
            if name.split('.')[0] in ('torch', 'matplotlib'):
                attempted.append(name)
            return None

    sys.meta_path.insert(0, Watch())
    import capframe.plugins
    reg = capframe.plugins.get_registry()
    assert reg.names('task'), 'no task discovered'
    assert 'torch' not in sys.modules, 'torch imported'
    assert not attempted, f'discovery tried to import {attempted}'
    print('ok', len(reg.all()))
""")


def test_discovery_does_not_import_torch():
    out = subprocess.run([sys.executable, "-c", DISCOVERY], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("ok ")
    assert int(out.stdout.split()[1]) >= 4


def test_a_deferred_conflict_stays_recorded_when_the_name_is_claimed_again():
    reg = Registry()
    reg.add(_spec(provider="dist-a"))
    reg.add(_spec(provider="dist-b"), on_conflict="defer")
    with pytest.raises(PluginError, match="dist-a and by dist-b and by dist-c"):
        reg.add(_spec(provider="dist-c"))
    with pytest.raises(PluginError, match="by dist-a and by dist-b;"):  # still unusable
        reg.get("task", "thing")
    with pytest.raises(ValueError, match="on_conflict must be 'raise' or 'defer'"):
        reg.add(_spec(name="other", provider="x"), on_conflict="Defer")


def test_every_builtin_gym_id_makes_its_task():
    import gymnasium as gym

    reg = build_registry()
    builtin = {s.gym_id: s for s in reg.all("task") if s.provider.startswith("capframe ")}
    assert set(builtin) == {"capframe/Navigation-v0", "capframe/Manipulation-v0",
                            "capframe/ScavengerHunt-v0", "capframe/Errands-v0"}
    for gym_id, spec in builtin.items():
        env = gym.make(gym_id)
        assert type(env.unwrapped) is type(spec.factory(spec.params()))


CORE_ALONE = """
import sys, pkgutil, importlib
import capframe
for m in pkgutil.walk_packages(capframe.__path__, "capframe."):
    importlib.import_module(m.name)
import gymnasium
leaked = sorted(n for n in sys.modules if n.startswith("capframe_plugins"))
assert not leaked, leaked
assert not any(i.startswith("capframe/") for i in gymnasium.registry), "ids at import"
print("ok")
"""


def test_the_core_imports_no_plugin_and_registers_nothing_at_import():
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-c", CORE_ALONE], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr


def test_a_third_party_task_gets_its_gym_id_registered():
    import gymnasium as gym

    from capframe.testing import ChainTask

    @attrs.frozen
    class ChainParams:
        n: int = 6

    def factory(params, capabilities=None):
        return ChainTask(capabilities=capabilities, n=params.n)

    plugin = _plugin_module("chain_plugin", capframe_register_tasks=[ComponentSpec(
        name="their-chain", kind="task", factory=factory, params=ChainParams,
        gym_id="theirs/Chain-v0")])
    build_registry(extra_plugins=[plugin])
    env = gym.make("theirs/Chain-v0", capabilities="help", n=4)
    assert env.unwrapped.n == 4 and env.unwrapped.person_has("help")
    with pytest.raises(ConfigError, match="theirs/Chain-v0.m: unknown key; valid keys: n"):
        gym.make("theirs/Chain-v0", m=4)


def test_a_renamed_key_is_still_accepted_under_its_old_name():
    """The policy source's ``epsilon`` (the likelihood mixture, not the agent's exploration)
    is now ``mixture``; configs and code written with the old name keep working."""
    from capframe.registry import attrs_problems, parse_attrs
    from capframe_plugins.evidence.policy import PolicyEvidenceParams

    assert parse_attrs(PolicyEvidenceParams, {"epsilon": 0.2}, "evidence.0").mixture == 0.2
    assert PolicyEvidenceParams(epsilon=0.1) == PolicyEvidenceParams(mixture=0.1)
    assert PolicyEvidenceParams(mixture=0.3).epsilon == 0.3
    assert attrs_problems(PolicyEvidenceParams, {"epsilon": 0.2, "mixture": 0.2},
                          "evidence.0") == [
        "evidence.0.epsilon: the old name of evidence.0.mixture; give only 'mixture'"]
    assert attrs_problems(PolicyEvidenceParams, {"epsilon": 2.0}, "evidence.0") == [
        "evidence.0.mixture: mixture must lie strictly between 0 and 1, got 2.0"]


def test_union_types_are_checked_by_their_members():
    import attrs

    from capframe.registry import attrs_problems

    @attrs.frozen
    class P:
        x: int | None = None
        y: float | str = 0.0

    assert attrs_problems(P, {"x": None, "y": "a"}, "p") == []
    assert attrs_problems(P, {"x": 1.5, "y": [1]}, "p") == [
        "p.x: expected int | None, got float 1.5", "p.y: expected float | str, got list [1]"]


def test_a_component_that_cannot_be_pickled_says_which_and_why():
    import pickle

    from capframe.errors import ConfigError

    spec = ComponentSpec(name="bell", kind="task", factory=lambda params, **k: None)
    with pytest.raises(ConfigError, match=r"task 'bell': ComponentSpec.factory .*<lambda> "
                                          r"cannot be pickled.*module level"):
        pickle.dumps(spec)
    with pytest.raises(pickle.PicklingError):
        pickle.dumps(spec)
    assert pickle.loads(pickle.dumps(ComponentSpec(name="ok", kind="task", factory=len))
                        ).factory is len
