"""experiments/knobs.py at a small size: one key per run, the bank reused where the knob does
not change pre-training and pre-trained again where it does, finished runs skipped, and a
table whose figures are the runs' own."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import experiment_scripts

SMALL = ["pretrain.episodes=20", "experiment.episodes=6", "experiment.trials=2",
         "agent.batch_length=2"]


def _last_marginals(run: Path) -> dict[tuple[str, str, str, str], float]:
    """(agent, trial, person, capability) -> the last marginal, read from estimates.csv here
    (not with the script's helper)."""
    last = {}
    with open(run / "estimates.csv", newline="") as f:
        for row in csv.DictReader(f):
            key = (row["agent"], row["trial"], row["combination"], row["capability"])
            step = int(row["step"])
            if key not in last or step >= last[key][0]:
                last[key] = (step, float(row["probability"]))
    return {key: p for key, (_step, p) in last.items()}


def _table(md: str, group: str) -> dict[str, list[str]]:
    """run -> cells of the group's table."""
    block = md.split(f"**{group}**", 1)[1].split("\n\n", 2)[1]
    out = {}
    for line in block.splitlines()[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        out[cells[0].strip("`")] = cells
    return out


def test_one_key_per_run_banks_resume_and_table(tmp_path, capsys):
    mod = experiment_scripts.load("knobs")
    args = ["run", "--out", str(tmp_path), "--groups", "navigation", "navigation-paper",
            "--knobs", "evidence.likelihood", "--runs", "learner.initial_value=50"]
    for s in SMALL:
        args += ["--set", s]
    mod.main(args)
    nav, paper = tmp_path / "navigation", tmp_path / "navigation-paper"
    runs = {"nav": nav / "default", "greedy": nav / "evidence.1.likelihood=epsilon-greedy",
            "high": nav / "learner.initial_value=50", "paper": paper / "default",
            "paper-greedy": paper / "evidence.0.likelihood=epsilon-greedy"}
    assert sorted(p.name for p in nav.iterdir()) == sorted(
        r.name for k, r in runs.items() if not k.startswith("paper"))
    resolved = {k: json.loads((r / "manifest.json").read_text())["resolved"]
                for k, r in runs.items()}
    # the one key reached the run, and only it
    assert resolved["greedy"]["evidence"][1]["likelihood"] == "epsilon-greedy"
    assert resolved["paper-greedy"]["evidence"][0]["likelihood"] == "epsilon-greedy"
    assert [resolved[k]["learner"]["initial_value"] for k in ("nav", "high")] == [0.0, 50.0]
    assert resolved["greedy"]["agent"] == resolved["nav"]["agent"]
    # pre-training knobs get their own bank; the others, the paper group too, load the default's
    assert not (runs["greedy"] / "bank.npz").exists()
    assert not (runs["paper"] / "bank.npz").exists()
    assert (runs["nav"] / "bank.npz").read_bytes() != (runs["high"] / "bank.npz").read_bytes()

    capsys.readouterr()
    mod.main(args)  # finished runs are not run again
    assert capsys.readouterr().out.count("skipped") == len(runs)

    md = (tmp_path / "knobs.md").read_text()
    table = {**_table(md, "navigation"), **{f"paper:{k}": v for k, v in
                                              _table(md, "navigation-paper").items()}}
    assert len(table) == len(runs)
    for key, run in runs.items():
        cells = table[("paper:" if key.startswith("paper") else "") + run.name]
        summary = json.loads((run / "summary.json").read_text())
        a, b = (summary["agents"][x] for x in ("rlc", "rlc-kexp"))
        assert cells[2] == (f"{a['early_mean'][0]:.2f} ± {a['early_mean'][1]:.2f} / "
                            f"{b['early_mean'][0]:.2f} ± {b['early_mean'][1]:.2f}")
        ea, eb = a["estimates"], b["estimates"]
        assert cells[3] == (f"{ea['final_correct_present']:.2f} / "
                            f"{ea['final_correct_absent']:.2f}; "
                            f"{eb['final_correct_present']:.2f} / "
                            f"{eb['final_correct_absent']:.2f}")
        last = _last_marginals(run)
        low = min(p for (_a, _t, combo, cap), p in last.items() if cap in combo.split("+"))
        high = max(p for (_a, _t, combo, cap), p in last.items() if cap not in combo.split("+"))
        assert cells[5] == f"{low:.4f} / {high:.4f}"
        assert cells[8] == f"{summary['wall_time_s']['total']:.0f} s"
        default = runs["paper" if key.startswith("paper") else "nav"]
        same = [(run / f).read_bytes() == (default / f).read_bytes()
                for f in ("returns.csv", "estimates.csv")]
        assert cells[7] == ("-" if run == default else "same" if all(same) else
                            "returns same" if same[0] else "differ")
        if run != default:
            base = _last_marginals(default)
            change = max(abs(p - base[k]) for k, p in last.items())
            assert (cells[6] == "0") == (change == 0)
            assert abs(float(cells[6]) - change) <= max(5e-5, 0.06 * change)
    # the recommended estimator scores learned choices only, where the likelihood model
    # does not enter; the paper's scores every pair with it
    assert table[runs["greedy"].name][6:8] == ["0", "same"]
    assert table[runs["high"].name][7] == "differ"
    assert "(own bank)" in table[runs["high"].name][1]
    assert "(own bank)" not in table[runs["greedy"].name][1]
