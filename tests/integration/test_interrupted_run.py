"""A run killed in the middle keeps its finished trials, and --resume finishes it with the
same result as an uninterrupted run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CONFIG = """
seed = 11
[experiment]
trials = 6
episodes = 150
workers = 1
[task]
name = "navigation"
[pretrain]
episodes = 300
"""


def _run(args, **kw):
    return subprocess.Popen([sys.executable, "-m", "capframe.cli", "run", *args],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, **kw)


def test_kill_then_resume_equals_an_uninterrupted_run(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text(CONFIG)
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert _run([str(cfg), "--out", str(whole), "--no-plots"]).wait(timeout=300) == 0

    proc = _run([str(cfg), "--out", str(cut), "--no-plots"])
    parts = cut / "parts"
    for _ in range(4800):  # poll (at most ~4 minutes) until a few trials are on disk
        done = list(parts.glob("*.part.json")) if parts.exists() else []
        if len(done) >= 3:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    # a trial is finished once its manifest is written (after both CSVs); the kill may land
    # between a trial's two CSVs, and that trial is simply not finished
    finished = sorted(p.name for p in parts.glob("*.part.json"))
    assert 3 <= len(finished) < 24, finished  # killed in the middle
    # every finished part is whole: both CSVs exist and parse to the end
    for manifest in parts.glob("*.part.json"):
        stem = manifest.name[: -len(".part.json")]
        ret, est = parts / f"{stem}.returns.csv", parts / f"{stem}.estimates.csv"
        assert ret.is_file() and est.is_file(), stem
        assert ret.read_text().endswith("\n") and est.read_text().endswith("\n")
    assert not (cut / "returns.csv").exists()  # no merged output from a half run

    resumed = _run([str(cfg), "--out", str(cut), "--no-plots", "--resume"])
    _, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, err.decode()
    assert f"running {24 - len(finished)} of 24 jobs" in err.decode()  # finished ones kept
    for name in ("returns.csv", "estimates.csv"):
        assert (cut / name).read_bytes() == (whole / name).read_bytes(), name
