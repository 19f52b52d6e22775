"""Running a sweep: its folder, the jobs (a bank pre-trained, a point run), and the local
process-pool executor. The Ray executor is :mod:`capframe.sweep.ray_executor`.

Layout of ``DIR``::

    sweep.json            the plan: the sweep's digest, its keys and points (--resume
                          compares the digest)
    banks/KEY.bank.npz    one bank per distinct pre-training config, shared by its points
    runs/NAME/            one ordinary run directory per point and seed (resumable)
    sweep.csv             a row per point and seed; sweep-aggregate.csv, sweep.png
"""

from __future__ import annotations

import json
import tempfile
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from capframe.checkpoint import atomic_write_bytes
from capframe.errors import CapframeError, ConfigError
from capframe.sweep.plan import PointPlan, bank_path, banks
from capframe.sweep.spec import Sweep

SWEEP_FORMAT = "capframe-sweep/1"
MAX_ATTEMPTS = 3
"""A job whose worker process dies is run again, up to this many attempts in all."""


# -- the folder ------------------------------------------------------------------------------


def open_sweep_dir(out: Path, sweep: Sweep, plans: list[PointPlan], resume: bool) -> None:
    """Refuse a folder holding something else, or (``--resume``) another sweep; write
    ``sweep.json``. The caller holds the folder's lock."""
    state = out / "sweep.json"
    digest = sweep.digest()
    if resume:
        if not state.is_file():
            raise ConfigError(f"--out {out}: holds no sweep.json, so there is no sweep to "
                              "resume there; drop --resume to start one")
        try:
            saved = json.loads(state.read_bytes()).get("sweep_sha256")
        except (OSError, ValueError, AttributeError) as exc:
            raise ConfigError(f"{state}: unreadable ({exc}); start the sweep in a new "
                              "--out") from None
        if saved != digest:
            raise ConfigError(f"--out {out}: holds another sweep (the sweep file, its base "
                              f"config or its points changed since: saved {str(saved)[:12]}, "
                              f"now {digest[:12]}); start it in a new --out")
        return
    others = [p.name for p in out.iterdir() if p.name != ".capframe.lock"]
    if "sweep.json" in others:
        try:
            same = json.loads(state.read_bytes()).get("sweep_sha256") == digest
        except (OSError, ValueError, AttributeError):
            same = False
        raise ConfigError(f"--out {out}: holds this sweep already; add --resume to finish "
                          "it, or choose another --out" if same else
                          f"--out {out}: holds another sweep (another sweep file, base "
                          "config or points); choose another --out")
    if others:
        raise ConfigError(f"--out {out}: is not empty ({', '.join(sorted(others)[:5])}); a "
                          "sweep starts in an empty or new folder")
    record = {"format": SWEEP_FORMAT, "sweep_sha256": digest, "sweep_file": sweep.source,
              "base": str(sweep.base), "keys": list(sweep.keys),
              "points": [{"name": p.point.name, "seed": p.point.seed,
                          "overrides": p.point.overrides, "bank": p.bank_key,
                          "error": p.error} for p in plans]}
    atomic_write_bytes(state, json.dumps(record, indent=2, default=str).encode())


def read_files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != ".capframe.lock"}


# -- the jobs (top-level functions: worker processes and Ray tasks receive them) ---------------


def bank_job(cfg, workers: int = 1) -> dict[str, bytes]:
    """Pre-train ``cfg``'s bank: its files (``bank.npz`` and ``bank.npz.json``) as bytes."""
    from capframe.experiment import pretrain

    with tempfile.TemporaryDirectory(prefix="capframe-bank-") as d:
        pretrain(cfg, workers).save(Path(d) / "bank.npz")
        return read_files(Path(d))


def point_job(cfg, bank_file: str | None, out: str, resume: bool, allow_large: bool = False
              ) -> tuple[str, object]:
    """Run one point into ``out``: ``("ok", summary)`` or ``("failed", message)``."""
    from capframe.experiment import run_experiment

    try:
        summary = run_experiment(cfg, out, workers=1, resume=resume, bank_path=bank_file,
                                 plots=False, allow_large=allow_large, log=lambda m: None)
    except Exception as exc:  # noqa: BLE001  (a plugin's failure fails its point alone)
        return "failed", failure_message(exc)
    return "ok", summary


def failure_message(exc: Exception) -> str:
    """What a failed job says in sweep.csv: capframe's own message, or the exception."""
    return str(exc) if isinstance(exc, CapframeError) else f"{type(exc).__name__}: {exc}"


def done_summary(run: Path) -> dict | None:
    """The summary of a point finished before (``--resume``), or None."""
    try:
        return json.loads((run / "summary.json").read_bytes())
    except (OSError, ValueError):
        return None


def _local_chunk(args):
    from capframe.sweep.chunks import chunk_job

    return chunk_job(*args)


def bank_usable(out: Path, key: str, cfg, log) -> bool:
    """Whether ``DIR/banks/KEY`` is there and loads for ``cfg`` (a damaged one is said and
    pre-trained again: the same config gives the same bytes)."""
    from capframe.experiment import load_bank

    path = bank_path(out, key)
    if not path.is_file():
        return False
    try:
        load_bank(cfg, path)
    except (CapframeError, OSError) as exc:
        log(f"bank {path.name} does not load ({exc}); pre-training it again")
        return False
    return True


def save_bank(out: Path, key: str, files: dict[str, bytes]) -> None:
    """``bank.npz`` and its ``.json`` manifest as ``DIR/banks/KEY.bank.npz[.json]``."""
    for name, data in files.items():
        atomic_write_bytes(bank_path(out, key).with_name(name.replace("bank", key + ".bank",
                                                                      1)), data)


def _local_bank(args):
    """Pre-train and save one bank: ``(key, None)``, or ``(key, message)`` if it failed."""
    key, cfg, out, workers = args
    for attempt in range(MAX_ATTEMPTS):  # its own pool's worker may die: run it again
        try:
            save_bank(Path(out), key, bank_job(cfg, workers))
            return key, None
        except BrokenProcessPool:
            continue
        except Exception as exc:  # noqa: BLE001  (its points fail, the others go on)
            return key, failure_message(exc)
    return key, f"its worker process died {MAX_ATTEMPTS} times (killed by the system?)"


def _completed(fn, jobs: list, workers: int, log=lambda m: None):
    """``(index, result)`` of each job as it finishes, on a process pool; a job whose worker
    died is run again on a new pool (up to :data:`MAX_ATTEMPTS`), then yields
    ``(index, BrokenProcessPool)``."""
    from concurrent.futures import as_completed

    from capframe.workers import Pool

    todo = list(range(len(jobs)))
    if workers <= 1 or len(jobs) <= 1:
        for i in todo:
            yield i, fn(jobs[i])
        return
    for attempt in range(MAX_ATTEMPTS):
        broken = []
        with Pool(min(workers, len(todo))) as pool:
            futures = {pool.submit(fn, jobs[i]): i for i in todo}
            for f in as_completed(futures):
                try:
                    result = f.result()
                except BrokenProcessPool as exc:
                    broken.append((futures[f], exc))
                    continue
                yield futures[f], result
        if not broken:
            return
        todo = sorted(i for i, _ in broken)
        if attempt < MAX_ATTEMPTS - 1:
            log(f"a worker process died (killed by the system, out of memory?); running "
                f"its pool's {len(todo)} unfinished job(s) again")
        else:
            for i, exc in broken:
                yield i, exc


def run_local(out: Path, plans: list[PointPlan], workers: int, progress,
              allow_large: bool = False) -> dict:
    """Pre-train the missing banks, then run every chunk of trials not on disk and assemble
    each point once its chunks are in: ``name -> (status, summary or message)``."""
    from capframe.sweep.chunks import Driver

    need = {k: c for k, c in banks(plans).items() if not bank_usable(out, k, c, progress.log)}
    failed = {}
    if need:
        progress.phase("pre-training", len(need))
    # one bank: its pre-training takes every worker, here; more: one worker each
    jobs = [(k, c, str(out), workers if len(need) == 1 else 1) for k, c in need.items()]
    for i, res in _completed(_local_bank, jobs, 1 if len(need) == 1 else workers,
                             progress.log):
        if isinstance(res, BaseException):
            res = (jobs[i][0], "its worker process died (killed by the system?)")
        if res[1] is not None:
            failed[res[0]] = res[1]
        progress.advance()
    driver = Driver(out, plans, workers, failed, allow_large)
    progress.phase("trials", len(driver.chunks))
    for p in driver.ready:
        progress.log(driver.assemble(p))
    jobs = [(p.cfg, driver.bank_file(p), trials, allow_large) for p, trials in driver.chunks]
    for i, res in _completed(_local_chunk, jobs, workers, progress.log):
        if isinstance(res, BaseException):
            res = ("failed", f"its worker process died {MAX_ATTEMPTS} times "
                             "(killed by the system, out of memory?)")
        progress.advance(note=driver.finish(driver.chunks[i][0], *res))
    return driver.results
