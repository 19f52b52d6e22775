"""``capframe sweep --executor ray``: the same sweep.csv as the local executor, on a Ray
started by the sweep and on a head started with ``ray start --head`` (reached through
--address), also when a Ray worker process is killed mid-sweep; an address with nothing
there fails fast. Every Ray here runs on loopback and is stopped by the test."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from capframe.errors import ConfigError
from capframe.sweep import run_sweep

ray = pytest.importorskip("ray")

from test_sweep import GRID, ROOT, cli, sweep_file  # noqa: E402

RAY = str(Path(sys.executable).parent / "ray")


@pytest.fixture(scope="module")
def local(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("local")
    path = sweep_file(tmp, GRID)
    run_sweep(path, tmp / "out", workers=2, plots=False)
    return path, tmp / "out"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def head(tmp_path_factory):
    """A Ray head on loopback with 2 CPUs, started as a user would, stopped at the end."""
    port = _free_port()
    temp = tmp_path_factory.mktemp("ray")
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    start = subprocess.run([RAY, "start", "--head", "--node-ip-address=127.0.0.1",
                            f"--port={port}", "--num-cpus=2", "--include-dashboard=false",
                            f"--temp-dir={temp}", "--disable-usage-stats"],
                           capture_output=True, text=True, timeout=120, env=env, cwd=ROOT)
    assert start.returncode == 0, start.stderr + start.stdout
    try:
        yield f"127.0.0.1:{port}", str(temp)
    finally:
        subprocess.run([RAY, "stop", "--force"], capture_output=True, timeout=120, env=env)


def test_ray_gives_the_local_executors_sweep_csv(local, tmp_path):
    path, local_out = local
    result = run_sweep(path, tmp_path / "ray", executor="ray", workers=2, plots=False)
    assert not result.failed
    assert (tmp_path / "ray" / "sweep.csv").read_bytes() == (local_out / "sweep.csv").read_bytes()
    for bank in (local_out / "banks").iterdir():
        assert (tmp_path / "ray" / "banks" / bank.name).read_bytes() == bank.read_bytes()
    for run in ("p000-s0", "p001-s1"):
        for name in ("returns.csv", "estimates.csv", "summary.json"):
            mine = (tmp_path / "ray" / "runs" / run / name).read_bytes()
            theirs = (local_out / "runs" / run / name).read_bytes()
            if name == "summary.json":  # its wall times differ
                import json

                mine, theirs = (json.loads(x) for x in (mine, theirs))
                mine.pop("wall_time_s"), theirs.pop("wall_time_s")
            assert mine == theirs, (run, name)


def _processes():
    """``(pid, ppid, cmdline)`` of every process."""
    for pid in os.listdir("/proc"):
        if pid.isdigit():
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
                ppid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            yield int(pid), ppid, cmd


def _kill_one_point_task(stop: threading.Event, killed: list, temp: str) -> None:
    """SIGKILL the first worker of the head under ``temp`` (its raylet's child) seen
    running a chunk of trials (its title: ray::_chunk_task); never another Ray's."""
    while not stop.is_set() and not killed:
        procs = list(_processes())
        raylets = {pid for pid, _, cmd in procs if b"raylet" in cmd.split(b"\0")[0]
                   and temp.encode() in cmd}
        for pid, ppid, cmd in procs:
            if ppid in raylets and cmd.startswith(b"ray::_chunk_task"):
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                return
        time.sleep(0.05)


def test_a_head_reached_through_address_survives_a_killed_worker(local, head, tmp_path):
    path, local_out = local
    stop, killed = threading.Event(), []
    address, temp = head
    killer = threading.Thread(target=_kill_one_point_task, args=(stop, killed, temp),
                              daemon=True)
    killer.start()
    try:
        res = cli(path, "--out", tmp_path / "out", "--executor", "ray", "--address", address,
                  "--no-plots")
    finally:
        stop.set()
        killer.join(5)
    assert res.returncode == 0, res.stderr
    assert killed, "no chunk task was seen running, so none was killed"
    assert (tmp_path / "out" / "sweep.csv").read_bytes() == (local_out / "sweep.csv").read_bytes()


def test_an_address_with_nothing_there_fails_fast(tmp_path, local):
    """Refused before anything is written or started (a hang fails on the subprocess's
    timeout, a guard, not a measurement): nothing listening, and a port that answers but
    is not a Ray head (an HTTP server: ray.init used to wait on it for minutes)."""
    path, _ = local
    res = cli(path, "--out", tmp_path / "a", "--executor", "ray", "--address",
              f"127.0.0.1:{_free_port()}", timeout=120)
    assert res.returncode == 2 and "no Ray head answers there" in res.stderr, res.stderr
    assert not (tmp_path / "a").exists()
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()

    def answer():
        conn, _ = server.accept()
        with conn:
            conn.recv(64)
            conn.sendall(b"HTTP/1.0 400 Bad Request\r\n\r\n")

    threading.Thread(target=answer, daemon=True).start()
    try:
        res = cli(path, "--out", tmp_path / "b", "--executor", "ray", "--address",
                  f"127.0.0.1:{server.getsockname()[1]}", timeout=120)
    finally:
        server.close()
    assert res.returncode == 2 and "something answers there, but not a Ray head" in \
        res.stderr, res.stderr
    assert not (tmp_path / "b").exists()
    with pytest.raises(ConfigError, match="expected auto or HOST:PORT"):
        run_sweep(path, tmp_path / "b", executor="ray", address="nowhere")
    with pytest.raises(ConfigError, match="needs --executor ray"):
        run_sweep(path, tmp_path / "c", address="127.0.0.1:6379")


def test_a_signal_stops_a_ray_sweep_in_one_line_and_resume_finishes_it(local, tmp_path):
    path, local_out = local
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "capframe.cli", "sweep", str(path),
                             "--out", str(out), "--executor", "ray", "--workers", "2",
                             "--no-plots"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (out / "sweep.json").is_file() and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(3)  # Ray starting or started (a stop in either is clean)
    proc.send_signal(signal.SIGTERM)
    _stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 143, stderr
    assert "Traceback" not in stderr and "SIGTERM received" not in stderr, stderr
    assert stderr.strip().splitlines()[-1].startswith("error: interrupted by SIGTERM"), stderr
    res = cli(path, "--out", out, "--resume", "--no-plots")
    assert res.returncode == 0, res.stderr
    assert (out / "sweep.csv").read_bytes() == (local_out / "sweep.csv").read_bytes()
