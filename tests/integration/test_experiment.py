"""End to end: a tiny navigation experiment through ``run_experiment`` and the CLI.

The base run is made once per module (about 5 s); tests that need a second run copy or
repeat it at the same tiny size.
"""

from __future__ import annotations

import csv
import json
import shutil
import tomllib
from pathlib import Path

import pytest
from click.testing import CliRunner

from capframe.cli import main
from capframe.config import load_config
from capframe.errors import ConfigError
from capframe.experiment import run_experiment

REPO = Path(__file__).resolve().parents[2]

TRIALS, EPISODES, BATCH, PRIOR = 2, 30, 10, 0.8
AGENTS = ("rl", "rlc", "rlc-kexp")
COMBOS = {"none", "fast", "open", "fast+open"}

TINY = f"""\
seed = {{seed}}

[experiment]
trials = {TRIALS}
episodes = {EPISODES}
workers = {{workers}}
early_episodes = 10

[task]
name = "navigation"

[learner]
name = "{{learner}}"
alpha = 0.1
gamma = 0.95

[agent]
epsilon = 0.4
advice = 0.75
prior = {PRIOR}
batch_length = {BATCH}

[pretrain]
episodes = 200

[capability_model]
name = "joint"

[[evidence]]
name = "policy"
"""


def write_config(folder: Path, seed=3, workers=1, learner="tabular-q", name="tiny.toml"):
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(TINY.format(seed=seed, workers=workers, learner=learner))
    return path


def run(config: Path, out: Path, **kw):
    logs: list[str] = []
    kw.setdefault("plots", False)
    summary = run_experiment(load_config(config), out, log=logs.append, **kw)
    return summary, logs


def read(path: Path) -> list[list[str]]:
    with open(path, newline="") as f:
        return list(csv.reader(f))


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    root = tmp_path_factory.mktemp("base")
    config = write_config(root)
    out = root / "out"
    summary, logs = run(config, out, plots=True, workers=1)
    return config, out, summary, logs


# ------------------------------------------------------------------------------------------
# what a run writes
# ------------------------------------------------------------------------------------------


def test_returns_csv(base):
    _, out, _, _ = base
    rows = read(out / "returns.csv")
    assert rows[0] == ["agent", "trial", "combination", "episode", "return"]
    body = rows[1:]
    assert len(body) == len(AGENTS) * TRIALS * len(COMBOS) * EPISODES
    assert {r[0] for r in body} == set(AGENTS)
    assert {r[2] for r in body} == COMBOS
    assert {int(r[1]) for r in body} == set(range(TRIALS))
    keys = {(r[0], r[1], r[2], int(r[3])) for r in body}
    assert len(keys) == len(body)  # one row per (agent, trial, combination, episode)
    for agent in AGENTS:
        for trial in range(TRIALS):
            for c in COMBOS:
                eps = sorted(int(r[3]) for r in body if r[:3] == [agent, str(trial), c])
                assert eps == list(range(EPISODES))
    for r in body:
        g = float(r[4])
        # at worst 100 steps of -1 and -50 each; at best 11 units in 6 fast steps and the
        # goal (both doors open at the start)
        assert -100 * 51 <= g <= 44


def test_estimates_csv(base):
    _, out, _, _ = base
    rows = read(out / "estimates.csv")
    assert rows[0] == ["agent", "trial", "combination", "step", "capability", "probability"]
    body = rows[1:]
    assert body
    assert {r[0] for r in body} == {"rlc", "rlc-kexp"}  # rl estimates nothing
    assert {r[2] for r in body} == COMBOS
    assert {r[4] for r in body} == {"fast", "open"}
    runs: dict[tuple, list] = {}
    for agent, trial, combo, step, cap, p in body:
        runs.setdefault((agent, trial, combo, cap), []).append((int(step), float(p)))
        assert 0.0 <= float(p) <= 1.0
        assert int(step) % BATCH == 0
    assert len(runs) == 2 * TRIALS * len(COMBOS) * 2
    for key, seq in runs.items():
        assert seq[0] == (0, PRIOR), key
        steps = [s for s, _ in seq]
        assert steps == sorted(steps) and len(set(steps)) == len(steps), key
    # the estimates move: somewhere the evidence changed a marginal away from the prior
    assert any(len(seq) > 1 and seq[-1][1] != PRIOR for seq in runs.values())


def test_manifest(base):
    config, out, _, _ = base
    m = json.loads((out / "manifest.json").read_text())
    for key in ("config", "seed", "versions", "plugins"):
        assert key in m
    assert m["config"] == tomllib.loads(config.read_text())
    assert m["seed"] == 3
    assert m["versions"]["capframe"] == "0.1.0"
    for dist in ("numpy", "gymnasium", "pluggy", "attrs"):
        assert m["versions"][dist]
    names = {(p["kind"], p["name"]) for p in m["plugins"]}
    assert {("task", "navigation"), ("learner", "tabular-q"), ("evidence", "policy"),
            ("capability-model", "joint")} <= names
    assert all(p["provider"] for p in m["plugins"])


def test_summary_and_bank(base):
    _, out, summary, logs = base
    assert set(summary["agents"]) == set(AGENTS)
    for agent in AGENTS:
        assert summary["agents"][agent]["runs"] == TRIALS * len(COMBOS)
    assert json.loads((out / "summary.json").read_text())["agents"].keys() == summary[
        "agents"].keys()
    assert (out / "bank.npz").stat().st_size > 0 and (out / "bank.npz.json").is_file()
    assert any("running 8 of 8 jobs" in line for line in logs)


def test_plots_are_png(base):
    _, out, _, _ = base
    pngs = sorted(out.glob("*.png"))
    assert {p.name for p in pngs} >= {"returns.png", "estimates.png"}
    for p in pngs:
        data = p.read_bytes()
        assert len(data) > 1000 and data[:8] == b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------------------------------
# reproducibility
# ------------------------------------------------------------------------------------------


def _same_results(a: Path, b: Path) -> None:
    for name in ("returns.csv", "estimates.csv"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_same_seed_same_bytes(base, tmp_path):
    config, out, _, _ = base
    run(config, tmp_path / "again", workers=1)
    _same_results(out, tmp_path / "again")


def test_workers_do_not_change_results(base, tmp_path):
    config, out, _, _ = base
    _, logs = run(config, tmp_path / "two", workers=2)
    assert any("on 2 worker(s)" in line for line in logs)
    _same_results(out, tmp_path / "two")


def test_other_seed_other_returns(base, tmp_path):
    _, out, _, _ = base
    config = write_config(tmp_path, seed=4)
    run(config, tmp_path / "seed4", workers=1)
    a = read(out / "returns.csv")
    b = read(tmp_path / "seed4" / "returns.csv")
    assert len(a) == len(b) and a[0] == b[0]
    assert [r[4] for r in a] != [r[4] for r in b]
    assert [r[:4] for r in a] == [r[:4] for r in b]  # same layout, other values


# ------------------------------------------------------------------------------------------
# resume and refusing to overwrite
# ------------------------------------------------------------------------------------------


def test_resume_recomputes_only_missing_parts(base, tmp_path):
    config, out, _, _ = base
    work = tmp_path / "resumed"
    shutil.copytree(out, work)
    parts = sorted((work / "parts").glob("*.returns.csv"))
    assert len(parts) == TRIALS * len(COMBOS)
    for p in (parts[1], parts[6]):
        p.unlink()
    parts[6].with_name(parts[6].name.replace(".returns.", ".estimates.")).unlink()
    for name in ("returns.csv", "estimates.csv", "summary.json"):
        (work / name).unlink()
    _, logs = run(config, work, resume=True, workers=1)
    assert any("running 2 of 8 jobs" in line for line in logs)
    assert any("loaded policy bank" in line for line in logs)
    _same_results(out, work)
    assert (work / "summary.json").is_file()


def test_resume_needs_a_started_run(base, tmp_path):
    config, _, _, _ = base
    with pytest.raises(ConfigError, match="no interrupted run"):
        run(config, tmp_path / "empty", resume=True)


def test_resume_refuses_another_config(base, tmp_path):
    _, out, _, _ = base
    work = tmp_path / "other"
    shutil.copytree(out, work)
    config = write_config(tmp_path, seed=5)
    with pytest.raises(ConfigError, match="different config or seed"):
        run(config, work, resume=True)


def test_non_empty_out_without_resume_raises(base):
    config, out, _, _ = base
    before = (out / "returns.csv").read_bytes()
    with pytest.raises(ConfigError, match="already holds a run"):
        run(config, out)
    assert (out / "returns.csv").read_bytes() == before


# ------------------------------------------------------------------------------------------
# command line
# ------------------------------------------------------------------------------------------


def test_cli_plugins_lists_builtins():
    result = CliRunner().invoke(main, ["plugins"])
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    names = {line.split()[0] for line in lines if line.startswith("  ") and line.split()
             and not line.split()[0] == "from"}
    assert {"navigation", "tabular-q", "policy", "joint"} <= names
    assert "capframe/Navigation-v0" in result.stdout
    for kind in ("task:", "learner:", "evidence:", "capability-model:"):
        assert kind in lines


@pytest.mark.filterwarnings("ignore:.*Box observation space:UserWarning")
def test_cli_check_task_navigation():
    result = CliRunner().invoke(main, ["check", "task", "navigation"])
    assert result.exit_code == 0, result.output
    ok = [line for line in result.stdout.splitlines() if line.startswith("ok  ")]
    assert len(ok) == 10  # eight checks, the cue check and the lock-step path check
    assert "ok  the lock-step paths agree with step_index" in ok


def test_cli_check_unknown_task_exits_2():
    result = CliRunner().invoke(main, ["check", "task", "navigatoin"])
    assert result.exit_code == 2
    assert "navigation" in result.stderr


def test_cli_run_unknown_learner_exits_2_and_lists_names(tmp_path):
    config = write_config(tmp_path, learner="qlearning")
    result = CliRunner().invoke(main, ["run", str(config), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2, result.output
    assert "qlearning" in result.stderr
    assert "tabular-q" in result.stderr
    assert not (tmp_path / "out").exists()


def test_cli_run_tiny(base, tmp_path):
    config, out, _, _ = base
    result = CliRunner().invoke(main, ["run", str(config), "--out", str(tmp_path / "cli"),
                                       "--no-plots", "--workers", "1"])
    assert result.exit_code == 0, result.output
    assert result.stdout.splitlines()[0].split()[:2] == ["agent", "early"]
    for agent in AGENTS:
        assert any(line.startswith(agent + " ") for line in result.stdout.splitlines())
    assert not list((tmp_path / "cli").glob("*.png"))
    _same_results(out, tmp_path / "cli")


# ------------------------------------------------------------------------------------------
# the paper's result at full scale (not run by default)
# ------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_full_scale_navigation_reproduces_the_papers_ordering(tmp_path):
    """Paper Fig. 2b: in early episodes RLC k-exp > RLC > RL (the paper's estimator)."""
    cfg = load_config(REPO / "configs" / "navigation-paper.toml")
    summary = run_experiment(cfg, tmp_path / "full", plots=False, log=lambda m: None)
    early = {a: summary["agents"][a]["early_mean"][0] for a in AGENTS}
    assert early["rlc-kexp"] > early["rlc"] > early["rl"], early
    on_disk = json.loads((tmp_path / "full" / "summary.json").read_text())
    assert on_disk["agents"]["rlc"]["early_mean"][0] == early["rlc"]


def test_a_bank_for_other_learner_parameters_is_refused(tmp_path):
    from capframe.config import load_config
    from capframe.errors import CheckpointError
    from capframe.experiment import load_bank, pretrain

    root = Path(__file__).resolve().parents[2]
    cfg = load_config(root / "configs" / "navigation-quick.toml",
                      overrides={"pretrain.episodes": 50})
    bank = tmp_path / "bank.npz"
    pretrain(cfg, workers=1).save(bank)
    other = load_config(root / "configs" / "navigation-quick.toml",
                        overrides={"learner.gamma": 0.99})
    with pytest.raises(CheckpointError) as exc:
        load_bank(other, bank)
    assert "learner_params: saved {'alpha': 0.1, 'gamma': 0.95" in str(exc.value)
    assert "expected {'alpha': 0.1, 'gamma': 0.99" in str(exc.value)


def test_early_episodes_covering_every_episode_is_noted(tmp_path):
    config = write_config(tmp_path)
    for early, noted in ((EPISODES, True), (EPISODES - 1, False)):
        cfg = load_config(config, overrides={"experiment.early_episodes": early})
        logs: list[str] = []
        run_experiment(cfg, tmp_path / f"out{early}", plots=False, log=logs.append)
        note = (f"early_episodes = {early} is not below experiment.episodes = {EPISODES}: "
                'the "early" return covers every episode')
        assert any(note in line for line in logs) == noted, logs
