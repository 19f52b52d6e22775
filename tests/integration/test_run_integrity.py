"""Nothing lost, nothing faked: parts that verify themselves on --resume, a locked output
folder, the user's files never overwritten, clean shutdown on SIGTERM, and bad command
lines answered with a message (exit 2), never a traceback.

Each test here failed on the release before this one (the defect it names)."""

from __future__ import annotations

import csv
import importlib.util
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from capframe.cli import main
from capframe.config import load_config
from capframe.errors import ConfigError
from capframe.experiment import run_experiment
from capframe.rundir import RunDir

REPO = Path(__file__).resolve().parents[2]
TRIALS = 2
CONFIG = f"""\
seed = {{seed}}
[experiment]
trials = {TRIALS}
episodes = 25
workers = 1
early_episodes = 10
[task]
name = "navigation"
[pretrain]
episodes = 150
"""


def write_config(folder: Path, seed: int = 4, extra: str = "") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"c{seed}.toml"
    path.write_text(CONFIG.format(seed=seed) + extra)
    return path


def run(config: Path, out: Path, **kw):
    logs: list[str] = []
    kw.setdefault("plots", False)
    kw.setdefault("workers", 1)
    run_experiment(load_config(config), out, log=logs.append, **kw)
    return logs


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    root = tmp_path_factory.mktemp("whole")
    config = write_config(root)
    out = root / "out"
    run(config, out)
    return config, out


def _copy(out: Path, to: Path) -> Path:
    shutil.copytree(out, to)
    return to


def _part(work: Path, name: str = "trial0001_c00002") -> Path:
    return work / "parts" / name


def _resume_heals(whole, work: Path, why: str) -> None:
    """--resume re-runs the damaged part, says why, and ends with the uninterrupted run's
    bytes."""
    config, out = whole
    logs = run(config, work, resume=True)
    assert any("re-running trial" in line and why in line for line in logs), logs
    for name in ("returns.csv", "estimates.csv"):
        assert (work / name).read_bytes() == (out / name).read_bytes(), name


# -- parts that verify themselves ------------------------------------------------------------


def test_truncated_part_is_rerun_and_never_shrinks_the_results(whole, tmp_path):
    work = _copy(whole[1], tmp_path / "w")
    ret = _part(work).with_suffix(".returns.csv")
    data = ret.read_bytes()
    ret.write_bytes(data[: len(data) * 2 // 3])
    _resume_heals(whole, work, "checksum")


def test_part_of_another_seed_is_rerun(whole, tmp_path):
    other = tmp_path / "other"
    run(write_config(tmp_path, seed=9), other)
    work = _copy(whole[1], tmp_path / "w")
    for f in _part(other).parent.glob("trial0001_c00002.*"):
        shutil.copy(f, work / "parts" / f.name)
    _resume_heals(whole, work, "seed")


@pytest.mark.parametrize("edit", ["value", "nan"])
def test_edited_part_is_rerun(whole, tmp_path, edit):
    work = _copy(whole[1], tmp_path / "w")
    ret = _part(work).with_suffix(".returns.csv")
    rows = list(csv.reader(ret.open()))
    rows[3][4] = "1e9" if edit == "value" else "nan"
    with ret.open("w", newline="") as f:
        csv.writer(f, lineterminator="\n").writerows(rows)
    _resume_heals(whole, work, "checksum")


def test_renamed_part_is_rerun(whole, tmp_path):
    work = _copy(whole[1], tmp_path / "w")
    src, dst = _part(work, "trial0000_c00001"), _part(work, "trial0001_c00002")
    for suffix in (".returns.csv", ".estimates.csv", ".part.json"):
        shutil.copy(src.with_suffix(suffix), dst.with_suffix(suffix))
    _resume_heals(whole, work, "trial")


def test_deleted_estimates_part_heals(whole, tmp_path):
    work = _copy(whole[1], tmp_path / "w")
    _part(work).with_suffix(".estimates.csv").unlink()
    _resume_heals(whole, work, "missing")


def test_a_key_set_to_its_default_is_the_same_config(whole, tmp_path):
    config, out = whole
    work = _copy(out, tmp_path / "w")
    same = write_config(tmp_path / "same", extra="[agent]\nthreshold = 0.5\n")
    logs = run(same, work, resume=True)
    assert any("running 0 of 8 jobs" in line for line in logs)
    assert (work / "returns.csv").read_bytes() == (out / "returns.csv").read_bytes()


# -- the output folder -----------------------------------------------------------------------


def test_a_second_run_into_a_held_folder_is_refused_naming_the_holder(whole, tmp_path):
    out = tmp_path / "held"
    with RunDir(out):
        with pytest.raises(ConfigError, match=rf"pid {os.getpid()}\b"):
            run(whole[0], out)
    assert not (out / "returns.csv").exists()


def test_two_concurrent_cli_runs_the_second_is_refused(whole, tmp_path):
    out = tmp_path / "both"
    cmd = [sys.executable, "-m", "capframe.cli", "run", str(whole[0]), "--out", str(out),
           "--no-plots"]
    first = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    lock = out / ".capframe.lock"
    for _ in range(600):
        if lock.exists() and lock.read_text().strip() == str(first.pid):
            break
        time.sleep(0.05)
    second = subprocess.run([*cmd[:-1], "--set", "seed=1", "--no-plots"], cwd=REPO,
                            capture_output=True, text=True, timeout=120)
    assert first.wait(timeout=300) == 0
    assert second.returncode == 2, second.stderr
    assert f"pid {first.pid}" in second.stderr and "Traceback" not in second.stderr
    assert (out / "returns.csv").read_bytes() == (whole[1] / "returns.csv").read_bytes()


@pytest.mark.parametrize("name", ["returns.csv", "summary.json", "notes.txt"])
def test_a_folder_with_the_users_files_is_refused_without_force(whole, tmp_path, name):
    out = tmp_path / "mine"
    out.mkdir()
    (out / name).write_text("the user's own file\n")
    with pytest.raises(ConfigError, match=rf"capframe did not write \({name}\)"):
        run(whole[0], out)
    assert (out / name).read_text() == "the user's own file\n"
    assert sorted(p.name for p in out.iterdir()) == [name]  # the folder as it was
    run(whole[0], out, force=True)
    assert (out / "returns.csv").read_bytes() == (whole[1] / "returns.csv").read_bytes()


# -- clean shutdown --------------------------------------------------------------------------


@pytest.mark.skipif(importlib.util.find_spec("numba") is None, reason="numba is not installed")
def test_sigterm_stops_a_compiled_lock_step_run_cleanly(tmp_path):
    """The compiled engine runs on threads inside the run's process: a SIGTERM still ends
    it at once with one line, and what it leaves is resumable (no part half written)."""
    config = write_config(tmp_path, extra="")
    config.write_text(config.read_text().replace("trials = 2", "trials = 40").replace(
        "episodes = 25", "episodes = 400").replace("workers = 1", "workers = 2\nengine = "
                                                    "\"lockstep\""))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "capframe.cli", "run", str(config),
                             "--out", str(out), "--no-plots"], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    head = []  # until the run has started its trials ("running N of N jobs", after the
    for line in proc.stderr:  # bank and the run folder's start; however loaded the machine)
        head.append(line)
        if line.startswith("running "):
            break
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    _, rest = proc.communicate(timeout=60)
    err = "".join(head) + rest
    assert proc.returncode == 128 + signal.SIGTERM, err
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "--resume" in lines[0] and "Traceback" not in err, err
    assert not list((out / "parts").glob(".*.tmp")) if (out / "parts").is_dir() else True



def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True)
    return [int(p) for p in out.stdout.split()]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead: only its parent has not reaped it yet
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_no_worker_outlives_its_parent(tmp_path, sig):
    config = write_config(tmp_path, extra="")
    text = config.read_text().replace("trials = 2", "trials = 10").replace(
        "workers = 1", "workers = 2\nengine = \"loop\"")  # the loop engine's pool
    config.write_text(text)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "capframe.cli", "run", str(config),
                             "--out", str(out), "--no-plots"], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    workers: list[int] = []
    for _ in range(2400):  # until the online pool runs and a part is on disk
        if list((out / "parts").glob("*.part.json")) if (out / "parts").is_dir() else []:
            workers = _children(proc.pid)
            if len(workers) >= 2:
                break
        time.sleep(0.05)
    assert len(workers) >= 2, "the run never started its workers"
    os.kill(proc.pid, sig)  # the parent alone
    _, err = proc.communicate(timeout=60)
    if sig == signal.SIGTERM:
        assert proc.returncode == 128 + signal.SIGTERM
        lines = [line for line in err.splitlines() if line.startswith("error:")]
        assert len(lines) == 1 and "SIGTERM" in lines[0] and "--resume" in lines[0], err
        assert "Traceback" not in err
    deadline = time.monotonic() + 10
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [w for w in workers if _alive(w)], "workers outlived the parent"
    # only complete parts: every CSV has its manifest, and --resume trusts each one
    parts = out / "parts"
    done = list(parts.glob("*.part.json"))
    assert done
    logs = run(config, out, resume=True, workers=2)
    assert not any("re-running" in line for line in logs), logs
    assert not list(parts.glob(".*.tmp"))  # a write cut short leaves nothing behind
    assert any(f"running {40 - len(done)} of 40 jobs" in line for line in logs), logs


# -- command lines that get a message, not a traceback ---------------------------------------


def _cli(*args):
    return CliRunner().invoke(main, list(args))


def _refused(result, *needles):
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    assert not isinstance(result.exception, Exception) or isinstance(result.exception,
                                                                     SystemExit)
    for n in needles:
        assert n in result.output, result.output


def test_negative_workers_is_refused(whole, tmp_path):
    _refused(_cli("run", str(whole[0]), "--out", str(tmp_path / "o"), "--workers", "-1"),
             "-1")


def test_binary_config(tmp_path):
    bad = tmp_path / "bin.toml"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe" * 10)
    _refused(_cli("run", str(bad), "--out", str(tmp_path / "o")), "not a text file")


def test_huge_config_is_refused_at_once(tmp_path, monkeypatch):
    import capframe.config

    def never(text):
        raise AssertionError("a config over the size limit was parsed")

    big = tmp_path / "big.toml"
    big.write_text("".join(f"key{i} = {i}\n" for i in range(200_000)))
    monkeypatch.setattr(capframe.config.tomllib, "loads", never)  # refused unread
    result = _cli("run", str(big), "--out", str(tmp_path / "o"))
    _refused(result, "bytes")
    assert len(result.output) < 2000


def test_many_problems_are_capped(tmp_path):
    cfg = tmp_path / "many.toml"
    cfg.write_text("[task]\nname = \"navigation\"\n[agent]\n"
                   + "".join(f"nokey{i} = 1\n" for i in range(300)))
    result = _cli("run", str(cfg), "--out", str(tmp_path / "o"))
    _refused(result, "300 problems", "and 250 more")
    assert result.output.count("unknown key") == 50


def test_non_ascii_digit_index_in_set(whole, tmp_path):
    _refused(_cli("run", str(whole[0]), "--out", str(tmp_path / "o"),
                  "--set", "evidence.\u00b2.temperature=3"), "index it")


def test_inline_table_in_set_keeps_the_other_keys(tmp_path):
    cfg = write_config(tmp_path, extra="[agent]\nepsilon = 0.2\n")
    merged = load_config(cfg, overrides={"agent": {"threshold": 0.3}})
    assert merged.agent.threshold == 0.3 and merged.agent.epsilon == 0.2


@pytest.mark.parametrize("content", [b"{not json", b'"a string"', b'{"config": 3}',
                                     b'{"config": {"task": {"name": "nope"}}}'])
def test_plot_on_a_bad_manifest(tmp_path, content):
    out = tmp_path / "run"
    out.mkdir()
    (out / "manifest.json").write_bytes(content)
    _refused(_cli("plot", str(out)), "error:")


@pytest.mark.parametrize("kind", ["file-parent", "too-long"])
def test_unwritable_out_fails_before_pretraining(whole, tmp_path, kind):
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    out = blocker / "run" if kind == "file-parent" else tmp_path / ("x" * 300)
    result = _cli("run", str(whole[0]), "--out", str(out))
    _refused(result, "cannot write there")
    assert "pre-trained" not in result.output


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere")
def test_read_only_out_fails_before_pretraining(whole, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        _refused(_cli("run", str(whole[0]), "--out", str(ro / "run")), "permission denied")
    finally:
        ro.chmod(0o700)


def test_unwritable_pretrain_out_fails_before_pretraining(whole, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    result = _cli("pretrain", str(whole[0]), "--out", str(blocker / "bank.npz"))
    _refused(result, "cannot write there")
    assert "saved" not in result.output


def test_a_run_too_large_for_the_machine_is_refused_before_pretraining(whole, tmp_path):
    result = _cli("run", str(whole[0]), "--out", str(tmp_path / "o"),
                  "--set", "experiment.trials=1000000000000")
    _refused(result, "too large", "--allow-large", "agent-episodes")
    assert "pre-trained" not in result.output and "this run:" not in result.output
    assert not (tmp_path / "o").exists()  # refused before the folder is touched


def test_a_run_killed_after_pretraining_can_start_again_without_force(whole, tmp_path):
    """What a run killed between saving its bank and starting leaves (its bank, the lock,
    a temporary file) is capframe's own: the same command starts again."""
    out = tmp_path / "again"
    out.mkdir()
    for name in ("bank.npz", "bank.npz.json"):
        shutil.copy(whole[1] / name, out / name)
    (out / ".capframe.lock").write_text("12345\n")
    (out / ".returns.csv.0123456789ab.tmp").write_text("half")
    run(whole[0], out)
    assert (out / "returns.csv").read_bytes() == (whole[1] / "returns.csv").read_bytes()
    assert not (out / ".returns.csv.0123456789ab.tmp").exists()


def test_a_full_disk_is_named_before_pretraining(whole, tmp_path, monkeypatch):
    import collections

    import capframe.rundir as rundir

    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(rundir.shutil, "disk_usage", lambda path: usage(10**9, 10**9, 4096))
    out = tmp_path / "full"
    with pytest.raises(ConfigError, match="MiB free, the run needs about"):
        run(whole[0], out)
    assert not (out / "bank.npz").exists()


def test_a_lock_that_is_a_symlink_is_refused_and_its_target_untouched(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious data\n")
    out = tmp_path / "out"
    out.mkdir()
    (out / ".capframe.lock").symlink_to(victim)
    with pytest.raises(ConfigError, match="symbolic link"):
        RunDir(out).open()
    assert victim.read_text() == "precious data\n"


def test_the_users_tmp_files_and_link_loops_are_foreign(whole, tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / ".notes.tmp").write_text("the user's\n")
    (out / "loop").symlink_to(out / "loop")
    with pytest.raises(ConfigError, match=r"did not write \(\.notes\.tmp, loop\)"):
        run(whole[0], out)
    run(whole[0], out, force=True)
    assert (out / ".notes.tmp").read_text() == "the user's\n"


def test_workers_under_forkserver_do_not_take_the_forkserver_for_a_dead_parent():
    """Python 3.14 starts workers through a forkserver on Linux: a worker's parent is the
    forkserver, which is alive while the run is."""
    import multiprocessing

    from capframe.workers import Pool

    with Pool(2, mp_context=multiprocessing.get_context("forkserver")) as pool:
        assert list(pool.map(abs, [-1, -2, -3])) == [1, 2, 3]
