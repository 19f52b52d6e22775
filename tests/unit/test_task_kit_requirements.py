"""The task kit's check of C(a) (capframe.testing.requirements_kit): a task declaring
``has_factored_outcomes`` whose action outcome depends on a capability outside C(a) fails,
with the model and without, naming the action, C(a) and the hidden capability; the real
tasks pass; a correct stochastic task is not failed by noise."""

from __future__ import annotations

import functools

import attrs
import numpy as np
import pytest

from capframe.interfaces import Task
from capframe.plugins import get_registry
from capframe.testing import ConformanceError, check_task
from capframe.testing.requirements_kit import check_requirements, outcome_test, \
    requirement_pairs
from capframe_plugins.tasks.errands import SPEC, ErrandsTask

CHECK = "each action's outcome depends only on the capabilities it requires"


class NeedsLiftToo(ErrandsTask):
    """Errands whose ``ask_walk_fast`` also needs ``lift`` to succeed, undeclared."""

    def _broken(self):
        """Whether ``ask_walk_fast`` fails for this person whatever their walk_fast."""
        return not self.person_has("lift")

    def step_index(self, action):
        if action == 1 and self._broken():
            saved, self.combination = self.combination, self.combination & ~1
            try:
                return super().step_index(action)
            finally:
                self.combination = saved
        return super().step_index(action)

    def transition_model(self):
        model = super().transition_model()
        if model is None or not self._broken():
            return model
        k, p = self.params.n_capabilities, self.params
        for s in range(0, self.n_discrete_states - 1, k):  # the walk_fast errands
            model.probs[s, 1] = 0.0
            model.probs[s, 1, s] = 1.0
            model.rewards[s, 1] = p.help_reward
        return model


class NeedsLiftLikeStairs(NeedsLiftToo):
    """``ask_walk_fast`` fails unless the person has both or neither of ``stairs`` and
    ``lift``: flipping both at once (everything outside C(a) at k = 3) keeps the outcome,
    flipping one changes it."""

    def _broken(self):
        return self.person_has("lift") != self.person_has("stairs")


class NeedsLiftTooNoModel(NeedsLiftToo):
    transition_model = Task.transition_model


class ErrandsNoModel(ErrandsTask):
    transition_model = Task.transition_model


def _make(cls, k, params, capabilities=None):
    return cls(capabilities, attrs.evolve(params, n_capabilities=k))


def _spec(cls, k=4):
    return attrs.evolve(SPEC, factory=functools.partial(_make, cls, k))


def test_the_wrong_tasks_really_are_wrong():
    """The premise: with lift the walk_fast errand gets done, without it never."""
    for cls in (NeedsLiftToo, NeedsLiftTooNoModel):
        done = {}
        for person in ("walk_fast", "walk_fast+lift"):
            task = _make(cls, 4, SPEC.params(), person)
            task.reset_index(seed=0)
            task.kind, done[person] = 0, 0
            for _ in range(50):
                task.number = 0
                task.kind = 0
                s, _, _, _ = task.step_index(1)
                done[person] += s != 0
        assert done == {"walk_fast": 0, "walk_fast+lift": pytest.approx(45, abs=8)}
    model = _make(NeedsLiftToo, 4, SPEC.params(), "walk_fast").transition_model()
    assert model.probs[0, 1, 0] == 1.0


@pytest.mark.parametrize("cls, how", [(NeedsLiftToo, "exactly, from transition_model()"),
                                      (NeedsLiftTooNoModel, "in seeded simulations")])
@pytest.mark.parametrize("k", [4, 8])
def test_a_hidden_capability_is_caught_and_named(cls, how, k):
    with pytest.raises(ConformanceError) as err:
        check_task(_spec(cls, k), n_steps=200)
    text = str(err.value)
    assert f"FAIL  {CHECK}" in text
    assert "action 'ask_walk_fast' (C(a) = ('walk_fast',)) depends on 'lift'" in text
    assert how in text
    assert "Declare 'lift' in action_requirements for 'ask_walk_fast'" in text
    # every other check still passes: only this one is wrong
    failed = [r.name for r in err.value.results if not r.passed]
    assert failed == [CHECK]


def test_a_dependence_that_flipping_everything_outside_hides_is_caught():
    # at k = 3 the capabilities outside ask_walk_fast's C(a) are stairs and lift: flipping
    # both keeps "lift == stairs", so only the one-capability changes can see it
    with pytest.raises(ConformanceError) as err:
        check_requirements(_spec(NeedsLiftLikeStairs, 3))
    assert "action 'ask_walk_fast' (C(a) = ('walk_fast',)) depends on" in str(err.value)


def test_the_message_shows_both_outcome_distributions():
    with pytest.raises(ConformanceError) as err:
        check_requirements(_spec(NeedsLiftToo))
    text = str(err.value)
    assert "{s'=0: 1}, expected reward -1" in text  # without lift: the errand stays
    assert "s'=4: 0.225" in text  # with it: 0.9 / 4 to each next kind


def test_the_correct_task_passes_with_and_without_its_model():
    for cls in (ErrandsTask, ErrandsNoModel):
        for k in (1, 3, 6, 8):
            check_requirements(_spec(cls, k))


@pytest.mark.parametrize("seed", range(4))
def test_noise_is_not_a_difference(seed):
    """A correct stochastic task, simulated (no model), at other seeds and a low success
    probability (outcomes as noisy as they get): no failure."""
    params = attrs.evolve(SPEC.params(), success_p=0.5, errands=2)
    spec = attrs.evolve(SPEC, factory=functools.partial(_make, ErrandsNoModel, 3),
                        params=lambda: params)
    check_requirements(spec, seed=seed)


def test_the_g_test_tells_noise_from_a_difference():
    rng = np.random.default_rng(0)
    same = [{(0, 0): {o: int(n) for o, n in enumerate(rng.multinomial(60, [0.2, 0.3, 0.5]))}}
            for _ in range(2)]
    log_p, _ = outcome_test(same[0], same[1], 0)
    assert log_p > np.log(1e-9)
    other = {(0, 0): {0: 60}}
    log_p, s = outcome_test(same[0], other, 0)
    assert log_p < np.log(1e-9) and s == 0
    assert outcome_test(same[0], other, 1)[0] == 0.0  # no visits of action 1: nothing


def test_the_pairs_differ_only_outside_c_of_a():
    for k in (3, 8):
        task = _make(ErrandsTask, k, SPEC.params())
        pairs = requirement_pairs(task, seed=0)
        full = (1 << k) - 1
        for a, c, c2 in pairs:
            keep = sum(1 << j for j in np.flatnonzero(task.requirement_matrix[a]))
            assert c != c2 and (c ^ c2) & keep == 0
        for a in range(task.action_space.n):  # always: all present, and C(a) kept alone
            keep = sum(1 << j for j in np.flatnonzero(task.requirement_matrix[a]))
            assert any(p == (a, full, keep) or p == (a, keep, full) for p in pairs), a
    # k = 3: 4 actions, each with 4 pairs flipping everything outside C(a), and every
    # person against each one-capability change outside C(a): do_it_myself 3 x 4, each ask
    # 2 x 4 (the pairs that join every two persons agreeing on C(a))
    small = requirement_pairs(_make(ErrandsTask, 3, SPEC.params()))
    assert len(small) == 4 * 4 + 3 * 4 + 3 * 2 * 4
    for a in range(4):
        keep = sum(1 << j for j in np.flatnonzero(
            _make(ErrandsTask, 3, SPEC.params()).requirement_matrix[a]))
        for c in range(8):
            for j in range(3):
                if not keep >> j & 1:
                    assert (a, min(c, c ^ 1 << j), max(c, c ^ 1 << j)) in small


@pytest.mark.parametrize("name", get_registry().names("task"))
def test_the_real_tasks_pass(name):
    spec = get_registry().get("task", name)
    passed = check_task(spec, n_steps=200)
    probe = spec.factory(spec.params())
    assert (CHECK in passed) == bool(getattr(probe, "has_factored_outcomes", False))


def test_only_a_task_that_declares_it_is_checked():
    """Navigation's person lags behind on every move unless fast (C(move) = ()): the
    outcome depends on more than C(a) by design, so it does not declare the property and
    the kit does not ask it; asked, it fails."""
    spec = get_registry().get("task", "navigation")
    with pytest.raises(ConformanceError, match="depends on 'fast'"):
        check_requirements(spec)
