"""``capframe sweep SWEEP.toml --out DIR``: many runs of one base config (a grid or a list
of overrides, times seeds), each an ordinary run directory, on a local process pool or a
Ray cluster, with one table and one figure across them (docs/sweeps.md)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import attrs

from capframe.sweep.spec import Sweep, describe, load_sweep

__all__ = ["SweepResult", "load_sweep", "run_sweep"]

EXECUTORS = ("local", "ray")


@attrs.frozen
class SweepResult:
    out: Path
    csv: Path
    figure: Path | None
    failed: tuple[str, ...]
    """The points (described: name and swept values) that failed, with their messages."""
    wall_s: float


def run_sweep(path: str | Path, out: str | Path, *, executor: str = "local",
              workers: int | None = None, address: str | None = None, resume: bool = False,
              progress=None, plots: bool = True, allow_large: bool = False,
              registry=None) -> SweepResult:
    """Check the sweep file and every point's config (a bad file: ConfigError, nothing
    starts), lock ``out``, pre-train each distinct bank once, run every point not finished,
    then write ``sweep.csv``, ``sweep-aggregate.csv`` and ``sweep.png``."""
    from capframe.errors import ConfigError
    from capframe.progress import Quiet
    from capframe.rundir import RunDir
    from capframe.sweep.execute import open_sweep_dir, run_local
    from capframe.sweep.figure import plot_sweep
    from capframe.sweep.plan import plan
    from capframe.sweep.table import write_tables
    from capframe.workers import stop_on_signals

    t0 = time.perf_counter()
    if executor not in EXECUTORS:
        raise ConfigError(f"--executor {executor!r}: expected one of {', '.join(EXECUTORS)}")
    if address is not None and executor != "ray":
        raise ConfigError("--address names a Ray cluster: it needs --executor ray")
    progress = progress or Quiet()
    out = Path(out)
    if resume and not out.is_dir():
        raise ConfigError(f"--out {out}: no such folder, so no sweep to resume there; drop "
                          "--resume to start one")
    if executor == "ray":  # before anything is written
        from capframe.sweep.ray_executor import check_address, require_ray

        require_ray()
        if address is not None:
            check_address(address)
    with stop_on_signals():
        sweep: Sweep = load_sweep(path)
        plans = plan(sweep, registry, progress, allow_large)
    workers = workers or os.cpu_count() or 1
    with RunDir(out), stop_on_signals():
        open_sweep_dir(out, sweep, plans, resume)
        bad = sum(p.cfg is None for p in plans)
        done = sum(p.cfg is not None and (out / "runs" / p.point.name / "summary.json")
                   .is_file() for p in plans)
        progress.log(f"sweep: {len(plans)} runs ({len(plans) - bad - done} to run"
                     + (f", {done} finished before" if done else "")
                     + (f", {bad} failed their config" if bad else "")
                     + (f") on the Ray cluster at {address}" if address else
                        f") on {executor} with {workers} worker(s)") + f" -> {out}")
        if executor == "ray":
            from capframe.sweep.ray_executor import run_ray

            results = run_ray(out, plans, workers, progress, address, allow_large)
        else:
            results = run_local(out, plans, workers, progress, allow_large)
        header, body = write_tables(out, plans, results, sweep.keys)
        figure = plot_sweep(out, header, body, sweep.keys) if plots else None
    failed = tuple(f"{describe(p.point)}: {results[p.point.name][1]}" for p in plans
                   if results[p.point.name][0] != "ok")
    return SweepResult(out, out / "sweep.csv", figure, failed, time.perf_counter() - t0)
