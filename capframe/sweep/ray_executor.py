"""The Ray executor of ``capframe sweep --executor ray``: each bank and each chunk of a
point's trials is a Ray task; a chunk's task waits for its bank's (Ray passes the bank's
bytes through its object store, pre-trained once and shared by every point that uses it),
runs the trials in a temporary folder on whichever node it lands, and sends their parts
back as bytes, so the nodes need no shared file system. The sweep's process assembles
each point (:class:`capframe.sweep.chunks.Driver`). A task whose worker process dies is run again by Ray
(up to :data:`capframe.sweep.execute.MAX_ATTEMPTS` attempts); a run is deterministic, so its
result is the same."""

from __future__ import annotations

import signal
import socket
import tempfile
from pathlib import Path

from capframe.errors import ConfigError
from capframe.sweep.execute import MAX_ATTEMPTS, bank_job, bank_usable, save_bank
from capframe.sweep.plan import PointPlan, bank_path, banks

WAIT_S = 0.2
"""How often the sweep looks up from waiting for Ray (a stop by signal is acted on then)."""
CONNECT_TIMEOUT_S = 5.0
"""How long ``--address HOST:PORT`` may take to answer before the sweep gives up."""


def require_ray():
    """The ``ray`` module, or a ConfigError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise ConfigError("--executor ray needs Ray: pip install -c constraints.txt -e "
                          "'.[ray]' (or use the default --executor local)") from None
    return ray


HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])
"""What a gRPC client sends first (the HTTP/2 preface and an empty SETTINGS frame); a Ray
head's GCS port answers with a SETTINGS frame of its own."""


def check_address(address: str) -> None:
    """``auto``, or ``HOST:PORT`` where a Ray head's GCS answers (a gRPC server): refused
    within :data:`CONNECT_TIMEOUT_S` otherwise, before anything is written or started."""
    if address == "auto":
        return
    if "://" in address:
        raise ConfigError(f"--address {address!r}: URLs (ray://, http://) are not taken; "
                          "give HOST:PORT of the Ray head's port (6379 unless ray start "
                          "--head --port says otherwise), or auto")
    host, _, port = address.rpartition(":")
    host = host.strip("[]")  # [::1]:6379
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"--address {address!r}: expected auto or HOST:PORT of a Ray head "
                          "(ray start --head prints it), e.g. 127.0.0.1:6379, a port in "
                          "1..65535")
    try:
        with socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S) as conn:
            conn.settimeout(CONNECT_TIMEOUT_S)
            conn.sendall(HTTP2_PREFACE)
            reply = conn.recv(9)
    except OSError as exc:
        raise ConfigError(f"--address {address}: no Ray head answers there ({exc}); start "
                          "one with ray start --head, or check the host and port") from None
    if len(reply) < 4 or reply[3] != 4:  # not an HTTP/2 SETTINGS frame: not a gRPC server
        raise ConfigError(f"--address {address}: something answers there, but not a Ray "
                          "head (is it the dashboard's port, 8265? the head's port is 6379 "
                          "unless ray start --head --port says otherwise)")


def connect(address: str | None, workers: int):
    """``ray.init``: a local Ray with ``workers`` CPUs (no address), the running cluster
    (``auto``), or the head at ``HOST:PORT`` (checked first, so nothing hangs)."""
    ray = require_ray()
    opts = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    if address is None:
        _init(ray, num_cpus=workers, **opts)
        return ray
    check_address(address)
    try:
        _init(ray, address=address, **{k: v for k, v in opts.items()
                                       if k != "include_dashboard"})
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise ConfigError(f"--address {address}: cannot connect to Ray ({exc})") from None
    return ray


def _init(ray, **kw) -> None:
    """``ray.init``; a stop by signal in the middle of it (Ray's own SIGTERM handler exits
    with the signal's number there) shuts Ray down and is an ordinary
    :class:`capframe.workers.Interrupted`."""
    import os

    from capframe.workers import Interrupted

    # Ray's driver otherwise installs a C++ failure handler for SIGTERM too, which prints a
    # stack dump and aborts (exit 134) instead of the sweep's one line and 143
    os.environ.setdefault("RAY_DISABLE_FAILURE_SIGNAL_HANDLER", "1")
    try:
        ray.init(**kw)
    except SystemExit as exc:
        ray.shutdown()
        raise Interrupted(exc.code if exc.code in (signal.SIGINT, signal.SIGTERM)
                          else signal.SIGTERM) from None
    except BaseException:
        ray.shutdown()
        raise


def _bank_task(cfg):
    return bank_job(cfg)


def _chunk_task(cfg, bank_files: dict[str, bytes], trials, allow_large: bool):
    from capframe.sweep.chunks import chunk_job

    with tempfile.TemporaryDirectory(prefix="capframe-bank-") as d:
        for name, data in bank_files.items():
            (Path(d) / name).write_bytes(data)
        return chunk_job(cfg, str(Path(d) / "bank.npz"), trials, allow_large)


def _bank_files(path: Path) -> dict[str, bytes]:
    """A bank on the driver's disk (a saved one, or a point's own ``pretrain.bank``) as the
    bytes a point task receives."""
    meta = path.with_name(path.name + ".json")
    return {"bank.npz": path.read_bytes(),
            **({"bank.npz.json": meta.read_bytes()} if meta.exists() else {})}


def run_ray(out: Path, plans: list[PointPlan], workers: int, progress, address=None,
            allow_large: bool = False) -> dict:
    """As :func:`capframe.sweep.execute.run_local`, on Ray. SIGINT and SIGTERM are taken
    back from Ray (its driver installs handlers of its own) and acted on between waits,
    never inside one of Ray's calls: :class:`capframe.workers.Interrupted`, Ray shut
    down, what finished kept."""
    from capframe.workers import Interrupted

    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}  # not Ray's
    ray = connect(address, workers)
    got: list[int] = []
    for s in old:
        signal.signal(s, lambda signum, frame: got.append(signum))
    try:
        return _run(ray, out, plans, progress, got, allow_large)
    finally:
        ray.shutdown()
        for s, h in old.items():
            signal.signal(s, h)
        if got:
            raise Interrupted(got[0])


def _run(ray, out: Path, plans: list[PointPlan], progress, stop: list, allow_large: bool
         ) -> dict:
    from capframe.sweep.chunks import Driver

    opts = {"num_cpus": 1, "max_retries": MAX_ATTEMPTS - 1}
    bank_task = ray.remote(**opts)(_bank_task)
    chunk_task = ray.remote(**opts)(_chunk_task)
    cpus = int(ray.cluster_resources().get("CPU", 1))
    refs, pending, failed = {}, {}, {}
    need = {k: c for k, c in banks(plans).items() if not bank_usable(out, k, c, progress.log)}
    if need:
        progress.phase("pre-training", len(need))
    for key in need:
        pending[bank_task.remote(need[key])] = ("bank", key)
    for kind, key, value in _completed(ray, pending, stop):  # every bank, before any chunk
        if isinstance(value, BaseException):
            failed[key] = f"Ray: {type(value).__name__}: {str(value).splitlines()[0]}"
        else:
            save_bank(out, key, value)
        progress.advance()
    for key in banks(plans):
        if key not in failed and not stop:
            refs[key] = ray.put(_bank_files(bank_path(out, key)))
    driver = Driver(out, plans, cpus, failed, allow_large)
    progress.phase("trials", len(driver.chunks))
    for p in driver.ready:
        progress.log(driver.assemble(p))
    own = {}  # a point's own pretrain.bank: read here once per file and shipped
    for p, trials in driver.chunks:
        if p.bank_key:
            bank = refs[p.bank_key]
        else:
            path = Path(p.cfg.pretrain.bank).resolve()
            if path not in own:
                own[path] = ray.put(_bank_files(path))
            bank = own[path]
        pending[chunk_task.remote(p.cfg, bank, trials, allow_large)] = ("chunk", p)
    for kind, what, value in _completed(ray, pending, stop):
        if isinstance(value, BaseException):
            value = ("failed", f"Ray: {type(value).__name__}: {str(value).splitlines()[0]}")
        progress.advance(note=driver.finish(what, *value))
    return driver.results


def _completed(ray, pending: dict, stop: list):
    """``(kind, what, value)`` of each pending task as it finishes (``value``: the
    exception of a task that failed); returns early once ``stop`` holds a signal."""
    while pending and not stop:
        ready, _ = ray.wait(list(pending), num_returns=1, timeout=WAIT_S)
        if not ready:
            continue
        kind, what = pending.pop(ready[0])
        try:
            value = ray.get(ready[0])
        except ray.exceptions.RayError as exc:
            value = exc
        yield kind, what, value
