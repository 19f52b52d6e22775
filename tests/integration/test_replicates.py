"""experiments/replicates.py at a small size: one run per seed (each its own bank and
trials), resumable, and a table that pools the seeds' summaries run by run."""

from __future__ import annotations

import json
from pathlib import Path

import experiment_scripts
import pytest

REPO = Path(__file__).resolve().parents[2]


def test_runs_per_seed_resume_and_pool(tmp_path, capsys):
    mod = experiment_scripts.load("replicates")
    sets = ["pretrain.episodes=20", "experiment.episodes=6", "agent.batch_length=2"]
    args = ["run", str(REPO / "configs" / "navigation-quick.toml"), "--seeds", "0", "1",
            "--trials", "2", "--out", str(tmp_path), "--workers", "1"]
    for s in sets:
        args += ["--set", s]
    mod.main(args)
    sweep = tmp_path / "navigation-quick"
    dirs = sorted((sweep / "runs").iterdir())
    assert [d.name for d in dirs] == ["p000-s0", "p000-s1"]
    manifests = [json.loads((d / "manifest.json").read_text()) for d in dirs]
    assert [m["resolved"]["seed"] for m in manifests] == [0, 1]
    assert all(m["resolved"]["experiment"]["trials"] == 2 for m in manifests)
    assert all(m["resolved"]["pretrain"]["episodes"] == 20 for m in manifests)
    banks = [b.read_bytes() for b in sorted((sweep / "banks").glob("*.bank.npz"))]
    assert len(banks) == 2 and banks[0] != banks[1]  # each seed pre-trains its own bank
    before = (sweep / "sweep.csv").read_bytes()
    mod.main(args)  # done before: resumed, nothing run again, the same table
    assert (sweep / "sweep.csv").read_bytes() == before

    summaries = [json.loads((d / "summary.json").read_text()) for d in dirs]
    out = mod.table([str(sweep)])
    row = next(line for line in out.splitlines() if "`rlc`" in line)
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[:3] == ["`navigation-quick`", "`rlc`", "2"]
    early = [s["agents"]["rlc"]["early_mean"][0] for s in summaries]
    assert cells[3].startswith(f"{sum(early) / 2:.1f} (")
    # present fast: 2 trials x 2 persons with fast per seed, pooled over the 2 seeds
    shares = [s["agents"]["rlc"]["estimates"]["final_correct_by_capability"]["fast=1"]
              for s in summaries]
    right = round(sum(4 * v for v in shares))
    assert cells[5].startswith(f"{right / 8:.2f} ({right}/8; {min(shares):.2f} to "
                               f"{max(shares):.2f})")


def test_table_refuses_what_is_not_a_replicate(tmp_path):
    mod = experiment_scripts.load("replicates")
    (tmp_path / "other").mkdir()
    with pytest.raises(SystemExit, match="not a replication"):
        mod.table([str(tmp_path / "other")])
