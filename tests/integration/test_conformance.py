"""Every registered component passes its conformance kit (capframe.testing)."""

from __future__ import annotations

import numpy as np
import pytest

from capframe.config import load_config
from capframe.experiment import pretrain
from capframe.plugins import get_registry
from capframe.testing import (
    ConformanceError,
    check_capability_model,
    check_evidence_source,
    check_learner,
    check_task,
)
from pathlib import Path

REG = get_registry()
ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("name", REG.names("task"))
def test_every_task_passes_the_task_kit(name):
    assert len(check_task(REG.get("task", name))) >= 6


@pytest.mark.parametrize("name", REG.names("learner"))
def test_every_learner_passes_the_learner_kit(name):
    if name.startswith("dqn"):
        pytest.importorskip("torch")  # the optional dqn extra
    assert len(check_learner(REG.get("learner", name))) == 6


@pytest.mark.parametrize("name", REG.names("capability-model"))
def test_every_capability_model_passes_its_kit(name):
    assert len(check_capability_model(REG.get("capability-model", name))) == 2


@pytest.fixture(scope="module")
def bank():
    cfg = load_config(ROOT / "configs" / "navigation-quick.toml",
                      overrides={"pretrain.episodes": 200})
    return pretrain(cfg, workers=1)


@pytest.mark.parametrize("name", REG.names("evidence"))
def test_every_evidence_source_passes_its_kit(name, bank):
    spec = REG.get("evidence", name)
    assert len(check_evidence_source(spec, REG.get("task", "navigation"), bank)) == 5


from capframe_plugins.learners.tabular_q import TabularQ  # noqa: E402
from capframe_plugins.models.joint import JointCapabilityModel  # noqa: E402


class Careless(TabularQ):  # module level, like every factory below: the kits pickle them
    def greedy_action(self, observation, enabled=None):
        return super().greedy_action(observation, None)


def make_careless(params, task):
    return Careless(task.n_discrete_states, task.action_space.n, params)


def test_the_learner_kit_catches_a_learner_that_ignores_enabled():
    import attrs

    spec = attrs.evolve(REG.get("learner", "tabular-q"), factory=make_careless)
    with pytest.raises(ConformanceError, match="enabled") as exc:
        check_learner(spec)
    # every check ran (six), and only the one that should fail failed
    assert len(exc.value.results) == 6
    assert [r.name for r in exc.value.results if not r.passed] == [
        "finite action values; greedy choice only among enabled actions"]


class Halved(JointCapabilityModel):
    def update(self, log_likelihood):
        super().update(np.asarray(log_likelihood) * 0.5)


def make_halved(params, space, log_prior=None):
    return Halved(space, log_prior)


def test_the_model_kit_catches_a_model_that_is_not_bayes():
    import attrs

    spec = attrs.evolve(REG.get("capability-model", "joint"), factory=make_halved)
    with pytest.raises(AssertionError, match="Bayes"):
        check_capability_model(spec)


from capframe_plugins.tasks.navigation import NavigationTask  # noqa: E402


class Oblivious(NavigationTask):
    """Every person walks fast and opens doors, whatever the combination."""

    def reset_index(self, *, seed=None):
        s = super().reset_index(seed=seed)
        self._fast = self._open = True
        return s


def _make_oblivious(params, capabilities=None):
    return Oblivious(capabilities, params)


def test_the_task_kit_catches_a_capability_that_changes_nothing():
    import attrs

    spec = attrs.evolve(REG.get("task", "navigation"), factory=_make_oblivious)
    with pytest.raises(AssertionError, match="'fast' changes neither"):
        check_task(spec)


class Unnormalised(TabularQ):
    def action_probabilities(self, observation, enabled=None, temperature=1.0):
        return np.full(self.n_actions, 0.9)  # finite and positive, but sums to 1.8


def make_unnormalised(params, task):
    return Unnormalised(task.n_discrete_states, task.action_space.n, params)


def test_the_learner_kit_catches_unnormalised_action_probabilities():
    import attrs

    spec = attrs.evolve(REG.get("learner", "tabular-q"), factory=make_unnormalised)
    with pytest.raises(AssertionError, match="probabilities"):
        check_learner(spec)


def test_boltzmann_action_probabilities_of_known_values():
    import math

    from capframe_plugins.learners.tabular_q import TabularQ

    q = TabularQ(1, 3)
    q.load_state_dict({"q": np.array([[0.0, math.log(3.0), 5.0]]),
                       "visits": np.zeros(1, dtype=np.int64)})
    # exp(0) : exp(ln 3) = 1 : 3 among the first two; the third disabled
    assert np.allclose(q.action_probabilities(0, [0, 1]), [0.25, 0.75, 0.0])
    # temperature 2: weights 1 : sqrt(3)
    assert np.allclose(q.action_probabilities(0, [0, 1], 2.0),
                       [1 / (1 + 3 ** 0.5), 3 ** 0.5 / (1 + 3 ** 0.5), 0.0])
    with pytest.raises(ValueError, match="temperature must be > 0"):
        q.action_probabilities(0, None, 0.0)
    with pytest.raises(ValueError, match="no enabled action"):
        q.action_probabilities(0, [])
    with pytest.raises(ValueError, match="not a boolean mask"):
        q.action_probabilities(0, [True, False, True])


def test_the_kits_import_nothing_from_the_built_in_plugins():
    """The core gets the capability model of the evidence kit's shift check through the
    registry (or a parameter), not by importing capframe_plugins."""
    import ast

    for path in sorted((ROOT / "capframe" / "testing").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n.split(".")[0] == "capframe_plugins" for n in names), path


def test_the_evidence_kit_takes_the_model_as_a_parameter(bank):
    spec = REG.get("evidence", "policy")
    done = check_evidence_source(spec, REG.get("task", "navigation"), bank,
                                 model_spec=REG.get("capability-model", "joint"))
    assert "unchanged in effect by a constant shift" in done
