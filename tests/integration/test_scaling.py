"""experiments/scaling.py at a small size: the factored model past k = 20, and the exact
joint fed the same factors giving the same runs (docs/scaling.md)."""

import csv
import runpy
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_the_scaling_experiment_at_small_size(tmp_path, capsys):
    out = tmp_path / "scaling"
    main = runpy.run_path(str(ROOT / "experiments/scaling.py"))["main"]
    main(["--ks", "4", "21", "--exact-up-to", "4", "--persons", "3", "--trials", "1",
          "--episodes", "60", "--pretrain-episodes", "50", "--agents", "rlc",
          "--out", str(out)])
    rows = json.loads((out / "scaling.json").read_text())
    assert [(r["k"], r["model"]) for r in rows] == [(4, "factored"), (4, "joint"),
                                                     (21, "factored")]
    for r in rows:
        assert r["agents"]["rlc"]["runs"] == 3 and r["peak_rss_mib"] > 0 and r["wall_s"] > 0
    printed = capsys.readouterr().out
    assert "| 21 | factored | rlc | 3 |" in printed
    # errands' outcome factors each touch one capability: the factored model is exact, so
    # the joint fed the same factors makes the same choices and the same estimates
    a, b = out / "k4-factored", out / "k4-joint"
    assert (a / "returns.csv").read_bytes() == (b / "returns.csv").read_bytes()
    ea = list(csv.reader((a / "estimates.csv").open()))
    eb = list(csv.reader((b / "estimates.csv").open()))
    assert len(ea) == len(eb) > 1
    assert all(x[:-1] == y[:-1] and abs(float(x[-1]) - float(y[-1])) < 1e-9
               for x, y in zip(ea[1:], eb[1:]))
    # a designed bank at k = 21: 21 + 2 policies, not 2**21
    meta = json.loads((out / "k21-factored" / "bank.npz.json").read_text())
    assert len(meta["meta"]["policy_combinations"]) == 23
