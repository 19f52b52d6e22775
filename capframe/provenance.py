"""``manifest.json`` of a run: what made it (config, seeds, versions, plugins, bank)."""

from __future__ import annotations

import platform
import sys

import attrs

from capframe.config import ExperimentConfig, effective_config


def manifest(cfg: ExperimentConfig, bank, workers: int, digest: str) -> dict:
    """``bank``: the run's :class:`capframe.bank.PolicyBank` (its meta is recorded)."""
    from importlib import metadata

    from capframe.plugins import get_registry

    versions = {}
    for dist in ("capframe", "numpy", "gymnasium", "pluggy", "attrs", "matplotlib", "torch",
                 "safetensors"):  # optional ones are None when not installed
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = None
    reg = get_registry()
    return {
        "config": cfg.raw,
        "config_file": cfg.source,
        "config_sha256": digest,
        "seed": cfg.seed,
        "seeding": "numpy SeedSequence(root, spawn_key=(purpose, trial, combination[, agent]))",
        "python": sys.version,
        "platform": platform.platform(),
        "versions": versions,
        "workers": workers,
        "components": {
            "task": cfg.task.spec.provider, "learner": cfg.learner.spec.provider,
            "capability_model": cfg.capability_model.spec.provider,
            "evidence": [c.spec.provider for c in cfg.evidence],
        },
        "plugins": [{"kind": s.kind, "name": s.name, "provider": s.provider}
                    for s in reg.all()],
        "bank": bank.meta,
        "resolved": {**effective_config(cfg), "experiment": attrs.asdict(cfg.experiment)},
    }
