"""Fusion controls: per-source weights, switching sources off by config, contribution
records, and the task cues that reach a source through ``batch.extras``."""

from __future__ import annotations

import functools
import math
import random
import textwrap

import numpy as np
import pytest
from capframe_plugins.models.joint import JointCapabilityModel
from capframe_plugins.tasks.navigation import NavigationTask

from capframe.agent import AgentParams, run_online
from capframe.capabilities import CapabilitySpace
from capframe.config import config_from_mapping, load_config
from capframe.errors import ConfigError
from capframe.interfaces import EvidenceSource
from capframe.session import Session

SPACE = CapabilitySpace(("fast", "open"))
REQ = SPACE.requirement_matrix([(), ("fast",), ("open",)])
PRIOR = np.array([0.04, 0.16, 0.16, 0.64])  # p0 = 0.8 per capability (paper)


class Fixed(EvidenceSource):
    def __init__(self, ll, name="fixed", uses_extras=False):
        self.ll = np.asarray(ll, dtype=np.float64)
        self.name = name
        self.uses_extras = uses_extras
        self.batches = []

    def log_likelihood(self, batch):
        self.batches.append(batch)
        return self.ll


def _session(sources, **kw):
    model = JointCapabilityModel(SPACE, SPACE.independent_log_prior(0.8))
    return Session(SPACE, REQ, model, sources, **kw)


def _bayes(log_terms):
    w = PRIOR * np.exp(np.sum(log_terms, axis=0))
    return w / w.sum()


def test_weights_temper_each_source():
    a = Fixed([0.0, -1.0, 0.0, -1.0], "a")
    b = Fixed([0.0, 0.0, -2.0, -2.0], "b")
    s = _session([a, b], batch_length=1, weights=[0.5, 2.0])
    s.observe(0, 0, exploratory=False)
    np.testing.assert_allclose(s.probabilities, _bayes([0.5 * a.ll, 2.0 * b.ll]), rtol=1e-12)


@pytest.mark.parametrize("weights", [[1.0], [1.0, 0.0], [1.0, -1.0], [1.0, math.inf],
                                     [1.0, math.nan]])
def test_bad_weights_are_refused(weights):
    with pytest.raises(ConfigError, match="weights"):
        _session([Fixed([0.0] * 4), Fixed([0.0] * 4)], weights=weights)


def test_contributions_show_which_source_moved_which_capability():
    # a speaks only about fast (its L depends on bit 0), b only about open (bit 1)
    a = Fixed([0.0, 2.0, 0.0, 2.0], "a")
    b = Fixed([0.0, 0.0, -3.0, -3.0], "b")
    s = _session([a, b], batch_length=1, record_contributions=True, weights=[1.0, 0.5])
    s.observe(0, 0, exploratory=False)
    ca, cb = s.contributions
    assert (ca["source"], cb["source"]) == ("a", "b")
    np.testing.assert_allclose(ca["before"], [0.8, 0.8])
    # a alone: odds of fast 4 * e^2; open untouched
    assert ca["alone"][0] == pytest.approx(4 * math.e**2 / (1 + 4 * math.e**2), rel=1e-12)
    assert ca["alone"][1] == pytest.approx(0.8, rel=1e-12)
    # b alone, weighted 0.5: odds of open 4 * e^-1.5; fast untouched
    assert cb["alone"][1] == pytest.approx(4 * math.exp(-1.5) / (1 + 4 * math.exp(-1.5)),
                                           rel=1e-12)
    assert cb["alone"][0] == pytest.approx(0.8, rel=1e-12)
    np.testing.assert_allclose(cb["L"], 0.5 * b.ll)
    np.testing.assert_allclose(ca["after"], s.marginals)
    np.testing.assert_allclose(ca["after"], _bayes([a.ll, 0.5 * b.ll]) @ SPACE.bits)


def test_extras_are_asked_for_only_when_a_source_reads_them():
    class Spy(NavigationTask):
        calls = 0

        def cues(self):
            Spy.calls += 1
            return super().cues()

    for reads in (False, True):
        Spy.calls = 0
        task = Spy(capabilities="fast")
        task.reset_index(seed=1)
        src = Fixed([0.0] * 4, uses_extras=reads)
        model = JointCapabilityModel(SPACE, SPACE.independent_log_prior(0.8))
        session = Session.from_task(task, model, [src], batch_length=5)
        from capframe_plugins.learners.tabular_q import TabularQ

        learner = TabularQ(task.n_discrete_states, task.action_space.n)
        run_online(task, learner, session, None, AgentParams(epsilon=0.0), 1,
                   random.Random(0))
        pairs = sum(len(b) for b in src.batches)
        assert pairs > 0
        if reads:  # one cue per evidence pair, each the task's cue vector
            assert Spy.calls == session.n_evidence
            extras = [e for b in src.batches for e in b.extras]
            assert all(len(e) == 2 for e in extras)  # one cue per capability
        else:
            assert Spy.calls == 0
            assert all(e is None for b in src.batches for e in b.extras)


# ------------------------------------------------------------------------------------------
# config
# ------------------------------------------------------------------------------------------


def _cfg(evidence, agents=("rlc",)):
    return config_from_mapping({"experiment": {"agents": list(agents)},
                                "task": {"name": "navigation"}, "evidence": evidence})


def test_enabled_and_weight_are_read_for_any_source():
    cfg = _cfg([{"name": "policy", "weight": 0.25}, {"name": "vision", "enabled": False}])
    policy, vision = cfg.evidence
    assert (policy.enabled, policy.weight) == (True, 0.25)
    assert (vision.enabled, vision.weight) == (False, 1.0)
    # the reserved keys never reach the source's own parameters
    assert not hasattr(policy.params, "weight") and not hasattr(policy.params, "enabled")


def test_a_source_declaring_a_reserved_key_is_refused():
    import attrs as _attrs

    from capframe.plugins import build_registry
    from capframe.registry import ComponentSpec

    @_attrs.frozen
    class Clashing:
        weight: float = 1.0

    import types

    import capframe

    mod = types.ModuleType("clash_plugin")
    mod.capframe_register_evidence_sources = capframe.hookimpl(
        lambda: [ComponentSpec(name="clash", kind="evidence", factory=lambda p: None,
                               params=Clashing)])
    mod.capframe_register_evidence_sources.__name__ = "capframe_register_evidence_sources"
    reg = build_registry(extra_plugins=[mod])
    with pytest.raises(ConfigError, match=r"declares parameter\(s\) \['weight'\], which "
                                          r"every \[\[evidence\]\] table reserves"):
        config_from_mapping({"task": {"name": "navigation"},
                             "evidence": [{"name": "clash"}]}, registry=reg)


def test_bad_fusion_controls_are_reported_with_their_path():
    with pytest.raises(ConfigError) as exc:
        _cfg([{"name": "policy", "weight": 0}, {"name": "vision", "enabled": "no",
                                                  "weight": "high"}])
    text = str(exc.value)
    assert "evidence[0].weight: expected a positive, finite number" in text
    assert "evidence[1].enabled: expected true or false" in text
    assert "evidence[1].weight" in text


def test_every_source_disabled_is_refused_for_rlc_agents():
    with pytest.raises(ConfigError, match="every source has enabled = false"):
        _cfg([{"name": "policy", "enabled": False}])
    assert _cfg([{"name": "policy", "enabled": False}], agents=("rl",)).evidence


def test_set_switches_a_source_off(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(textwrap.dedent("""
        [task]
        name = "navigation"
        [[evidence]]
        name = "policy"
        [[evidence]]
        name = "vision"
    """))
    cfg = load_config(path, overrides={"evidence.0.enabled": False, "evidence.1.weight": 0.5})
    assert [(c.name, c.enabled, c.weight) for c in cfg.evidence] == [
        ("policy", False, 1.0), ("vision", True, 0.5)]


# ------------------------------------------------------------------------------------------
# the task kit checks cues
# ------------------------------------------------------------------------------------------


def _nav_spec(cls):
    from capframe_plugins.tasks.navigation import NavigationParams

    from capframe.registry import ComponentSpec

    return ComponentSpec(name="nav-variant", kind="task", params=NavigationParams,
                         factory=functools.partial(_make_nav, cls))  # the kit pickles it


def _make_nav(cls, params, capabilities=None):
    return cls(capabilities, params)


def test_the_task_kit_checks_navigation_cues():
    from capframe.testing import check_task

    assert any(line.startswith("cues:") for line in check_task(_nav_spec(NavigationTask),
                                                               n_steps=200))


class Peeking(NavigationTask):  # module level: the kit pickles tasks
    def cues(self):
        return np.array([self._rng.random(), np.nan])  # consumes the dynamics' stream


class Undeclared(NavigationTask):
    has_cues = False


def test_the_task_kit_catches_cues_that_draw_from_the_task_rng():
    from capframe.testing import ConformanceError, check_task

    with pytest.raises(ConformanceError, match="asking for cues changed the rollout"):
        check_task(_nav_spec(Peeking), n_steps=10)


def test_the_task_kit_wants_has_cues_with_cues():
    from capframe.testing import ConformanceError, check_task

    with pytest.raises(ConformanceError, match="overrides cues\\(\\) but has_cues is False"):
        check_task(_nav_spec(Undeclared), n_steps=10)
