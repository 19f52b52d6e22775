"""The Ray executor of ``capframe sweep --executor ray``: each bank and each chunk of a
point's trials is a Ray task; a chunk's task waits for its bank's (Ray passes the bank's
bytes through its object store, pre-trained once and shared by every point that uses it),
runs the trials in a temporary folder on whichever node it lands, and sends their parts
back as bytes, so the nodes need no shared file system. The sweep's process assembles
each point (:class:`capframe.sweep.chunks.Driver`). A task whose worker process dies is run again by Ray
(up to :data:`capframe.sweep.execute.MAX_ATTEMPTS` attempts); a run is deterministic, so its
result is the same."""

from __future__ import annotations

import socket
import tempfile
from pathlib import Path

from capframe.errors import ConfigError
from capframe.sweep.execute import MAX_ATTEMPTS, bank_job, save_bank
from capframe.sweep.plan import PointPlan, bank_path, banks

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


def _chunk_task(cfg, bank_files: dict[str, bytes], trials):
    from capframe.sweep.chunks import chunk_job

    with tempfile.TemporaryDirectory(prefix="capframe-bank-") as d:
        for name, data in bank_files.items():
            (Path(d) / name).write_bytes(data)
        return chunk_job(cfg, str(Path(d) / "bank.npz"), trials)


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
    from capframe.sweep.chunks import Driver

    opts = {"num_cpus": 1, "max_retries": MAX_ATTEMPTS - 1}
    bank_task = ray.remote(**opts)(_bank_task)
    chunk_task = ray.remote(**opts)(_chunk_task)
    cpus = int(ray.cluster_resources().get("CPU", 1))
    refs, pending = {}, {}
    for key, cfg in banks(plans).items():
        if bank_path(out, key).is_file():
            refs[key] = ray.put(_bank_files(bank_path(out, key)))
        else:
            refs[key] = bank_task.remote(cfg)
            pending[refs[key]] = ("bank", key)
    driver = Driver(out, plans, cpus)
    progress.phase("trials", len(driver.chunks))
    for p in driver.ready:
        progress.log(driver.assemble(p))
    own = {}
    for p, trials in driver.chunks:
        if p.bank_key:
            bank = refs[p.bank_key]
        else:  # the point's own pretrain.bank, read here once and shipped
            bank = own.setdefault(p.point.name, ray.put(_bank_files(Path(p.cfg.pretrain.bank))))
        pending[chunk_task.remote(p.cfg, bank, trials)] = ("chunk", p)
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        kind, what = pending.pop(ready[0])
        try:
            value = ray.get(ready[0])
        except ray.exceptions.RayError as exc:
            if kind == "bank":
                continue  # its chunks fail with it, each saying why
            value = ("failed", f"Ray: {type(exc).__name__}: {str(exc).splitlines()[0]}")
        if kind == "bank":
            save_bank(out, what, value)
            continue
        if what.bank_key and not bank_path(out, what.bank_key).is_file():
            save_bank(out, what.bank_key, ray.get(refs[what.bank_key]))  # to assemble
        progress.advance(note=driver.finish(what, *value))
    return driver.results
