"""The lock-step engine against the loop engine, its uniform streams, the navigation
lock-step path, and the configs it covers or refuses."""

from __future__ import annotations

import importlib.util
import random

import attrs
import numpy as np
import pytest

from capframe import experiment as ex
from capframe.config import config_from_mapping as load_config_data
from capframe.errors import ConfigError
from capframe.lockstep.engine import run_lockstep
from capframe.lockstep.run import chunks, choose_engine, engine_problems
from capframe.lockstep.tape import Uniforms
from capframe.plugins import get_registry
from capframe.testing import ConformanceError
from capframe.testing.vector_kit import check_vector_path
from capframe_plugins.tasks.navigation import NavigationTask
from capframe_plugins.tasks.navigation_vector import NavigationSteps

REG = get_registry()


def test_each_copy_draws_its_own_random_random_stream():
    seeds = [0, 1, 7, 2**40 + 3, 2**63 - 5]
    tape = Uniforms([random.Random(s) for s in seeds], block=4)
    ref = [random.Random(s) for s in seeds]
    pick = np.random.default_rng(3)
    for _ in range(500):  # uneven draws: some copies draw, others not; blocks refill
        rows = np.flatnonzero(pick.random(len(seeds)) < 0.5)
        assert tape.take(rows).tolist() == [ref[i].random() for i in rows]


def test_the_tape_starts_where_the_generator_is_and_leaves_it_alone():
    rng = random.Random(5)
    for _ in range(11):
        rng.random()
    tape = Uniforms([rng])
    ahead = random.Random(5)
    for _ in range(11):
        ahead.random()
    twelfth = ahead.random()
    assert tape.take(np.array([0])).tolist() == [twelfth]
    assert rng.random() == twelfth  # the generator itself was not advanced by the tape


def test_the_navigation_lock_step_path_passes_the_kit():
    check_vector_path(REG.get("task", "navigation"), n_steps=1500)


class _Sloppy(NavigationSteps):
    """Forgets the refusal draw: a person who can open never refuses."""

    def step(self, rows, actions, uniforms):
        saved, self.open = self.open, np.zeros_like(self.open)
        try:
            states, reward, term, trunc = super().step(rows, actions, uniforms)
        finally:
            self.open = saved
        return states, reward, term, trunc


class _SloppyTask(NavigationTask):
    def vector_steps(self, combinations):
        return _Sloppy(self, combinations)


@pytest.mark.skipif(importlib.util.find_spec("numba") is None, reason="numba is not installed")
def test_the_navigation_compiled_path_passes_the_kit():
    from capframe.testing.vector_kit import check_compiled_path

    check_compiled_path(REG.get("task", "navigation"), n_steps=3000)


@pytest.mark.skipif(importlib.util.find_spec("numba") is None, reason="numba is not installed")
def test_the_kit_catches_a_compiled_path_that_disagrees():
    from types import SimpleNamespace

    from capframe.testing.vector_kit import check_compiled_path

    class Shifted(NavigationTask):
        def compiled_steps(self):
            real = super().compiled_steps()
            floats = real.floats.copy()
            floats[3] = 0.5  # refuses ten times as often as the task says
            return SimpleNamespace(**{**vars(real), "floats": floats})

    spec = attrs.evolve(REG.get("task", "navigation"),
                        factory=lambda params, capabilities=None: Shifted(capabilities, params))
    with pytest.raises(ConformanceError, match=r"compiled step disagrees with step_index at "
                                               r"step \d+: copy \d+ \((person|a random).*"
                                               r"with action 8 \(open_door\)"):
        check_compiled_path(spec, n_steps=6000)


@pytest.mark.skipif(importlib.util.find_spec("numba") is None, reason="numba is not installed")
def test_compiled_pre_training_gives_the_loops_bank():
    from capframe.lockstep.compiled import pretrain_compiled

    cfg = load_config_data(_toml(SMALL))
    jobs = [(cfg, c, 60) for c in range(4)] + [(cfg, None, 150)]
    compiled = pretrain_compiled(cfg, jobs, ex.make_task, ex.make_learner, threads=2)
    for (c1, state1, counts1), job in zip(compiled, jobs):
        c2, state2, counts2 = ex._pretrain_job(job)
        assert c1 == c2
        assert np.array_equal(state1["q"], state2["q"])  # bit for bit
        assert np.array_equal(state1["visits"], state2["visits"])
        assert counts1.counts == counts2.counts


def test_the_kit_names_the_first_state_and_action_where_a_path_disagrees():
    spec = attrs.evolve(REG.get("task", "navigation"),
                        factory=lambda params, capabilities=None: _SloppyTask(capabilities,
                                                                              params))
    with pytest.raises(ConformanceError, match=r"disagrees with step_index at step \d+: "
                                               r"copy \d+ \(person '(open|fast\+open)'\) in "
                                               r"state \d+ with action 8 \(open_door\)"):
        check_vector_path(spec, n_steps=3000)


SMALL = """
seed = 3
[experiment]
trials = 2
episodes = 40
agents = ["rl", "rlc", "rlc-kexp"]
[task]
name = "navigation"
[pretrain]
episodes = 300
"""


@pytest.fixture(scope="module")
def small():
    cfg = load_config_data(_toml(SMALL))
    return cfg, ex.pretrain(cfg, workers=1)


def _toml(text):
    import tomllib

    return tomllib.loads(text)


ENGINES = ["numpy", pytest.param("compiled", marks=pytest.mark.skipif(
    importlib.util.find_spec("numba") is None, reason="numba is not installed"))]


def _run(engine, cfg, bank, jobs):
    if engine == "compiled":
        from capframe.lockstep.compiled import run_compiled

        return run_compiled(cfg, bank, jobs, ex.make_person, ex.make_session, threads=2)
    return run_lockstep(cfg, bank, jobs, ex.make_person, ex.make_session)


def _compare(cfg, bank, jobs, engine="numpy"):
    lock = _run(engine, cfg, bank, jobs)
    worst = 0.0
    for job in jobs:
        loop = ex.run_job(cfg, bank, *job)
        for agent, (returns, estimates) in loop.items():
            returns2, estimates2 = lock[job][agent]
            assert returns2 == returns, (job, agent)  # bit for bit
            assert [n for n, _ in estimates2] == [n for n, _ in estimates], (job, agent)
            for (_, m1), (_, m2) in zip(estimates, estimates2):
                worst = max(worst, float(np.abs(np.subtract(m1, m2)).max()))
    return worst


@pytest.mark.parametrize("engine", ENGINES)
def test_lock_step_runs_are_the_loop_engines_runs(small, engine):
    cfg, bank = small
    jobs = [(t, c) for t in range(2) for c in range(4)]
    assert _compare(cfg, bank, jobs, engine) < 1e-9


@pytest.mark.parametrize("engine", ENGINES)
def test_the_paper_estimator_in_lock_step_is_the_loop_engines(small, engine):
    cfg, bank = small
    data = _toml(SMALL)
    data["evidence"] = [{"name": "policy", "variant": "paper", "repeats": "every"}]
    data["agent"] = {"probe": 0.0, "batch_length": 4}
    data["experiment"]["record_every"] = 3
    paper = load_config_data(data)
    assert _compare(paper, bank, [(0, c) for c in range(4)], engine) < 1e-9


@pytest.mark.parametrize("engine", ENGINES)
def test_a_deterministic_case_is_the_same_trajectory(small, engine):
    """epsilon 0 and a task without chance: the same returns bit for bit (``_compare``);
    the posteriors differ only by rounding (numpy's log and sums against ``math``'s)."""
    _, bank = small
    data = _toml(SMALL)
    data["agent"] = {"epsilon": 0.0}
    data["task"].update(door_open_p=0.0, slow_step_p=0.0, refuse_p=0.0, distance_noise=0.0)
    cfg = load_config_data(data)
    assert _compare(cfg, bank, [(0, c) for c in range(4)], engine) < 1e-12


@pytest.mark.parametrize("engine", ENGINES)
def test_chunks_do_not_change_a_run(small, engine):
    cfg, bank = small
    jobs = [(t, c) for t in range(2) for c in range(4)]
    whole = _run(engine, cfg, bank, jobs)
    for part in (jobs[:3], jobs[3:]):
        alone = _run(engine, cfg, bank, part)
        for job in part:
            assert alone[job] == whole[job]


@pytest.mark.skipif(importlib.util.find_spec("numba") is None, reason="numba is not installed")
def test_compiled_manipulation_runs_are_the_loop_engines_runs():
    """Outcome evidence from pre-training counts (rewards in the outcome), the planner's
    and the person's random ties, CPython's shuffle at every reset."""
    data = _toml(SMALL.replace('"navigation"', '"manipulation"'))
    data["agent"] = {"epsilon": 0.6}
    cfg = load_config_data(data)
    bank = ex.pretrain(cfg, workers=1)
    assert _compare(cfg, bank, [(t, c) for t in range(2) for c in range(4)], "compiled") < 1e-9


@pytest.mark.skipif(importlib.util.find_spec("numba") is None, reason="numba is not installed")
def test_a_compiled_path_that_understates_max_steps_is_an_error_not_an_overrun(small,
                                                                                monkeypatch):
    from types import SimpleNamespace

    from capframe.lockstep.compiled import run_compiled

    cfg, bank = small
    real = NavigationTask.compiled_steps

    def understated(self):
        return SimpleNamespace(**{**vars(real(self)), "max_steps": 1})

    monkeypatch.setattr(NavigationTask, "compiled_steps", understated)
    with pytest.raises(IndexError, match="max_steps"):
        run_compiled(cfg, bank, [(0, 1)], ex.make_person, ex.make_session)


def test_chunks_cover_every_job_once_and_fill_the_workers():
    jobs = list(range(120))
    for workers in (1, 2, 16):
        parts = chunks(jobs, 3, workers)
        assert [j for p in parts for j in p] == jobs
        assert max(len(p) for p in parts) * 3 <= 1200
        assert len(parts) <= max(1, workers)
    assert len(chunks(list(range(1000)), 3, 1)) == 3  # 1,200 runs at most in one


def test_uncovered_configs_are_named_and_refused_or_run_by_the_loop(small):
    data = _toml(SMALL)
    data["evidence"] = [{"name": "vision"}]
    data["person"] = {"changes": [{"episode": 10, "lose": ["fast"]}]}
    cfg = load_config_data(data)
    task = ex.make_person(cfg, 3)
    problems = engine_problems(cfg, task)
    assert any("'vision'" in p for p in problems)
    assert any("changes" in p for p in problems)
    said = []
    assert choose_engine(cfg, task, 10_000, said.append) == "loop"
    assert said and said[0].startswith("engine: loop (")
    data["experiment"]["engine"] = "lockstep"
    with pytest.raises(ConfigError, match="does not cover this config"):
        choose_engine(load_config_data(data), task, 10_000, said.append)


def test_auto_takes_lock_step_only_where_it_pays(small):
    cfg, _ = small
    task = ex.make_person(cfg, 0)
    said = []
    assert choose_engine(cfg, task, 24, said.append) == "loop"
    compiled = importlib.util.find_spec("numba") is not None
    assert choose_engine(cfg, task, 360, said.append) == ("compiled" if compiled
                                                          else "lockstep")
    assert said[-1].endswith("lock-step (360 runs together)")


def test_final_csvs_are_merged_from_the_parts_bytes_unchanged(tmp_path):
    """MergedCsv gives exactly what formatting every row again gives (agents in order,
    each part's block of each agent, an agent missing from some parts)."""
    from capframe.rundir import RETURNS_HEADER, MergedCsv, csv_bytes, write_part

    rng = random.Random(1)
    rows, parts = {}, []
    for trial in range(3):
        for combo in ("none", "fast,open"):  # a name csv must quote
            base = tmp_path / f"t{trial}_{combo}"
            table = [(a, trial, combo, ep, rng.choice([-1.0, 0.1, 1e-300, 49.0]))
                     for a in ("rl", "rlc", "rlc-kexp") if not (a == "rl" and trial == 1)
                     for ep in range(4)]
            write_part(base, {"trial": trial}, {"returns": table})
            parts.append(base.with_suffix(".returns.csv"))
            for r in table:
                rows.setdefault(r[0], []).append(r)
    agents = ["rl", "rlc", "rlc-kexp"]
    want = csv_bytes(RETURNS_HEADER, [r for a in agents for r in rows[a]])
    merged = MergedCsv(RETURNS_HEADER, parts, agents)
    assert bytes(merged) == want
    assert max(len(chunk) for chunk in merged) < len(want)  # written block by block


def test_parts_are_formatted_as_the_csv_writer_would():
    """job_tables writes each trial's rows directly; the bytes must be csv_bytes' bytes of
    the same rows, quoted names and special floats included."""
    from capframe.rundir import ESTIMATES_HEADER, RETURNS_HEADER, csv_bytes, job_tables

    rng = random.Random(2)
    odd = [0.1, 1 / 3, 1e-300, -0.0, float("nan"), float("inf"), 5e-324, 1e16, -37.0]
    for cname, names in (("fast+open", ("fast", "open")), ("a,b+c", ("a,b", 'c"d'))):
        results = {"rl": ([rng.choice(odd) for _ in range(40)], []),
                   "rlc": ([rng.random() for _ in range(40)],
                           [(i, tuple(rng.choice(odd) for _ in names)) for i in range(25)])}
        ret = [(a, 3, cname, ep, g) for a, (gs, _) in results.items() for ep, g in enumerate(gs)]
        est = [(a, 3, cname, step, n, m) for a, (_, es) in results.items() for step, marg in es
               for n, m in zip(names, marg)]
        tables = job_tables(results, 3, cname, names)
        assert tables["returns"] == (csv_bytes(RETURNS_HEADER, ret), len(ret))
        assert tables["estimates"] == (csv_bytes(ESTIMATES_HEADER, est), len(est))


@pytest.mark.parametrize("engine", ["lockstep"])
def test_resuming_a_finished_lockstep_run_runs_nothing_and_gives_the_same_files(tmp_path, engine):
    from capframe.config import config_from_mapping
    from capframe.experiment import run_experiment

    cfg = config_from_mapping({"seed": 2, "task": {"name": "navigation"},
                               "experiment": {"trials": 1, "episodes": 20, "engine": engine,
                                              "early_episodes": 5, "workers": 1},
                               "pretrain": {"episodes": 100}})
    out = tmp_path / "run"
    first = run_experiment(cfg, out, plots=False, log=lambda m: None)
    returns = (out / "returns.csv").read_bytes()
    again = run_experiment(cfg, out, resume=True, plots=False, log=lambda m: None)
    assert (out / "returns.csv").read_bytes() == returns
    assert again["agents"] == first["agents"]
