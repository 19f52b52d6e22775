"""The mistakes a new plugin author makes (issue 12), each met with a message that names the
plugin, the field and the likely fix: exit 2 and no traceback from the CLI, and caught by
the conformance kits where a kit could miss it."""

from __future__ import annotations

import random
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import attrs
import gymnasium as gym
import numpy as np
import pytest
from click.testing import CliRunner

import capframe
import capframe.plugins as plugins
from capframe.cli import main
from capframe.errors import CapframeError
from capframe.interfaces import EvidenceSource, Task
from capframe.registry import ComponentSpec
from capframe.testing import ConformanceError, check_evidence_source, check_task

ROOT = Path(__file__).resolve().parents[2]


@attrs.frozen
class BellParams:
    max_steps: int = 20


class Bell(Task):
    """The guide's Doorbell, as an author would write it."""

    capability_names = ("hear",)
    action_names = ("ring", "wave")
    action_requirements = (("hear",), ())
    n_discrete_states = 2

    def __init__(self, capabilities=None, params=None):
        self.params = params or BellParams()
        super().__init__(capabilities)
        self.observation_space = gym.spaces.Box(0, 1, shape=(1,), dtype=np.float32)

    def reset_index(self, *, seed=None):
        self._begin_episode(seed)
        self.t, self.came = 0, False
        return 0

    def step_index(self, action):
        p_come = (0.9 if self.person_has("hear") else 0.0) if action == 0 else 0.6
        self.t += 1
        self.came = self._rng.random() < p_come
        return int(self.came), (10.0 if self.came else -1.0), self.came, \
            self.t >= self.params.max_steps

    def observation(self):
        return np.array([float(self.came)], dtype=np.float32)

    def discretize(self, observation):
        return int(observation[0] > 0.5)


class WrongLength(Bell):
    action_requirements = (("hear",), (), ())


class NoComma(Bell):
    capability_names = ("hear", "reach_high")
    action_names = ("ring", "wave", "reach")
    action_requirements = (("hear",), (), ("reach_high"))


class Undeclared(Bell):
    def step_index(self, action):
        self.person_has("see")
        return super().step_index(action)


class OffByOne(Bell):
    n_discrete_states = 1  # forgets the terminal state 1


def make_bell(params, capabilities=None):  # module level, like every factory: picklable
    return Bell(capabilities, params)


def make_wrong_length(params, capabilities=None):
    return WrongLength(capabilities, params)


def make_no_comma(params, capabilities=None):
    return NoComma(capabilities, params)


def make_undeclared(params, capabilities=None):
    return Undeclared(capabilities, params)


def make_off_by_one(params, capabilities=None):
    return OffByOne(capabilities, params)


def task_spec(factory, name="bell"):
    return ComponentSpec(name=name, kind="task", params=BellParams, factory=factory)


def registry_with(*specs):
    mod = types.ModuleType("author_plugin")
    by_kind = {}
    for s in specs:
        by_kind.setdefault(s.kind, []).append(s)
    hooks = {"task": "capframe_register_tasks", "evidence": "capframe_register_evidence_sources"}
    for kind, hook in hooks.items():
        if kind in by_kind:
            setattr(mod, hook, capframe.hookimpl(lambda k=kind: by_kind[k]))
    return plugins.build_registry(extra_plugins=[mod])


def cli(monkeypatch, registry, *args):
    monkeypatch.setattr(plugins, "_cached", registry)
    return CliRunner().invoke(main, list(args))


def assert_usage_error(result, *fragments):
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    for f in fragments:
        assert f in result.stderr, result.stderr


# --- action_requirements of the wrong length --------------------------------------------

def test_wrong_number_of_requirements_names_the_class_field_and_fix(monkeypatch):
    with pytest.raises(CapframeError) as exc:
        WrongLength()
    msg = str(exc.value)
    assert "WrongLength" in msg and "action_requirements" in msg and "3" in msg and "2" in msg
    assert isinstance(exc.value, TypeError)  # what the guide promises, still
    result = cli(monkeypatch, registry_with(task_spec(make_wrong_length)), "check", "task", "bell")
    assert_usage_error(result, "WrongLength.action_requirements", "one tuple per action")


# --- ("reach_high") without the comma --------------------------------------------------------

def test_a_string_where_a_tuple_of_names_is_expected_hints_at_the_comma(monkeypatch):
    with pytest.raises(CapframeError) as exc:
        NoComma()
    msg = str(exc.value)
    assert "NoComma.action_requirements[2]" in msg
    assert "got the string 'reach_high'; a one-element tuple needs a trailing comma: " \
           "('reach_high',)" in msg
    assert "'r'" not in msg
    result = cli(monkeypatch, registry_with(task_spec(make_no_comma)), "check", "task", "bell")
    assert_usage_error(result, "trailing comma")


def test_capability_names_given_as_one_string_hints_at_the_comma():
    class OneName(Bell):
        capability_names = ("hear")

    with pytest.raises(CapframeError, match=r"OneName.capability_names: got the string 'hear'; "
                                            r"a one-element tuple needs a trailing comma"):
        OneName()


# --- a capability used but not declared -------------------------------------------------------

def test_person_has_an_undeclared_capability_names_it_and_the_declared_ones(monkeypatch):
    task = Undeclared(capabilities=1)
    task.reset_index(seed=0)
    with pytest.raises(CapframeError) as exc:
        task.step_index(0)
    msg = str(exc.value)
    assert "Undeclared.person_has('see')" in msg and "capability_names" in msg
    assert "'hear'" in msg and "tuple.index" not in msg
    result = cli(monkeypatch, registry_with(task_spec(make_undeclared)), "check", "task", "bell")
    assert_usage_error(result, "person_has('see')")


# --- a lambda factory --------------------------------------------------------------------------

def test_the_task_kit_refuses_a_lambda_factory():
    spec = task_spec(lambda params, capabilities=None: Bell(capabilities, params))
    with pytest.raises(ConformanceError) as exc:
        check_task(spec, n_steps=50)
    msg = str(exc.value)
    assert "task 'bell'" in msg and "factory" in msg and "module level" in msg


def test_the_task_kit_refuses_params_that_do_not_pickle():
    @attrs.frozen
    class LocalParams:  # defined in a function: pickle cannot find it
        max_steps: int = 20

    spec = attrs.evolve(task_spec(make_bell), params=LocalParams)
    with pytest.raises(ConformanceError, match=r"params .*LocalParams.* module level"):
        check_task(spec, n_steps=50)


def test_a_two_worker_run_with_a_lambda_factory_exits_2_naming_the_plugin(monkeypatch,
                                                                          tmp_path):
    spec = task_spec(lambda params, capabilities=None: Bell(capabilities, params))
    config = tmp_path / "bell.toml"
    config.write_text(textwrap.dedent("""
        [experiment]
        trials = 1
        episodes = 2
        agents = ["rl"]
        [task]
        name = "bell"
        [pretrain]
        episodes = 5
    """))
    result = cli(monkeypatch, registry_with(spec), "run", str(config), "--out",
                 str(tmp_path / "out"), "--workers", "2", "--no-plots")
    assert_usage_error(result, "task 'bell'", "factory", "module level")


# --- a forgotten @capframe.hookimpl, a misspelled entry-point group ----------------------------

def _install(tmp_path, monkeypatch, group, body):
    """A distribution ``author-dist`` with module ``author_mod_<group>`` in entry-point group
    ``group``, found by importlib.metadata on sys.path."""
    module = f"author_mod_{group}"
    (tmp_path / f"{module}.py").write_text(textwrap.dedent(body))
    info = tmp_path / "author_dist-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: author-dist\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[{group}]\nbell = {module}\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    return module


BELL_MODULE = """
    from capframe.registry import ComponentSpec
    from tests.unit.test_plugin_author_errors import BellParams, make_bell

    def capframe_register_tasks():
        return [ComponentSpec(name="bell", kind="task", params=BellParams, factory=make_bell)]
"""


def test_a_forgotten_hookimpl_is_named_when_the_name_is_not_found(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT))
    module = _install(tmp_path, monkeypatch, "capframe", BELL_MODULE)
    with pytest.warns(plugins.PluginLoadWarning, match="has no @capframe.hookimpl"):  # at discovery
        registry = plugins.build_registry()
    result = cli(monkeypatch, registry, "check", "task", "bell")
    assert_usage_error(result, f"{module}.capframe_register_tasks",
                       "@capframe.hookimpl")


def test_a_misspelled_entry_point_group_is_named_when_the_name_is_not_found(tmp_path,
                                                                            monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT))
    _install(tmp_path, monkeypatch, "capfame", BELL_MODULE)
    with pytest.warns(plugins.PluginLoadWarning, match="group 'capfame'"):  # at discovery
        registry = plugins.build_registry()
    result = cli(monkeypatch, registry, "check", "task", "bell")
    assert_usage_error(result, "'capfame'", "author-dist", "'capframe'")


# --- the global np.random in an evidence source -------------------------------------------------

class GlobalNoise(EvidenceSource):
    """Deterministic (it seeds the global generator), yet it draws from np.random."""

    def bind(self, context):
        super().bind(context)
        np.random.seed(1)

    def log_likelihood(self, batch):
        return np.random.normal(size=self.context.capability_space.n_combinations) * 0.0


def make_global_noise(params):
    return GlobalNoise()


class PyRandom(GlobalNoise):
    def bind(self, context):
        EvidenceSource.bind(self, context)
        random.seed(1)

    def log_likelihood(self, batch):
        return np.full(self.context.capability_space.n_combinations, random.random() * 0.0)


def make_py_random(params):
    return PyRandom()


@pytest.fixture(scope="module")
def tiny_bank():
    from capframe.config import config_from_mapping
    from capframe.experiment import pretrain

    reg = plugins.get_registry()
    cfg = config_from_mapping({"task": {"name": "navigation"}, "pretrain": {"episodes": 20}},
                              reg)
    return pretrain(cfg, workers=1)


@pytest.mark.parametrize("factory, module", [(make_global_noise, "numpy.random"),
                                             (make_py_random, "random")])
def test_the_evidence_kit_catches_the_global_random_generators(factory, module, tiny_bank):
    spec = ComponentSpec(name="noisy", kind="evidence", factory=factory)
    nav = plugins.get_registry().get("task", "navigation")
    with pytest.raises(ConformanceError) as exc:
        check_evidence_source(spec, nav, tiny_bank)
    msg = str(exc.value)
    assert "evidence 'noisy'" in msg and f"global {module}" in msg and "context.rng" in msg


# --- n_discrete_states off by one -------------------------------------------------------------

def test_an_index_out_of_range_names_the_index_the_range_and_the_field():
    with pytest.raises(ConformanceError) as exc:
        check_task(task_spec(make_off_by_one), n_steps=50)
    msg = str(exc.value)
    assert "state index 1" in msg and "range(0, 1)" in msg
    assert "n_discrete_states" in msg and "terminal" in msg


# --- capframe check shows the checks that passed -----------------------------------------------

def test_a_failing_check_lists_every_check_with_pass_or_fail(monkeypatch):
    result = cli(monkeypatch, registry_with(task_spec(make_off_by_one)), "check", "task", "bell")
    assert result.exit_code == 1
    out = result.stderr
    assert "ok    gymnasium check_env for every combination" in out
    assert "ok    the same seed gives the same rollout" in out
    assert "FAIL  discretize(observation) agrees with the fast path" in out
    assert "Traceback" not in result.output


def test_the_report_is_on_the_error_too():
    with pytest.raises(ConformanceError) as exc:
        check_task(task_spec(make_off_by_one), n_steps=50)
    results = exc.value.results
    assert [r.passed for r in results].count(False) >= 1
    assert any(r.passed and r.name == "the same spaces for every combination" for r in results)


# --- a folder named capframe in the working directory --------------------------------------------

def test_a_folder_named_capframe_in_the_working_directory_is_named(tmp_path):
    clone = tmp_path / "capframe"
    clone.mkdir()
    (clone / "pyproject.toml").write_text("[project]\nname = 'capframe'\n")
    result = subprocess.run([sys.executable, "-c", "import capframe_plugins.tasks.navigation"],
                            cwd=tmp_path, capture_output=True, text=True)
    assert result.returncode != 0
    assert "has no attribute 'hookimpl'" not in result.stderr
    assert str(clone) in result.stderr and "shadows" in result.stderr


def test_the_kits_accept_the_guide_style_task():
    assert len(check_task(task_spec(make_bell), n_steps=50)) >= 6
