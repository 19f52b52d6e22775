"""The Ray executor of ``capframe sweep --executor ray``: each bank and each point is a Ray
task; a point's task waits for its bank's (Ray passes the bank's bytes through its object
store, pre-trained once and shared by every point that uses it), runs the point in a
temporary folder on whichever node it lands, and sends the run directory back as bytes, so
the nodes need no shared file system. A task whose worker process dies is run again by Ray
(up to :data:`capframe.sweep.execute.MAX_ATTEMPTS` attempts); a run is deterministic, so its
result is the same."""

from __future__ import annotations

import socket
import tempfile
from pathlib import Path

from capframe.errors import ConfigError
from capframe.sweep.execute import (MAX_ATTEMPTS, bank_job, done_summary, install,
                                    point_job, read_files, save_bank)
from capframe.sweep.plan import PointPlan, bank_path, banks
from capframe.sweep.spec import describe

CONNECT_TIMEOUT_S = 5.0
"""How long ``--address HOST:PORT`` may take to answer before the sweep gives up."""


def _ray():
    try:
        import ray
    except ImportError:
        raise ConfigError("--executor ray needs Ray: pip install -c constraints.txt -e "
                          "'.[ray]' (or use the default --executor local)") from None
    return ray


def _reachable(address: str) -> None:
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(f"--address {address!r}: expected auto or HOST:PORT of a Ray head "
                          "(ray start --head prints it), e.g. 127.0.0.1:6379")
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise ConfigError(f"--address {address}: no Ray head answers there ({exc}); start "
                          "one with ray start --head, or check the host and port") from None


def connect(address: str | None, workers: int):
    """``ray.init``: a local Ray with ``workers`` CPUs (no address), the running cluster
    (``auto``), or the head at ``HOST:PORT`` (checked first, so nothing hangs)."""
    ray = _ray()
    opts = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    if address is None:
        ray.init(num_cpus=workers, **opts)
        return ray
    if address != "auto":
        _reachable(address)
    try:
        ray.init(address=address, **{k: v for k, v in opts.items() if k != "include_dashboard"})
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise ConfigError(f"--address {address}: cannot connect to Ray ({exc})") from None
    return ray


def _bank_task(cfg):
    return bank_job(cfg)


def _point_task(cfg, bank_files: dict[str, bytes]):
    with tempfile.TemporaryDirectory(prefix="capframe-point-") as d:
        bank = None
        for name, data in bank_files.items():
            (Path(d) / name).write_bytes(data)
            bank = bank or str(Path(d) / "bank.npz")
        status, payload = point_job(cfg, bank, str(Path(d) / "run"), resume=False)
        return status, payload, read_files(Path(d) / "run") if status == "ok" else {}


def _bank_files(path: Path) -> dict[str, bytes]:
    """A bank on the driver's disk (a saved one, or a point's own ``pretrain.bank``) as the
    bytes a point task receives."""
    meta = path.with_name(path.name + ".json")
    return {"bank.npz": path.read_bytes(),
            **({"bank.npz.json": meta.read_bytes()} if meta.exists() else {})}


def run_ray(out: Path, plans: list[PointPlan], workers: int, progress, address=None) -> dict:
    """As :func:`capframe.sweep.execute.run_local`, on Ray."""
    ray = connect(address, workers)
    try:
        return _run(ray, out, plans, progress)
    finally:
        ray.shutdown()


def _run(ray, out: Path, plans: list[PointPlan], progress) -> dict:
    opts = {"num_cpus": 1, "max_retries": MAX_ATTEMPTS - 1}
    bank_task = ray.remote(**opts)(_bank_task)
    point_task = ray.remote(**opts)(_point_task)
    results: dict[str, tuple[str, object]] = {}
    pending: dict = {}
    refs = {}
    for key, cfg in banks(plans).items():
        if bank_path(out, key).is_file():
            refs[key] = ray.put(_bank_files(bank_path(out, key)))
        else:
            refs[key] = bank_task.remote(cfg)
            pending[refs[key]] = ("bank", key)
    todo = 0
    for p in plans:
        if p.cfg is None:
            results[p.point.name] = ("failed", p.error)
        elif (s := done_summary(out / "runs" / p.point.name)) is not None:
            results[p.point.name] = ("ok", s)
        else:
            bank = (refs[p.bank_key] if p.bank_key else
                    ray.put(_bank_files(Path(p.cfg.pretrain.bank))))
            pending[point_task.remote(p.cfg, bank)] = ("point", p)
            todo += 1
    progress.phase("points", len(plans), done=len(plans) - todo)
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        kind, what = pending.pop(ready[0])
        try:
            value = ray.get(ready[0])
        except ray.exceptions.RayError as exc:
            if kind == "bank":
                continue  # its points fail with it, each saying why
            value = ("failed", f"Ray: {type(exc).__name__}: {str(exc).splitlines()[0]}", {})
        if kind == "bank":
            save_bank(out, what, value)
            continue
        status, payload, files = value
        if status == "ok":
            install(out / "runs" / what.point.name, files)
        results[what.point.name] = (status, payload)
        progress.advance(note=f"{describe(what.point)}: {status}")
    return results
