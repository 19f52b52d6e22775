"""The README's Python example runs as written (against a small bank made here)."""

from __future__ import annotations

import re
from pathlib import Path

from capframe.config import load_config
from capframe.experiment import pretrain

ROOT = Path(__file__).resolve().parents[2]


def test_readme_session_example_runs(tmp_path, capsys):
    text = (ROOT / "README.md").read_text()
    code = re.search(r"```python\n(import gymnasium as gym\n.*?)```", text, re.S).group(1)
    assert 'PolicyBank.load("runs/nav/bank.npz"' in code
    cfg = load_config(ROOT / "configs" / "navigation-quick.toml",
                      overrides={"pretrain.episodes": 300})
    bank_file = tmp_path / "bank.npz"
    pretrain(cfg, workers=1).save(bank_file)
    exec(compile(code.replace("runs/nav/bank.npz", str(bank_file)), "README.md", "exec"), {})
    out = capsys.readouterr().out
    marginals = eval(out.strip().splitlines()[-1])  # the printed dict
    assert set(marginals) == {"fast", "open"}
    assert all(0.0 <= p <= 1.0 for p in marginals.values())
    # 200 steps with a person without `fast`: the estimate of fast has moved off the prior
    assert marginals["fast"] != 0.8
