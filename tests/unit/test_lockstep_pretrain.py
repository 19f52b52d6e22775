"""Compiled pre-training's side jobs: the bank's greedy evaluation compiled gives the loop's
numbers (with and without action validity), and the threads take the calls as a queue."""

from __future__ import annotations

import importlib.util
import time

import pytest

from capframe import experiment as ex
from capframe.agent import PretrainParams, pretrain_policy
from capframe.config import config_from_mapping
from capframe.lockstep.compiled import _in_threads
from capframe.seeding import python_rng
from .test_lockstep import SMALL, _toml
from .test_lockstep_validity import _config as hunt_config

needs_numba = pytest.mark.skipif(importlib.util.find_spec("numba") is None,
                                 reason="numba is not installed")


def _policies(cfg, episodes):
    """A few briefly trained policies (the loop's pre-training), one per person."""
    space = ex.make_task(cfg).capability_space
    out = []
    for c in range(space.n_combinations):
        task = ex.make_task(cfg, capabilities=c)
        task.reset_index(seed=c)
        learner = ex.make_learner(cfg, task)
        out.append(pretrain_policy(task, learner, PretrainParams(), episodes,
                                   python_rng(c, 9)))
    return space, out


@needs_numba
@pytest.mark.parametrize("which", ["navigation", "scavenger-hunt"])
def test_the_compiled_greedy_evaluation_is_the_loops(which):
    cfg = config_from_mapping(_toml(SMALL)) if which == "navigation" else hunt_config()
    space, policies = _policies(cfg, 600 if which == "navigation" else 60)
    loop = ex.bank_quality(cfg, space, policies[:-1], policies[-1], episodes=7)
    for threads in (1, 2, 3):
        assert ex.bank_quality(cfg, space, policies[:-1], policies[-1], episodes=7,
                               threads=threads) == loop
    assert len({v for row in loop.values() for v in row.values()}) > 1  # not all alike


def test_threads_take_the_next_call_as_each_finishes():
    done = []

    def call(i, seconds):
        time.sleep(seconds)
        done.append(i)
        return i * 10

    calls = [(call, (0, 0.3)), (call, (1, 0.05)), (call, (2, 0.05)), (call, (3, 0.05))]
    assert _in_threads(calls, 2) == [0, 10, 20, 30]
    assert done[-1] == 0  # the long one ran beside all three short ones, not beside one

    def fails():
        raise ValueError("the first failure")

    with pytest.raises(ValueError, match="the first failure"):
        _in_threads([(fails, ()), (call, (4, 0.0))], 2)
