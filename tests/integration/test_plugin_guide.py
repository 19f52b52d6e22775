"""The plugin guide's example task works as written: registered in-process, it passes the
conformance kit and runs a small experiment by name."""

from __future__ import annotations

import re
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from capframe.config import config_from_mapping
from capframe.experiment import run_experiment
from capframe.interfaces import EvidenceSource
from capframe.plugins import build_registry
from capframe.testing import check_task

GUIDE = Path(__file__).resolve().parents[2] / "docs" / "plugins.md"


def _guide_block(index: int, name: str):
    """The guide's ``index``-th python block as an importable module (so instances pickle)."""
    code = re.findall(r"```python\n(.*?)```", GUIDE.read_text(), re.DOTALL)[index]
    mod = types.ModuleType(name)
    sys.modules[name] = mod
    exec(compile(code, str(GUIDE), "exec"), mod.__dict__)
    return mod


@pytest.fixture(scope="module")
def guide_module():
    yield _guide_block(0, "guide_doorbell")
    del sys.modules["guide_doorbell"]


@pytest.fixture(scope="module")
def guide_source():
    yield _guide_block(1, "guide_head_turn")
    del sys.modules["guide_head_turn"]


def test_guide_task_registers_and_passes_the_kit(guide_module):
    reg = build_registry(extra_plugins=[guide_module])
    spec = reg.get("task", "doorbell")
    assert "in-process plugin" in spec.provider
    passed = check_task(spec)
    assert len(passed) >= 6


def test_guide_task_runs_an_experiment(guide_module, tmp_path, monkeypatch):
    reg = build_registry(extra_plugins=[guide_module])
    from capframe import plugins

    monkeypatch.setattr(plugins, "_cached", reg)
    cfg = config_from_mapping({
        "seed": 3,
        "experiment": {"trials": 2, "episodes": 20, "agents": ["rl", "rlc"], "workers": 1},
        "task": {"name": "doorbell", "max_steps": 10},
        "pretrain": {"episodes": 200},
    }, registry=reg)
    summary = run_experiment(cfg, tmp_path / "out", workers=1, plots=False, log=lambda m: None)
    rows = (tmp_path / "out" / "returns.csv").read_text().splitlines()
    assert rows[0] == "agent,trial,combination,episode,return"
    assert len(rows) - 1 == 2 * 2 * 2 * 20  # agents x trials x combinations x episodes
    est = summary["agents"]["rlc"]["estimates"]
    # a person who cannot hear: the robot learns to wave, and the estimate of `hear` drops
    assert est["final_correct_by_capability"]["hear=0"] >= 0.5


def test_guide_evidence_source_passes_the_kit_and_reads_the_cues(guide_module, guide_source,
                                                                 tmp_path, monkeypatch):
    import csv

    from capframe.experiment import pretrain
    from capframe.testing import check_evidence_source

    reg = build_registry(extra_plugins=[guide_module, guide_source])
    from capframe import plugins

    monkeypatch.setattr(plugins, "_cached", reg)
    base = {"seed": 3, "task": {"name": "doorbell", "max_steps": 10},
            "pretrain": {"episodes": 200}}
    bank = pretrain(config_from_mapping(base, registry=reg), workers=1)
    assert len(check_evidence_source(reg.get("evidence", "head-turn"),
                                     reg.get("task", "doorbell"), bank)) == 5
    cfg = config_from_mapping({
        # the all-capable start rings first, so both persons show whether they turn
        **base, "experiment": {"trials": 2, "episodes": 20, "agents": ["rlc"], "workers": 1,
                               "record_contributions": True, "init": "all-capable"},
        "evidence": [{"name": "policy"}, {"name": "head-turn", "reliability": 0.8}],
    }, registry=reg)
    run_experiment(cfg, tmp_path / "out", workers=1, plots=False, log=lambda m: None)
    with open(tmp_path / "out" / "contributions.csv", newline="") as f:
        rows = list(csv.reader(f))[1:]
    turns = [(r[2], float(r[7]) - float(r[6])) for r in rows if r[4] == "head-turn"]
    assert turns
    # each ring the person answers (or ignores) moves `hear` their way
    assert sum(d for c, d in turns if c == "hear") > 0
    assert sum(d for c, d in turns if c == "none") < 0


def _guide_toml(head: str) -> str:
    """The guide's ```toml block whose first line is ``head``."""
    blocks = re.findall(r"```toml\n(.*?)```", GUIDE.read_text(), re.DOTALL)
    found = [b for b in blocks if b.splitlines()[0].strip() == head]
    assert len(found) == 1, f"expected one toml block headed {head!r}, found {len(found)}"
    return found[0]


def _documented_keys(block: str) -> dict[str, dict[str, str]]:
    """``section -> key -> comment`` of a TOML block ("" for the top level; the comment of
    a key includes its continuation lines)."""
    out: dict[str, dict[str, str]] = {"": {}}
    section, last, arrays = "", None, 0
    for line in block.splitlines()[1:]:
        head = re.match(r"\[\[?(\w+)\]\]?", line)
        key = re.match(r"(\w+) = [^#]*(?:#(.*))?$", line)
        if head:
            section, last = head.group(1), None
            if line.startswith("[["):  # [[evidence]] tables: evidence0, evidence1, ...
                section, arrays = f"{section}{arrays}", arrays + 1
            out.setdefault(section, {})
        elif key:
            last = key.group(1)
            out[section][last] = key.group(2) or ""
        elif line.strip().startswith("#") and last is not None:
            out[section][last] += line
    return out


def test_guide_run_config_lists_every_key_and_loads(guide_module):
    """Section 3's config: every key of every section (so "complete" stays true when a
    field is added), each at its default unless its comment names the default, and it
    loads."""
    import tomllib

    import attrs

    from capframe.agent import AgentParams, PretrainParams
    from capframe.config import FUSION_KEYS, ExperimentParams

    block = _guide_toml("# doorbell.toml")
    data = tomllib.loads(block)
    reg = build_registry(extra_plugins=[guide_module])
    cfg = config_from_mapping(data, registry=reg)
    assert (cfg.task.name, cfg.learner.name, cfg.capability_model.name) == \
        ("doorbell", "tabular-q", "joint")
    assert [c.name for c in cfg.evidence] == ["outcome", "policy"]
    # the two tables the guide lists are the ones a config without [[evidence]] gets
    bare = config_from_mapping({"task": {"name": "doorbell"}}, registry=reg)
    assert [(c.name, c.params, c.weight) for c in bare.evidence] == \
        [(c.name, c.params, c.weight) for c in cfg.evidence]
    comments = _documented_keys(block)
    sections = {"experiment": (ExperimentParams, cfg.experiment),
                "agent": (AgentParams, cfg.agent), "pretrain": (PretrainParams, cfg.pretrain),
                "task": (cfg.task.spec.params, cfg.task.params),
                "learner": (cfg.learner.spec.params, cfg.learner.params),
                "capability_model": (cfg.capability_model.spec.params,
                                     cfg.capability_model.params),
                "evidence0": (cfg.evidence[0].spec.params, cfg.evidence[0].params),
                "evidence1": (cfg.evidence[1].spec.params, cfg.evidence[1].params)}
    from capframe.config import PERSON_KEYS

    assert set(comments["person"]) == set(PERSON_KEYS)
    assert set(comments) == set(sections) | {"", "person"}
    for section, (cls, loaded) in sections.items():
        fields = {f.name for f in attrs.fields(cls)}
        keys = set(comments[section]) - {"name"}
        absent = {f.name for f in attrs.fields(cls) if f.default is None}  # TOML has no null
        for name in absent - keys:
            assert f"# {name} = " in block, f"[{section}] {name}: not shown (commented out)"
        keys |= absent
        if section.startswith("evidence"):
            fields |= set(FUSION_KEYS)
        assert keys == fields, f"[{section}]: missing {fields - keys}, unknown {keys - fields}"
        defaults = cls()
        for key, comment in comments[section].items():
            if key in ("name", *FUSION_KEYS) or "(default" in comment:
                continue
            assert getattr(loaded, key) == getattr(defaults, key), \
                f"[{section}] {key}: the guide says default, but {getattr(defaults, key)!r} is"
    assert set(comments[""]) == {"seed"}
    # the keys whose comment names another default do differ from it
    assert cfg.experiment.episodes == 200 and ExperimentParams().episodes == 1000
    assert cfg.experiment.early_episodes < cfg.experiment.episodes


def test_guide_run_config_runs_as_the_guide_says(guide_module, tmp_path, monkeypatch):
    """Section 3's config as written (about 2 s): all three agents run, ``rl`` without an
    estimate; the rlc agents end right about every person (absent<d and present>=d 1.00) and
    earn more than ``rl`` over all episodes (above its 95% interval), as the guide's printed
    summary shows."""
    import tomllib

    from capframe import plugins

    reg = build_registry(extra_plugins=[guide_module])
    monkeypatch.setattr(plugins, "_cached", reg)
    cfg = config_from_mapping(tomllib.loads(_guide_toml("# doorbell.toml")), registry=reg)
    summary = run_experiment(cfg, tmp_path / "out", workers=1, plots=False,
                             log=lambda m: None)
    agents = summary["agents"]
    assert list(agents) == ["rl", "rlc", "rlc-kexp"]
    assert "estimates" not in agents["rl"]
    for agent in ("rlc", "rlc-kexp"):
        est = agents[agent]["estimates"]
        assert (est["final_correct_absent"], est["final_correct_present"]) == (1.0, 1.0)
        ours, ci = agents[agent]["all_mean"]
        theirs, ci_rl = agents["rl"]["all_mean"]
        assert ours > theirs + ci_rl  # above rl's 95% interval
    assert (tmp_path / "out" / "bank.npz").is_file()
    rows = (tmp_path / "out" / "returns.csv").read_text().splitlines()
    assert len(rows) - 1 == 3 * 30 * 2 * 200  # agents x trials x persons x episodes


def test_guide_task_contract(guide_module):
    """Section 1's contract as the guide states it: the forms of ``capabilities``, and
    ``_begin_episode`` returning the task's own generator."""
    import random

    params = guide_module.DoorbellParams()
    for spec in ("hear", 1, ["hear"], [True]):
        task = guide_module.make_doorbell(params, capabilities=spec)
        task.reset_index(seed=0)
        assert task.combination == 1 and task.person_has("hear")
    task = guide_module.make_doorbell(params)  # None: a random person every episode
    rng = task._begin_episode(5)
    assert rng is task._rng and isinstance(rng, random.Random)
    persons = set()
    for _ in range(40):
        task.reset_index()
        persons.add(task.combination)
    assert persons == {0, 1}
    # the terminal state is an index of its own, inside n_discrete_states
    task = guide_module.make_doorbell(params, capabilities="hear")
    task.reset_index(seed=1)
    while True:
        s, _, terminated, truncated = task.step_index(0)
        assert 0 <= s < task.n_discrete_states
        if terminated or truncated:
            break
    assert terminated and s == 1


def _section(title: str) -> str:
    text = GUIDE.read_text()
    start = text.index(title)
    return text[start:text.index("\n## ", start + 1)]


class SpyEvidence(EvidenceSource):
    """An evidence source that keeps the contexts it was bound to."""

    contexts: list = []

    def bind(self, context):
        super().bind(context)
        SpyEvidence.contexts.append(context)

    def log_likelihood(self, batch):
        return np.zeros(self.context.capability_space.n_combinations)


def make_spy(params):
    return SpyEvidence()


def test_the_guide_says_what_the_evidence_kit_binds(guide_module):
    """§4 and §6 describe the kit's context as the kit builds it: a seeded rng and the
    simulator, whose tasks are the simulated persons (what §6 tells a source to read)."""
    from capframe.experiment import pretrain
    from capframe.registry import ComponentSpec
    from capframe.testing import check_evidence_source

    reg = build_registry(extra_plugins=[guide_module])
    bank = pretrain(config_from_mapping({"task": {"name": "doorbell"},
                                         "pretrain": {"episodes": 20}}, registry=reg),
                    workers=1)
    SpyEvidence.contexts.clear()
    check_evidence_source(ComponentSpec(name="spy", kind="evidence", factory=make_spy),
                          reg.get("task", "doorbell"), bank)
    ctx = SpyEvidence.contexts[0]
    assert isinstance(ctx.rng, np.random.Generator)
    assert [ctx.simulator(c).person_has("hear") for c in (0, 1)] == [False, True]

    kits = _section("## 4. The other kinds")
    evidence_kit = kits[kits.index("* Evidence source, bound to a context"):]
    assert "no `rng`" not in evidence_kit
    assert "`rng`" in evidence_kit and "seeded" in evidence_kit and "`simulator`" in evidence_kit
    context = _section("## 6. An evidence source")
    rng_item = context[context.index("* `rng`:"):context.index("* `initial_policy`:")]
    assert "the evidence kit" not in rng_item.split("`None`")[1]  # not "None in the kit"
    sim_item = context[context.index("* `simulator`:"):context.index("The rest of the batch")]
    for promised in ("context.simulator(c)", "person_has", "transition_model()",
                     "context.rng"):
        assert promised in sim_item
