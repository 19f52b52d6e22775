"""TOML configs: every problem at once, with the dotted path; the CLI exits with 2."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest
from click.testing import CliRunner

from capframe.cli import main
from capframe.config import load_config
from capframe.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]

BAD = textwrap.dedent("""
    seed = 3
    sede = 4                    # unknown top-level key

    [experiment]
    trials = "many"             # wrong type
    episods = 10                # unknown key

    [task]
    name = "navigaton"          # unknown component name

    [learner]
    name = "tabular-q"
    alpha = "fast"              # wrong type
    gama = 0.9                  # unknown key

    [agent]
    epsilon = 0.4
    batch_length = 2.5          # wrong type

    [[evidence]]
    name = "policy"
    variant = 7                 # wrong type

    [[evidence]]
    name = "polcy"              # unknown component name
""")


def _write(tmp_path, text, name="bad.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_every_problem_is_reported_at_once_with_its_dotted_path(tmp_path):
    path = _write(tmp_path, BAD)
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    problems = exc.value.problems
    expected = {
        "sede": "unknown key",
        "experiment.trials": "expected int, got str 'many'",
        "experiment.episods": "unknown key",
        "task.name": "unknown task 'navigaton'",
        "learner.alpha": "expected float, got str 'fast'",
        "learner.gama": "unknown key",
        "agent.batch_length": "expected int, got float 2.5",
        "evidence[0].variant": "expected str, got int 7",
        "evidence[1].name": "unknown evidence 'polcy'",
    }
    for where, what in expected.items():
        assert any(p.startswith(f"{where}:") and what in p for p in problems), (where, problems)
    assert len(problems) == len(expected)
    msg = str(exc.value)
    assert msg.startswith(f"{path}: {len(expected)} problems")
    assert "did you mean 'navigation'?" in msg
    assert "did you mean 'episodes'?" in msg
    assert "did you mean 'gamma'?" in msg
    assert "did you mean 'seed'?" in msg


def test_validator_errors_and_unknown_combinations_are_collected(tmp_path):
    path = _write(tmp_path, textwrap.dedent("""
        [experiment]
        trials = 0
        combinations = ["fast", "fast+slow"]

        [agent]
        threshold = 1.5

        [task]
        name = "navigation"
    """))
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    problems = exc.value.problems
    assert any(p.startswith("experiment.trials:") and "trials must be >= 1" in p for p in problems)
    assert any(p.startswith("agent.threshold:") and "threshold" in p for p in problems)
    assert len(problems) == 2  # combinations are checked only once experiment is valid


def test_unknown_combination_lists_the_valid_ones(tmp_path):
    path = _write(tmp_path, textwrap.dedent("""
        [experiment]
        combinations = ["fast", "fast+slow"]
        [task]
        name = "navigation"
    """))
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    (problem,) = exc.value.problems
    assert problem.startswith("experiment.combinations: unknown combination 'fast+slow'")
    assert "none, fast, open, fast+open" in problem


def test_an_import_path_is_not_a_component_name(tmp_path):
    path = _write(tmp_path, '[task]\nname = "capframe_plugins.tasks.navigation:NavigationTask"\n')
    with pytest.raises(ConfigError, match="task.name: unknown task"):
        load_config(path)


def test_missing_task_and_invalid_toml(tmp_path):
    with pytest.raises(ConfigError, match="task: missing"):
        load_config(_write(tmp_path, "seed = 1\n"))
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(_write(tmp_path, "seed = = 1\n", "broken.toml"))
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(tmp_path / "absent.toml")
    with pytest.raises(ConfigError, match="seed: expected a non-negative integer"):
        load_config(_write(tmp_path, 'seed = -1\n[task]\nname = "navigation"\n', "s.toml"))


@pytest.mark.parametrize("name", ["navigation.toml", "navigation-paper.toml"])
def test_the_shipped_navigation_configs_load(name):
    cfg = load_config(ROOT / "configs" / name)
    assert cfg.seed == 0
    assert cfg.experiment.trials == 30 and cfg.experiment.episodes == 1000
    assert cfg.experiment.agents == ("rl", "rlc", "rlc-kexp")
    assert cfg.experiment.plot_combinations == ("none", "open", "fast")
    assert cfg.task.name == "navigation" and cfg.learner.name == "tabular-q"
    assert cfg.learner.params.alpha == 0.1 and cfg.learner.params.gamma == 0.95
    assert cfg.agent.prior == 0.8 and cfg.agent.threshold == 0.5 and cfg.agent.batch_length == 10
    assert cfg.capability_model.name == "joint"
    if name == "navigation-paper.toml":  # the paper's estimator, nothing of capframe's
        (ev,) = cfg.evidence
        assert ev.name == "policy" and ev.params.variant == "paper"
        assert ev.params.repeats == "every" and ev.weight == 1.0
        assert ev.params.likelihood == "boltzmann" and ev.params.epsilon == 0.05
        assert cfg.agent.probe == 0.0 and cfg.capability_model.params.change_rate == 0.0
    else:  # no [[evidence]]: the recommended estimator
        assert [e.name for e in cfg.evidence] == ["outcome", "policy"]
        outcome, policy = cfg.evidence
        assert outcome.params.model == "auto"
        assert (policy.params.repeats, policy.params.variant, policy.weight) == (
            "learned", "masked-combination", 0.05)
        assert cfg.agent.probe > 0 and cfg.capability_model.params.change_rate > 0


def test_overrides_and_defaults(tmp_path):
    path = _write(tmp_path, '[task]\nname = "navigation"\n', "min.toml")
    cfg = load_config(path, overrides={"experiment.trials": 2, "agent.batch_length": 5})
    assert cfg.experiment.trials == 2 and cfg.agent.batch_length == 5
    assert cfg.learner.name == "tabular-q" and cfg.capability_model.name == "joint"
    assert [e.name for e in cfg.evidence] == ["outcome", "policy"]  # the recommended


def test_cli_run_with_a_bad_config_exits_2(tmp_path):
    path = _write(tmp_path, BAD)
    out = tmp_path / "X"
    result = CliRunner().invoke(main, ["run", str(path), "--out", str(out)])
    assert result.exit_code == 2, result.output
    assert "error:" in result.stderr
    assert "experiment.trials" in result.stderr and "task.name" in result.stderr
    assert not out.exists()


def test_cli_run_with_a_missing_config_exits_2(tmp_path):
    result = CliRunner().invoke(main, ["run", str(tmp_path / "nope.toml"), "--out",
                                       str(tmp_path / "X")])
    assert result.exit_code == 2
    assert "cannot read config" in result.stderr


def test_cli_bad_override_exits_2(tmp_path):
    path = _write(tmp_path, '[task]\nname = "navigation"\n', "ok.toml")
    result = CliRunner().invoke(main, ["run", str(path), "--out", str(tmp_path / "X"),
                                       "--set", "experiment.trials"])
    assert result.exit_code == 2
    assert "expected KEY=VALUE" in result.stderr


def test_set_reaches_into_the_evidence_array_and_reports_bad_parents(tmp_path):
    from capframe.config import load_config as load

    path = Path(__file__).resolve().parents[2] / "configs" / "navigation-paper.toml"
    cfg = load(path, overrides={"evidence.temperature": 1.5, "evidence.0.epsilon": 0.2})
    (ev,) = cfg.evidence
    assert ev.params.temperature == 1.5 and ev.params.epsilon == 0.2
    with pytest.raises(ConfigError) as exc:
        load(path, overrides={"seed.x": 1, "evidence.3.a": 1})
    text = str(exc.value)
    assert "--set seed.x: seed is not a table" in text
    assert "--set evidence.3.a: evidence is an array of 1 table(s); index it with 0..0" in text
    # a config without [[evidence]]: --set reaches into the recommended tables
    quick = path.with_name("navigation-quick.toml")
    cfg = load(quick, overrides={"evidence.1.weight": 0.5, "evidence.0.lapse": 0.1})
    assert cfg.evidence[1].weight == 0.5 and cfg.evidence[0].params.lapse == 0.1
    with pytest.raises(ConfigError, match="evidence is an array; index it"):
        load(quick, overrides={"evidence.temperature": 1.5})


def test_range_errors_are_reported_per_field(tmp_path):
    path = _write(tmp_path, '[task]\nname = "navigation"\n[agent]\nadvice = -1\nprior = 1.0\n')
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    assert exc.value.problems == [
        "agent.advice: advice must lie in [0, 1], got -1",
        "agent.prior: prior must lie strictly between 0 and 1, got 1.0",
    ]


def test_type_and_range_errors_in_one_section_are_reported_together(tmp_path):
    # a wrong type must not hide a range error in a sibling field (all problems at once)
    path = _write(tmp_path, textwrap.dedent("""
        [experiment]
        trials = "many"
        episodes = -3
        agents = ["rl", "dqn-agent"]

        [task]
        name = "navigation"
        door_open_p = 2.0
    """))
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    problems = exc.value.problems
    assert problems[0] == "experiment.trials: expected int, got str 'many'"
    assert "experiment.episodes: episodes must be >= 1, got -3" in problems
    assert any(p.startswith("experiment.agents:") and "choose from ['rl', 'rlc', 'rlc-kexp']"
               in p for p in problems)
    assert any(p.startswith("task.door_open_p:") for p in problems), problems
    assert len(problems) == 4


def test_a_validator_that_reads_another_field_is_left_to_the_constructor():
    import attrs as _attrs

    from capframe.registry import parse_attrs

    @_attrs.frozen
    class Range:
        lo: float = 0.0
        hi: float = _attrs.field(default=1.0)

        @hi.validator
        def _above_lo(self, attribute, value):
            if value <= self.lo:
                raise ValueError(f"hi must exceed lo ({self.lo}), got {value}")

    assert parse_attrs(Range, {"lo": 0.5, "hi": 2.0}, "r") == Range(0.5, 2.0)
    with pytest.raises(ConfigError, match=r"r: hi must exceed lo \(3.0\), got 2.0"):
        parse_attrs(Range, {"lo": 3.0, "hi": 2.0}, "r")


@pytest.mark.parametrize("dqn, quick", [("navigation-dqn.toml", "navigation-quick.toml"),
                                        ("navigation-dqn-paper.toml",
                                         "navigation-quick-paper.toml")])
def test_the_dqn_configs_differ_from_the_quick_ones_only_in_the_learner(dqn, quick):
    a, b = load_config(ROOT / "configs" / dqn), load_config(ROOT / "configs" / quick)
    assert (a.seed, a.experiment, a.agent, a.pretrain, a.task, a.capability_model) == \
        (b.seed, b.experiment, b.agent, b.pretrain, b.task, b.capability_model)
    assert [(c.name, c.params, c.weight) for c in a.evidence] == \
        [(c.name, c.params, c.weight) for c in b.evidence]
    assert a.learner.name == "dqn" and b.learner.name == "tabular-q"
