"""From a sweep file to the work: each point's config loaded and checked, and the banks to
pre-train (one per distinct pre-training config, shared by every point that has it)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import attrs

from capframe.errors import ConfigError
from capframe.sweep.spec import Point, Sweep, describe


@attrs.frozen
class PointPlan:
    point: Point
    cfg: object | None
    """The point's :class:`capframe.config.ExperimentConfig`; None when it failed to load."""
    error: str = ""
    bank_key: str = ""
    """Which pre-trained bank it uses (``DIR/banks/KEY.bank.npz``); empty with its own
    ``pretrain.bank``."""


def bank_key(cfg) -> str:
    """Points with the same task and parameters, learner and parameters, pre-training
    section and seed share one bank (what :func:`capframe.experiment.bank_meta` checks
    when the bank is loaded, plus what pre-training draws from)."""
    from capframe.experiment import bank_meta

    pretrain = attrs.asdict(cfg.pretrain)
    pretrain.pop("bank")
    blob = json.dumps({"meta": bank_meta(cfg), "seed": cfg.seed, "pretrain": pretrain},
                      sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _unknown_key(problem: str, keys) -> str | None:
    """The swept or fixed key an 'unknown key' problem is about, if any."""
    for key in keys:
        if problem.startswith(f"{key}:") and "unknown key" in problem:
            return key
        head = key.split(".")
        for n in range(1, len(head)):
            if problem.startswith(f"{'.'.join(head[:n])}:") and "unknown" in problem:
                return key
    return None


def _point_config(sweep: Sweep, point: Point, registry, allow_large: bool):
    """The point's config, or ConfigError: the base with the point's overrides, its own
    ``pretrain.bank`` on disk, its size within this machine's memory."""
    from capframe.config import load_config
    from capframe.experiment import combinations, make_task
    from capframe.sizing import check_size, run_size

    cfg = load_config(sweep.base, registry, overrides=point.overrides)
    if cfg.pretrain.bank and not Path(cfg.pretrain.bank).is_file():
        raise ConfigError(f"pretrain.bank: {cfg.pretrain.bank}: no such file")
    space = make_task(cfg).capability_space
    check_size(run_size(cfg, len(combinations(cfg, space)), space.k), allow_large)
    return cfg


def plan(sweep: Sweep, registry=None, progress=None, allow_large: bool = False
         ) -> list[PointPlan]:
    """Load every point's config. A key no point's config takes, or a problem every
    point hits, is the sweep file's (ConfigError: nothing starts); a problem only some
    points hit fails those points alone (they are recorded as failed in sweep.csv)."""
    keys = tuple(dict.fromkeys(k for p in sweep.points for k in p.overrides))
    plans, unknown, accepted, failed = [], {}, set(), 0
    if progress is not None:
        progress.phase("checking the points' configs", len(sweep.points))
    for point in sweep.points:
        try:
            cfg = _point_config(sweep, point, registry, allow_large)
        except ConfigError as exc:
            failed += 1
            problems = [p.replace("--set ", "", 1) for p in exc.problems]  # not a CLI flag here
            for problem in problems:
                key = _unknown_key(problem, keys)
                if key is not None:
                    unknown.setdefault(key, f"{key}: no such key in {sweep.base.name} "
                                            f"({problem})")
            where = f"{exc.source}: " if exc.source else ""
            plans.append(PointPlan(point, None, f"config: {where}{'; '.join(problems)}"))
        else:
            accepted.update(point.overrides)
            plans.append(PointPlan(point, cfg, "",
                                   "" if cfg.pretrain.bank else bank_key(cfg)))
        if progress is not None:
            progress.advance()
    # a key that no point takes is the sweep file's; one that some points take (a learner's
    # parameter swept with learner.name) fails only the others
    sweep_problems = [msg for key, msg in unknown.items() if key not in accepted]
    if failed == len(plans) and not sweep_problems:
        sweep_problems = [f"every point fails; {describe(plans[0].point)}: {plans[0].error}"]
    if sweep_problems:
        raise ConfigError(list(dict.fromkeys(sweep_problems)), source=sweep.source)
    return plans


def banks(plans: list[PointPlan]) -> dict[str, object]:
    """bank key -> the config of the first point that uses it (what pre-trains it)."""
    out: dict[str, object] = {}
    for p in plans:
        if p.cfg is not None and p.bank_key and p.bank_key not in out:
            out[p.bank_key] = p.cfg
    return out


def bank_path(out: Path, key: str) -> Path:
    return Path(out) / "banks" / f"{key}.bank.npz"
