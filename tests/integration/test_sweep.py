"""``capframe sweep``: the sweep file's checks, the local executor, the tables, --resume,
a point that fails alone, and the progress reporters."""

from __future__ import annotations

import csv
import io
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from capframe.errors import ConfigError
from capframe.progress import Plain, Quiet, make_progress
from capframe.sweep import load_sweep, run_sweep
from capframe.sweep.plan import plan
from capframe.sweep.table import bootstrap, metrics

ROOT = Path(__file__).resolve().parents[2]
BASE = """
seed = 3
[experiment]
trials = 1
episodes = 40
agents = ["rl", "rlc"]
early_episodes = 10
workers = 1
[task]
name = "navigation"
[pretrain]
episodes = 200
"""


def sweep_file(tmp_path: Path, body: str, name: str = "s.toml") -> Path:
    (tmp_path / "base.toml").write_text(BASE)
    path = tmp_path / name
    path.write_text('base = "base.toml"\n' + body)
    return path


GRID = """
seeds = [0, 1, 2]
[grid]
"agent.threshold" = [0.3, 0.5, 0.7]
"""
"""The issue's case: 3 thresholds x 3 seeds on a small navigation config."""


def read_csv(path: Path) -> list[dict]:
    return list(csv.DictReader(io.StringIO(path.read_text())))


def cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "capframe.cli", "sweep", *map(str, args)],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout)


# -- the sweep file --------------------------------------------------------------------------


@pytest.mark.parametrize("body, expected", [
    ("[grid]\n", "grid: is empty"),
    ('[grid]\n"agent.threshold" = 0.3\n', "grid.agent.threshold: expected a list"),
    ('[grid]\n"agent.threshold" = []\n', "an empty list sweeps nothing"),
    ('grid = 3\n', "grid: expected a table of lists"),
    ('seeds = [0, 0]\n[grid]\n"agent.prior" = [0.5]\n', "repeats a seed"),
    ('seeds = ["a"]\n[grid]\n"agent.prior" = [0.5]\n', "seeds: expected a non-empty list"),
    ('[[points]]\n"agent.prior" = 0.5\n[grid]\n"agent.prior" = [0.5]\n', "it has both"),
    ('colour = 1\n[grid]\n"agent.prior" = [0.5]\n', "colour: unknown key"),
    ('[set]\n"agent.prior" = 0.4\n[grid]\n"agent.prior" = [0.5]\n', "both swept and in [set]"),
    ('[grid]\nseed = [1, 2]\n', "the seed is set by seeds = [...], not as a swept key"),
    ('seeds = [0]\n[set]\nseed = 5\n[grid]\n"agent.prior" = [0.5]\n',
     "seed: the seed is set by seeds = [...], not as [set]"),
    ('[grid]\n"agent.threshold" = [0.3]\n[grid.agent]\nthreshold = [0.5]\n',
     "agent.threshold: given twice"),
    ('[set]\n"agent.threshold" = 0.5\n[grid]\nagent = [{threshold = 0.3}]\n',
     "agent: both swept and in [set] (agent.threshold)"),
    ('[grid]\n"agent.prior" = [0.5, 0.5]\n', "repeats a value"),
    ('[grid]\na = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]\nb = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]\n'
     'c = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]\nd = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10]\n',
     "at most 10,000"),
])
def test_bad_sweep_files_name_the_problem(tmp_path, body, expected):
    with pytest.raises(ConfigError) as err:
        load_sweep(sweep_file(tmp_path, body))
    assert expected in str(err.value)


def test_a_file_that_is_not_a_sweep_file_is_refused_without_reading_it_whole(tmp_path):
    with pytest.raises(ConfigError, match="not a regular file"):
        load_sweep("/dev/zero")
    with pytest.raises(ConfigError, match="not a regular file"):
        load_sweep(tmp_path)
    path = sweep_file(tmp_path, '[grid]\n"agent.prior" = [0.5]\n')
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())  # a byte-order mark is fine
    assert len(load_sweep(path).points) == 1


def test_a_relative_bank_override_is_the_sweep_files(tmp_path, monkeypatch):
    path = sweep_file(tmp_path, '[set]\n"pretrain.bank" = "bank.npz"\n'
                                '[grid]\n"agent.prior" = [0.5]\n')
    monkeypatch.chdir("/")
    sweep = load_sweep(path)
    assert sweep.points[0].overrides["pretrain.bank"] == str(tmp_path / "bank.npz")
    with pytest.raises(ConfigError, match="bank.npz: no such file"):
        plan(sweep)  # every point has it: the sweep file's problem, before anything starts


def test_every_problem_is_listed_at_once(tmp_path):
    path = sweep_file(tmp_path, 'colour = 1\nseeds = "x"\n[grid]\n"agent.prior" = []\n')
    with pytest.raises(ConfigError) as err:
        load_sweep(path)
    assert len(err.value.problems) == 3, err.value.problems


def test_a_base_that_is_the_sweep_file_itself_is_named(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('base = "s.toml"\n[grid]\n"agent.prior" = [0.5]\n')
    with pytest.raises(ConfigError, match="is this sweep file itself"):
        load_sweep(path)


def test_missing_base_is_named(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('base = "nowhere.toml"\n[grid]\n"agent.prior" = [0.5]\n')
    with pytest.raises(ConfigError, match="nowhere.toml.*is not a file"):
        load_sweep(path)


def test_points_grid_and_seeds_make_the_runs(tmp_path):
    sweep = load_sweep(sweep_file(tmp_path, GRID + '"agent.prior" = [0.5, 0.8, 0.9]\n'))
    assert len(sweep.points) == 3 * 3 * 3
    assert sweep.keys == ("agent.threshold", "agent.prior")
    names = [p.name for p in sweep.points]
    assert len(set(names)) == len(names) and names[:2] == ["p000-s0", "p000-s1"]
    assert sweep.points[-1].overrides == {"agent.threshold": 0.7, "agent.prior": 0.9,
                                          "seed": 2}
    nested = load_sweep(sweep_file(tmp_path, "[grid.agent]\nthreshold = [0.3, 0.7]\n", "n.toml"))
    assert nested.keys == ("agent.threshold",) and len(nested.points) == 2


def test_seeds_alone_replicate_the_base_config(tmp_path):
    sweep = load_sweep(sweep_file(tmp_path, "seeds = [4, 5]\n"))
    assert sweep.keys == () and [p.name for p in sweep.points] == ["p000-s4", "p000-s5"]
    assert [p.overrides for p in sweep.points] == [{"seed": 4}, {"seed": 5}]


def test_an_unknown_override_key_stops_the_sweep_before_it_starts(tmp_path):
    path = sweep_file(tmp_path, '[grid]\n"agent.thresold" = [0.3, 0.7]\n')
    res = cli(path, "--out", tmp_path / "out")
    assert res.returncode == 2, res.stderr
    assert "agent.thresold" in res.stderr and "did you mean 'threshold'" in res.stderr
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_a_point_too_large_for_the_machine_fails_unless_allowed(tmp_path):
    path = sweep_file(tmp_path, '[grid]\n"experiment.episodes" = [40, 1000000000]\n')
    plans = plan(load_sweep(path))
    assert plans[0].cfg is not None and plans[1].cfg is None
    assert "too large for this machine" in plans[1].error and "--allow-large" in plans[1].error
    assert all(p.cfg is not None for p in plan(load_sweep(path), allow_large=True))


def test_resume_where_nothing_is_creates_nothing(tmp_path):
    with pytest.raises(ConfigError, match="no such folder"):
        run_sweep(sweep_file(tmp_path, GRID), tmp_path / "nothing", resume=True)
    assert not (tmp_path / "nothing").exists()


def test_a_damaged_bank_is_pre_trained_again(finished, tmp_path):
    import shutil

    path, out, _ = finished
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    bank = next((copy / "banks").glob("*.bank.npz"))
    bank.write_bytes(bank.read_bytes()[:100])
    shutil.rmtree(copy / "runs" / "p000-s0")
    shutil.rmtree(copy / "runs" / "p000-s1")
    lines = []
    from capframe.progress import Plain

    result = run_sweep(path, copy, workers=1, resume=True, plots=False,
                       progress=Plain(write=lines.append))
    assert not result.failed, result.failed
    assert any("does not load" in line and "pre-training it again" in line for line in lines)
    assert (copy / "sweep.csv").read_bytes() == (out / "sweep.csv").read_bytes()


def test_a_huge_grid_is_refused_before_it_is_built(tmp_path):
    values = ", ".join(str(i) for i in range(200))
    body = "[grid]\n" + "".join(f'"k{j}" = [{values}]\n' for j in range(4))
    with pytest.raises(ConfigError, match="200 x 200 x 200 x 200 = 1,600,000,000 points"):
        load_sweep(sweep_file(tmp_path, body))


def test_a_key_some_points_take_fails_only_the_others(tmp_path):
    path = sweep_file(tmp_path, '[[points]]\n"agent.prior" = 0.5\n'
                                '[[points]]\n"task.name" = "errands"\n"task.n_capabilities" = 2\n'
                                '[[points]]\n"task.n_capabilities" = 2\n')
    plans = plan(load_sweep(path))
    assert [p.cfg is not None for p in plans] == [True, True, False]
    assert "n_capabilities: unknown key" in plans[2].error


def test_a_problem_every_point_hits_is_the_sweep_files(tmp_path):
    with pytest.raises(ConfigError, match="every point fails"):
        plan(load_sweep(sweep_file(tmp_path, '[grid]\n"agent.threshold" = [2, 3]\n')))


# -- running ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sweep")
    path = sweep_file(tmp, GRID)
    out = tmp / "out"
    result = run_sweep(path, out, workers=2)
    return path, out, result


def test_sweep_csv_has_a_row_per_point_and_seed_from_their_summaries(finished):
    _path, out, result = finished
    assert not result.failed and result.figure == out / "sweep.png" and result.figure.stat().st_size
    rows = read_csv(out / "sweep.csv")
    assert [(r["point"], r["seed"], r["agent.threshold"]) for r in rows] == [
        (f"p00{i}-s{seed}", str(seed), value) for i, value in enumerate(("0.3", "0.5", "0.7"))
        for seed in range(3)]
    for r in rows:
        summary = json.loads((out / "runs" / r["point"] / "summary.json").read_text())
        assert summary["threshold"] == float(r["agent.threshold"])
        for key, value in metrics(summary).items():
            assert (r[key] == "") if value is None else math.isclose(float(r[key]), value)
    assert {"rl.early_return", "rlc.right.open.present", "rlc.right.all",
            "rlc.pairs_until_right"} <= set(rows[0])


def test_one_bank_per_distinct_pretraining_config(finished):
    _path, out, _ = finished
    # the threshold is not part of pre-training: one bank per seed
    assert len(list((out / "banks").glob("*.bank.npz"))) == 3
    plan_ = json.loads((out / "sweep.json").read_text())["points"]
    assert plan_[0]["bank"] == plan_[3]["bank"] == plan_[6]["bank"] != plan_[1]["bank"]


def test_aggregate_is_the_mean_over_seeds_with_an_interval(finished):
    _path, out, _ = finished
    rows = read_csv(out / "sweep.csv")
    agg = read_csv(out / "sweep-aggregate.csv")
    assert [a["point"] for a in agg] == ["p000", "p001", "p002"]
    for a in agg:
        mine = [float(r["rlc.return"]) for r in rows if r["point"].startswith(a["point"])]
        assert a["runs"] == "3"
        assert math.isclose(float(a["rlc.return.mean"]), np.mean(mine))
        assert float(a["rlc.return.low"]) <= float(a["rlc.return.mean"]) <= \
            float(a["rlc.return.high"])


def test_a_point_run_is_the_same_as_capframe_run(finished, tmp_path):
    path, out, _ = finished
    res = subprocess.run([sys.executable, "-m", "capframe.cli", "run", str(path.parent /
                          "base.toml"), "--out", str(tmp_path / "one"), "--no-plots",
                          "--set", "agent.threshold=0.7", "--set", "seed=1"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    for name in ("returns.csv", "estimates.csv"):  # p002: threshold 0.7; seed 1
        assert (tmp_path / "one" / name).read_bytes() == \
            (out / "runs" / "p002-s1" / name).read_bytes(), name
    # the same resolved config (the returns of this small config do not depend on the
    # threshold, so the files alone could not tell the points apart)
    def resolved(run):
        return json.loads((run / "manifest.json").read_text())["resolved"]

    assert resolved(tmp_path / "one") == resolved(out / "runs" / "p002-s1")
    assert resolved(tmp_path / "one") != resolved(out / "runs" / "p000-s1")


def test_resume_finishes_and_gives_the_same_table(finished, tmp_path):
    import shutil

    path, out, _ = finished
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    shutil.rmtree(copy / "runs" / "p001-s0")
    (copy / "sweep.csv").unlink()
    result = run_sweep(path, copy, workers=1, resume=True, plots=False)
    assert not result.failed
    assert (copy / "sweep.csv").read_bytes() == (out / "sweep.csv").read_bytes()


def test_resume_refuses_another_sweep_and_start_refuses_a_used_folder(finished, tmp_path):
    path, out, _ = finished
    with pytest.raises(ConfigError, match="holds this sweep already; add --resume"):
        run_sweep(path, out)
    other = sweep_file(tmp_path, GRID.replace("0.7", "0.6"))
    with pytest.raises(ConfigError, match="holds another sweep .*choose another --out"):
        run_sweep(other, out)
    with pytest.raises(ConfigError, match="holds another sweep"):
        run_sweep(other, out, resume=True)
    with pytest.raises(ConfigError, match="no sweep to resume"):
        run_sweep(other, tmp_path / "empty", resume=True)
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="is not empty"):
        run_sweep(other, tmp_path / "used")
    assert (tmp_path / "used" / "notes.txt").read_text() == "mine"


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return out


def test_a_killed_local_worker_is_run_again_and_the_table_is_the_same(finished, tmp_path):
    import os
    import signal
    import time

    path, out, _ = finished
    target = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "capframe.cli", "sweep", str(path),
                             "--out", str(target), "--workers", "2", "--no-plots"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    killed = None
    deadline = time.monotonic() + 240
    while killed is None and proc.poll() is None and time.monotonic() < deadline:
        kids = _children(proc.pid)
        if (target / "runs").is_dir() and kids:  # the points' pool is running
            os.kill(kids[0], signal.SIGKILL)
            killed = kids[0]
        time.sleep(0.05)
    _stdout, stderr = proc.communicate(timeout=300)
    assert killed is not None, "the sweep ended before a worker could be killed"
    assert proc.returncode == 0, stderr
    assert (target / "sweep.csv").read_bytes() == (out / "sweep.csv").read_bytes()


def test_a_point_that_fails_is_recorded_and_the_others_complete(tmp_path):
    path = sweep_file(tmp_path, '[grid]\n"agent.threshold" = [0.5, 1.5]\n')
    res = cli(path, "--out", tmp_path / "out", "--workers", "1", "--no-plots")
    assert res.returncode == 1, res.stderr
    assert "1 point(s) failed" in res.stderr and "p001 (agent.threshold=1.5)" in res.stderr
    rows = read_csv(tmp_path / "out" / "sweep.csv")
    assert [r["status"] for r in rows] == ["ok", "failed"]
    assert "threshold must lie in [0, 1]" in rows[1]["error"] and rows[1]["rl.return"] == ""
    assert rows[0]["rl.return"] != ""


def test_a_bank_that_fails_fails_its_points_alone(tmp_path, monkeypatch):
    from capframe.sweep import execute

    real = execute.bank_job

    def bank_job(cfg, workers=1):
        if cfg.seed == 1:
            raise RuntimeError("the simulator crashed")
        return real(cfg, workers)

    monkeypatch.setattr(execute, "bank_job", bank_job)
    small = 'seeds = [0, 1]\n[grid]\n"agent.threshold" = [0.3, 0.7]\n'
    result = run_sweep(sweep_file(tmp_path, small), tmp_path / "out", workers=1, plots=False)
    rows = read_csv(tmp_path / "out" / "sweep.csv")
    assert [r["status"] for r in rows] == ["ok", "failed"] * 2
    assert "pre-training its bank failed: RuntimeError: the simulator crashed" in rows[1]["error"]
    assert len(result.failed) == 2


# -- the bootstrap and progress --------------------------------------------------------------


def test_stratified_bootstrap_interval():
    a, b = np.array([1.0, 2.0, 3.0]), np.array([10.0, 11.0])
    mean, low, high = bootstrap([a, b])
    assert mean == pytest.approx(27 / 5) and low < mean < high
    assert bootstrap([a, b]) == (mean, low, high)  # its own seed: the same every time
    # strata keep their sizes: no resample mixes them, so the spread is small
    assert high - low < 3.0
    assert math.isnan(bootstrap([np.array([4.0])])[1])
    assert all(math.isnan(v) for v in bootstrap([]))


def test_plain_progress_prints_the_first_job_and_then_at_most_every_interval():
    lines, now = [], [0.0]
    p = Plain(write=lines.append, interval=5.0, clock=lambda: now[0])
    p.phase("online", 10)
    for t in (1.0, 2.0, 3.0, 7.0, 8.0, 13.0, 14.0, 15.0, 16.0, 17.0):
        now[0] = t
        p.advance()
    assert lines == ["  online: 1/10 done (1 s, about 9 s left)",
                     "  online: 4/10 done (7 s, about 10 s left)",
                     "  online: 6/10 done (13 s, about 9 s left)",
                     "  online: 10/10 done (17 s)"]


def test_make_progress_picks_by_terminal_and_quiet():
    assert isinstance(make_progress(stream=io.StringIO()), Plain)
    quiet = make_progress(quiet=True, stream=io.StringIO())
    assert type(quiet) is Quiet
    lines = []
    q = Quiet(lines.append)
    q.phase("online", 3)
    q.advance()
    q.log("a message")
    assert lines == ["a message"]  # quiet drops progress, never messages
