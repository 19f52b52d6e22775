"""Action validity in the compiled lock-step engine: the Scavenger Hunt (a task that declares
it) runs in the compiled engine exactly as in the loop engine, pre-training included, and the
numpy engine still refuses it."""

from __future__ import annotations

import importlib.util
import random
import tomllib

import numpy as np
import pytest

from capframe import experiment as ex
from capframe.config import config_from_mapping
from capframe.lockstep.run import choose_engine, engine_problems
from capframe.plugins import get_registry
from .test_lockstep import _compare  # compiled against loop, run by run

pytestmark = pytest.mark.skipif(importlib.util.find_spec("numba") is None,
                                reason="numba is not installed")

HUNT = """
seed = 5
[experiment]
trials = 2
episodes = 12
agents = ["rl", "rlc", "rlc-kexp"]
combinations = ["color+sound", "fast+color+sight", "none", "fast+color+sight+sound"]
[task]
name = "scavenger-hunt"
[learner]
name = "tabular-q"
alpha = 0.1
gamma = 1.0
initial_value = 300.0   # above every value: an invalid action, never updated, stays above
[agent]
epsilon = 0.4
probe = 0.5
probe_decay = 20
advice = 0.75
advice_decay = 60
[pretrain]
episodes = 40
random_episodes = 120
"""
PAPER = {"evidence": [{"name": "policy", "likelihood": "boltzmann", "temperature": 3.0,
                       "epsilon": 0.05, "variant": "paper"}],
         "agent": {"probe": 0.0, "batch_length": 4},
         "capability_model": {"name": "joint", "change_rate": 0.0}}


def _config(**sections):
    data = tomllib.loads(HUNT)
    for name, table in sections.items():
        data[name] = {**data.get(name, {}), **table} if isinstance(table, dict) else table
    return config_from_mapping(data)


@pytest.fixture(scope="module")
def hunt():
    """The config and a small bank (pre-trained by the loop; the banks' greedy evaluation,
    17 x 17 x 100 episodes, is not what these tests are about)."""
    cfg = _config()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ex, "bank_quality", lambda *args, **kwargs: {})
        bank = ex.pretrain(cfg, workers=1)
    return cfg, bank


def _jobs(cfg, bank):
    names = cfg.experiment.combinations
    return [(t, bank.space.combination_index(n)) for t in range(2) for n in names]


def test_the_recommended_estimator_with_validity_is_the_loop_engines(hunt):
    """Outcome evidence, learned-choice policy evidence (masked-combination: the
    capabilities no *choice* requires are masked), probing of masked valid actions, the
    advice among the choices, a person who may change."""
    cfg, bank = hunt
    assert _compare(cfg, bank, _jobs(cfg, bank), "compiled") < 1e-9


def test_probing_among_the_masked_valid_actions_is_the_loop_engines(hunt):
    """Policy evidence alone: no source says how informative an action is, so every masked
    action is worth probing, the invalid ones too unless the probe skips them; a prior
    below the threshold masks ``drive_fast`` from the start."""
    _, bank = hunt
    cfg = _config(evidence=[{"name": "policy", "repeats": "learned",
                             "variant": "masked-combination", "temperature": 3.0}],
                  agent={"prior": 0.3})
    assert _compare(cfg, bank, _jobs(cfg, bank), "compiled") < 1e-9


def test_the_paper_estimator_with_validity_is_the_loop_engines(hunt):
    _, bank = hunt
    cfg = _config(**PAPER)
    assert _compare(cfg, bank, _jobs(cfg, bank), "compiled") < 1e-9


def test_compiled_pre_training_with_validity_gives_the_loops_bank(hunt):
    from capframe.lockstep.compiled import pretrain_compiled

    cfg, _ = hunt
    jobs = [(cfg, c, 30) for c in (0, 6, 15)] + [(cfg, None, 60)]
    compiled = pretrain_compiled(cfg, jobs, ex.make_task, ex.make_learner, threads=2)
    for (combo, state, counts), job in zip(compiled, jobs):
        loop = ex._pretrain_job(job)
        assert (combo, counts.counts) == (loop[0], loop[2].counts)
        assert all(np.array_equal(state[k], loop[1][k]) for k in ("q", "visits"))  # exactly


def test_the_compiled_path_follows_step_index_along_valid_tours():
    """The kit steps random actions, mostly invalid no-ops here; valid ones reach every room,
    the answers and the end of the tour (found bits in the index, other distances too)."""
    from capframe.lockstep.mt import state_of
    from capframe_plugins.tasks.scavenger_hunt import ScavengerHuntTask

    rng = random.Random(1)
    ended = 0
    for combo in (0, 1, 2, 5, 14, 15, None):
        task = ScavengerHuntTask(capabilities=combo, found_in_state=True, lag_m=2.5,
                                 catch_up_m=1.5)
        task.reset_index(seed=3)
        path = task.compiled_steps()
        st, mt = path.initial_state(combo), state_of(task._rng)
        s = task.reset_index()
        assert path.reset(st, path.ints, path.floats, mt) == s
        for _ in range(1500):
            a = rng.choice(task.valid_actions(s)) if rng.random() < 0.97 else rng.randrange(6)
            want = task.step_index(a)
            have = path.step(st, path.ints, path.floats, a, mt)
            assert (int(have[0]), float(have[1]), bool(have[2]), bool(have[3])) == want
            s = want[0]
            if want[2] or want[3]:
                ended += want[2]
                s = task.reset_index()
                assert path.reset(st, path.ints, path.floats, mt) == s
                assert st[0] == task.combination
    assert ended > 50


def test_the_scavenger_hunt_runs_compiled_and_the_numpy_engine_refuses_it(hunt, monkeypatch):
    cfg, _ = hunt
    task = ex.make_person(cfg, 3)
    assert engine_problems(cfg, task) == []
    assert choose_engine(cfg, task, 1000, lambda line: None) == "compiled"
    monkeypatch.setattr(type(task), "compiled_steps", lambda self: None)  # as without numba
    problems = engine_problems(cfg, task)
    assert any("action validity" in p and "numpy" in p for p in problems), problems
    assert choose_engine(cfg, task, 1000, lambda line: None) == "loop"


def test_a_dqn_config_keeps_the_validity_problem():
    """The lock-step DQN runs on the numpy engine, which does not model validity."""
    pytest.importorskip("torch")
    data = tomllib.loads(HUNT)
    data["learner"] = {"name": "dqn"}
    dqn = config_from_mapping(data)
    problems = engine_problems(dqn, ex.make_person(dqn, 3))
    assert any("action validity" in p for p in problems), problems


def test_valid_actions_out_of_order_are_named(hunt, monkeypatch):
    cfg, _ = hunt
    task = ex.make_person(cfg, 3)
    monkeypatch.setattr(task, "_valid", [tuple(reversed(v)) for v in task._valid])
    assert any("ascending" in p for p in engine_problems(cfg, task))


def test_the_task_kit_passes_for_the_scavenger_hunt():
    from capframe.testing.vector_kit import check_compiled_path

    check_compiled_path(get_registry().get("task", "scavenger-hunt"), n_steps=3000)


def test_run_writes_the_loops_returns_csv(hunt, tmp_path):
    """End to end: ``capframe run``'s compiled lock-step engine writes the loop engine's
    returns.csv byte for byte."""
    cfg, bank = hunt
    bank_file = bank.save(tmp_path / "bank.npz")
    out = {}
    for engine in ("lockstep", "loop"):
        run = _config(experiment={"engine": engine})
        summary = ex.run_experiment(run, tmp_path / engine, workers=2, bank_path=bank_file,
                                    plots=False, log=lambda line: None)
        assert summary["wall_time_s"]["engine"] == ("compiled" if engine == "lockstep"
                                                    else "loop")
        out[engine] = (tmp_path / engine / "returns.csv").read_bytes()
    assert out["lockstep"] == out["loop"]
