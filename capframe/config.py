"""TOML -> a frozen, validated :class:`ExperimentConfig`. Components are chosen by registered
name only (never by import path). Every problem is collected and reported at once, with the
file and the dotted path of each bad key."""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import attrs

from capframe.bank import BankBuilder
from capframe.config_checks import combination_problems, evidence_problems, scale_problems
from capframe.agent import AGENTS, INITS, AgentParams, PretrainParams
from capframe.errors import ConfigError, PluginError, UnknownComponentError
from capframe.registry import ComponentSpec, Registry, parse_attrs
from capframe.validators import at_least_one, non_negative, one_of


def _agents(instance, attribute, value):
    bad = [a for a in value if a not in AGENTS]
    if bad or not value:
        raise ValueError(f"agents {bad or value!r} invalid; choose from {list(AGENTS)}")


@attrs.frozen
class ExperimentParams:
    """The experiment grid: trials x combinations x agents (paper §VI-B)."""

    trials: int = attrs.field(default=30, validator=at_least_one)
    """Independent trials per combination and agent."""
    episodes: int = attrs.field(default=1000, validator=at_least_one)
    """Online episodes per trial."""
    agents: tuple[str, ...] = attrs.field(default=AGENTS, converter=tuple, validator=_agents)
    """Which of rl, rlc, rlc-kexp to run."""
    combinations: tuple[str, ...] = attrs.field(default=(), converter=tuple)
    """The persons' combinations (names like ``fast+open``/``none``); empty: all ``2**k``,
    or ``persons`` sampled ones."""
    persons: int = attrs.field(default=0, validator=non_negative)
    """With ``combinations`` empty: this many distinct persons, each capability present or
    absent with probability 1/2, drawn from the seed (0: every one of the ``2**k``)."""
    init: str = attrs.field(default="random", validator=one_of(INITS))
    """Initial value function: ``random`` (paper Fig. 2b) or ``all-capable`` (Fig. 2a)."""
    workers: int = attrs.field(default=0, validator=non_negative)
    """Worker processes (0: one per CPU). Results do not depend on it."""
    early_episodes: int = attrs.field(default=100, validator=at_least_one)
    """Episodes counted as "early" in the summary table."""
    plot_combinations: tuple[str, ...] = attrs.field(default=(), converter=tuple)
    """Combinations whose marginals are plotted over steps (paper Fig. 5); empty: all
    combinations with an absent capability."""
    record_every: int = attrs.field(default=1, validator=at_least_one)
    """Write the marginals after every this many posterior updates."""
    engine: str = attrs.field(default="auto", validator=one_of(("auto", "loop", "lockstep")))
    """``loop``, ``lockstep`` or ``auto``: how the online runs are stepped (docs/design.md)."""
    record_contributions: bool = False
    """Write ``contributions.csv``: per update, source and capability, the marginal before,
    with that source's term alone, and after all sources (which source moved which one)."""


@attrs.frozen
class PersonChange:
    """From the start of online episode ``episode`` on, the person lacks ``lose`` and has
    ``gain`` (fatigue, an injury healing, a hearing aid put in)."""

    episode: int
    lose: tuple[str, ...] = ()
    gain: tuple[str, ...] = ()


@attrs.frozen
class Person:
    """The online person: the task's parameters as they really are (``None``: the same as
    pre-training's), and changes of capability during a run."""

    task_params: Any = None
    """The online person's task parameters (``[task]`` with ``[person.task]`` over it), or
    ``None`` when the person is the simulator's."""
    changes: tuple[PersonChange, ...] = ()
    """Sorted by episode."""

    def schedule(self, space, combination: int) -> list[tuple[int, int]]:
        """``[(episode, combination from then on)]`` for a person who starts as
        ``combination``."""
        out = []
        c = combination
        for ch in self.changes:
            for name in ch.lose:
                c &= ~(1 << space.names.index(name))
            for name in ch.gain:
                c |= 1 << space.names.index(name)
            out.append((ch.episode, c))
        return out

    def final(self, space, combination: int) -> int:
        """The combination at the end of a run that starts with ``combination``."""
        sched = self.schedule(space, combination)
        return sched[-1][1] if sched else combination


PERSON_KEYS = ("task", "changes")
CHANGE_KEYS = ("episode", "lose", "gain")


def _person(data: Any, task: "Component | None", experiment, problems: list[str]) -> Person:
    """Validate ``[person]``: ``task`` (a table of the task's parameters) and ``changes``
    (an array of ``{episode, lose, gain}`` tables)."""
    if data is None:
        return Person()
    if not isinstance(data, Mapping):
        problems.append(f"person: expected a table, got {type(data).__name__}")
        return Person()
    for key in data:
        if key not in PERSON_KEYS:
            problems.append(f"person.{key}: unknown key; valid: {', '.join(PERSON_KEYS)}")
    task_params = _person_task(data.get("task", {}), task, problems)
    raw = data.get("changes", [])
    names = task.spec.factory(task.params).capability_names if task is not None else ()
    if not isinstance(raw, list):
        problems.append("person.changes: expected an array of tables "
                        "([[person.changes]] episode = ..., lose = [...], gain = [...])")
        raw = []
    changes = [c for i, ch in enumerate(raw)
               if (c := _person_change(ch, f"person.changes[{i}]", names, experiment,
                                       problems)) is not None]
    episodes = [c.episode for c in changes]
    if len(set(episodes)) != len(episodes):
        problems.append("person.changes: two changes at the same episode; merge them")
    return Person(task_params, tuple(sorted(changes, key=lambda c: c.episode)))


def _person_task(overrides: Any, task: "Component | None", problems: list[str]):
    """``[person.task]``: the task's parameters with these overrides, or None."""
    from capframe.interfaces.task import params_with_overrides

    if not isinstance(overrides, Mapping):
        problems.append(f"person.task: expected a table of the task's parameters, got "
                        f"{type(overrides).__name__}")
        return None
    if not overrides or task is None:
        return None
    try:
        return params_with_overrides(type(task.params), task.params, dict(overrides),
                                     "person.task")
    except ConfigError as exc:
        problems.extend(exc.problems)
        return None


def _person_change(ch: Any, where: str, names, experiment, problems: list[str]
                   ) -> "PersonChange | None":
    """One ``[[person.changes]]`` table."""
    if not isinstance(ch, Mapping):
        problems.append(f"{where}: expected a table, got {type(ch).__name__}")
        return None
    bad = [k for k in ch if k not in CHANGE_KEYS]
    if bad:
        problems.append(f"{where}: unknown key(s) {bad}; valid: {', '.join(CHANGE_KEYS)}")
    ep = ch.get("episode")
    if not isinstance(ep, int) or isinstance(ep, bool) or ep < 0:
        problems.append(f"{where}.episode: expected a non-negative integer (the online "
                        f"episode from which the change holds), got {ep!r}")
        ep = 0
    elif experiment is not None and ep >= experiment.episodes:
        problems.append(f"{where}.episode: {ep} is not below experiment.episodes = "
                        f"{experiment.episodes}, so the change would never happen")
    lists = {key: _capability_list(ch.get(key, []), f"{where}.{key}", names, problems)
             for key in ("lose", "gain")}
    if not lists["lose"] and not lists["gain"]:
        problems.append(f"{where}: changes nothing; give lose = [...] and/or gain = [...]")
    both = set(lists["lose"]) & set(lists["gain"])
    if both:
        problems.append(f"{where}: {sorted(both)} both lost and gained")
    return PersonChange(ep, lists["lose"], lists["gain"])


def _capability_list(v: Any, where: str, names, problems: list[str]) -> tuple[str, ...]:
    if isinstance(v, str):
        v = [v]
    if not isinstance(v, list) or not all(isinstance(n, str) for n in v):
        problems.append(f"{where}: expected a list of capability names, got {v!r}")
        return ()
    unknown = [n for n in v if names and n not in names]
    if unknown:
        problems.append(f"{where}: unknown capabilit{'y' if len(unknown) == 1 else 'ies'} "
                        f"{unknown}; valid: {', '.join(names)}")
    return tuple(n for n in v if n not in unknown)


@attrs.frozen
class Component:
    name: str
    spec: ComponentSpec
    params: Any
    enabled: bool = True
    """Evidence sources only: ``false`` keeps the table in the config but leaves the source out."""
    weight: float = 1.0
    """Evidence sources only: tempering, the session multiplies the source's log-likelihood
    by it (``log post = log prior + sum_s w_s L_s``)."""
    bank: "BankBuilder | None" = None
    """Learners only: the learner's own kind of policy bank (the ``capframe_policy_bank``
    hook), ``None`` for the default one."""


def recommended_evidence() -> list[dict[str, Any]]:
    """The ``[[evidence]]`` of a config that names none: capframe's recommended estimator,
    outcome evidence at every step and policy evidence from learned choices only, tempered
    to a twentieth (docs/estimator.md measures why). The paper's estimator is ``[[evidence]] name = "policy"`` with
    ``variant = "paper"`` and ``repeats = "every"`` (``configs/*-paper.toml``)."""
    return [{"name": "outcome"},
            {"name": "policy", "repeats": "learned", "variant": "masked-combination",
             "temperature": 3.0, "weight": 0.05}]


FUSION_KEYS = ("enabled", "weight")
"""Keys every ``[[evidence]]`` table accepts, handled by the session for any source."""


def _fusion_controls(table: Any, path: str, problems: list[str]) -> tuple[Any, bool, float]:
    """Split the fusion keys off an ``[[evidence]]`` table: ``(rest, enabled, weight)``."""
    if not isinstance(table, Mapping):
        return table, True, 1.0
    rest = dict(table)
    enabled, weight = (rest.pop(key, default) for key, default in zip(FUSION_KEYS, (True, 1.0)))
    if not isinstance(enabled, bool):
        problems.append(f"{path}.enabled: expected true or false, got {enabled!r}")
        enabled = True
    if isinstance(weight, bool) or not isinstance(weight, (int, float)) or \
            not 0.0 < weight < float("inf"):
        problems.append(f"{path}.weight: expected a positive, finite number (1 = untempered; "
                        f"below 1 trusts the source less), got {weight!r}")
        weight = 1.0
    return rest, enabled, float(weight)


@attrs.frozen
class ExperimentConfig:
    seed: int
    experiment: ExperimentParams
    agent: AgentParams
    pretrain: PretrainParams
    task: Component
    learner: Component
    capability_model: Component
    evidence: tuple[Component, ...]
    person: Person = Person()
    """The online person, where they differ from pre-training's simulator."""
    source: str = ""
    raw: dict = attrs.field(factory=dict)
    """The TOML as read (for the manifest)."""


TOP_KEYS = ("seed", "experiment", "agent", "pretrain", "task", "learner", "capability_model",
            "evidence", "person")


def _component(registry: Registry, kind: str, table: Any, path: str, default: str | None,
               problems: list[str]) -> Component | None:
    if table is None:
        table = {} if default else None
    if table is None:
        problems.append(f"{path}: missing; add a [{path}] table with name = ... ")
        return None
    if not isinstance(table, Mapping):
        problems.append(f"{path}: expected a table, got {type(table).__name__}")
        return None
    table = dict(table)
    name = table.pop("name", default)
    if not isinstance(name, str):
        problems.append(f"{path}.name: expected a registered {kind} name (a string), "
                        f"got {name!r}; registered: {', '.join(registry.names(kind))}")
        return None
    try:
        spec = registry.get(kind, name)
    except (UnknownComponentError, PluginError) as exc:
        problems.append(f"{path}.name: {exc}")
        return None
    try:
        params = parse_attrs(spec.params, table, path)
    except ConfigError as exc:
        problems.extend(exc.problems)
        return None
    return Component(name, spec, params)


def _section(cls, data: Mapping, key: str, problems: list[str]):
    table = data.get(key, {})
    try:
        return parse_attrs(cls, table, key)
    except ConfigError as exc:
        problems.extend(exc.problems)
        return None


def config_from_mapping(data: Mapping[str, Any], registry: Registry | None = None,
                        source: str = "") -> ExperimentConfig:
    """Validate a parsed TOML document; raise :class:`ConfigError` with every problem."""
    if registry is None:
        from capframe.plugins import get_registry

        registry = get_registry()
    problems: list[str] = _top_level_problems(data)
    seed = data.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        problems.append(f"seed: expected a non-negative integer, got {seed!r}")
    experiment = _section(ExperimentParams, data, "experiment", problems)
    agent = _section(AgentParams, data, "agent", problems)
    pretrain = _section(PretrainParams, data, "pretrain", problems)
    task = _component(registry, "task", data.get("task"), "task", None, problems)
    learner = _component(registry, "learner", data.get("learner"), "learner", "tabular-q",
                         problems)
    if learner is not None:
        learner = attrs.evolve(learner, bank=registry.banks.get(learner.name))
    model = _component(registry, "capability-model", data.get("capability_model"),
                       "capability_model", "joint", problems)
    evidence = _evidence(registry, data.get("evidence", recommended_evidence()), experiment,
                         problems)
    probe = task.spec.factory(task.params) if task is not None else None  # one instance
    if probe is not None and experiment is not None:
        problems.extend(combination_problems(probe.capability_space, experiment))
    person = _person(data.get("person"), task, experiment, problems)
    if probe is not None:
        problems.extend(evidence_problems(evidence, probe))
        problems.extend(scale_problems(probe, task.name, model, evidence, experiment, pretrain,
                                       learner))
    if problems:
        raise ConfigError(problems, source=source or None)
    return ExperimentConfig(seed=seed, experiment=experiment, agent=agent, pretrain=pretrain,
                            task=task, learner=learner, capability_model=model,
                            evidence=tuple(evidence), person=person, source=source,
                            raw=dict(data))


def _top_level_problems(data: Mapping[str, Any]) -> list[str]:
    import difflib

    problems = []
    for key in data:
        if key not in TOP_KEYS:
            close = difflib.get_close_matches(key, TOP_KEYS, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            problems.append(f"{key}: unknown key; valid top-level keys: {', '.join(TOP_KEYS)}"
                            f"{hint}")
    return problems


def _evidence(registry: Registry, ev_tables: Any, experiment, problems: list[str]
              ) -> list[Component]:
    """The ``[[evidence]]`` array: each source with its fusion controls."""
    evidence = []
    if not isinstance(ev_tables, list):
        problems.append("evidence: expected an array of tables ([[evidence]] name = ...)")
        ev_tables = []
    for i, t in enumerate(ev_tables):
        t, enabled, weight = _fusion_controls(t, f"evidence[{i}]", problems)
        c = _component(registry, "evidence", t, f"evidence[{i}]", None, problems)
        if c is None:
            continue
        clash = [f.name for f in attrs.fields(c.spec.params) if f.name in FUSION_KEYS]
        if clash:
            problems.append(
                f"evidence[{i}].name: evidence source {c.name!r} ({c.spec.provider}) "
                f"declares parameter(s) {clash}, which every [[evidence]] table reserves "
                f"for the fusion controls ({', '.join(FUSION_KEYS)}); rename them")
            continue
        evidence.append(attrs.evolve(c, enabled=enabled, weight=weight))
    estimating = experiment is not None and any(a != "rl" for a in experiment.agents)
    if estimating and not evidence and not ev_tables:
        problems.append("evidence: empty, so the rlc agents would never update their estimate; "
                        "add [[evidence]] name = \"policy\" or run only agent \"rl\"")
    elif estimating and evidence and not any(c.enabled for c in evidence):
        problems.append("evidence: every source has enabled = false, so the rlc agents would "
                        "never update their estimate; enable one or run only agent \"rl\"")
    return evidence


def effective_config(cfg: ExperimentConfig) -> dict[str, Any]:
    """Everything that decides a run's results, defaults filled in: what ``--resume``
    compares (a key set to its default is the same config) and the manifest records.
    ``experiment.workers`` is left out: results do not depend on it."""
    experiment = attrs.asdict(cfg.experiment)
    experiment.pop("workers")

    def component(c: Component) -> dict[str, Any]:
        return {"name": c.name, **attrs.asdict(c.params)}

    return {
        "seed": cfg.seed,
        "experiment": experiment, "agent": attrs.asdict(cfg.agent),
        "pretrain": attrs.asdict(cfg.pretrain),
        "task": component(cfg.task), "learner": component(cfg.learner),
        "capability_model": component(cfg.capability_model),
        "evidence": [{**component(c), "fusion": {"enabled": c.enabled, "weight": c.weight}}
                     for c in cfg.evidence],
        "person": {
            "task": None if cfg.person.task_params is None
            else attrs.asdict(cfg.person.task_params),
            "changes": [attrs.asdict(c) for c in cfg.person.changes]},
    }


MAX_CONFIG_BYTES = 1 << 20
"""Largest config file read: a config is a few KB; a bigger file is the wrong file."""


def load_config(path: str | Path, registry: Registry | None = None,
                overrides: Mapping[str, Any] | None = None) -> ExperimentConfig:
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_CONFIG_BYTES:
            raise ConfigError(f"the file is {size:,} bytes; a config is a few KB of TOML, at "
                              f"most {MAX_CONFIG_BYTES:,} bytes (is this the right file?)",
                              source=str(path))
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read config: {exc}", source=str(path)) from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"not a text file: byte {exc.start} is not UTF-8; a config is a "
                          "TOML text file", source=str(path)) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML: {exc}", source=str(path)) from None
    problems = []
    for dotted, value in (overrides or {}).items():
        problem = _apply_override(data, dotted, value)
        if problem:
            problems.append(problem)
    if problems:
        raise ConfigError(problems, source=f"{path} (--set)")
    return config_from_mapping(data, registry, source=str(path))


def _apply_override(data: dict, dotted: str, value: Any) -> str | None:
    """Set ``a.b.c = value``; ``evidence.0.temperature`` (or ``evidence.temperature`` when
    there is one source) reaches into the ``[[evidence]]`` array. Returns a problem or None."""
    *parents, last = dotted.split(".")
    node: Any = data
    walked = []
    for p in parents:
        walked.append(p)
        if isinstance(node, list):
            if p.isascii() and p.isdigit() and int(p) < len(node):
                node = node[int(p)]
                continue
            return (f"--set {dotted}: {'.'.join(walked[:-1])} is an array of {len(node)} "
                    f"table(s); index it with 0..{len(node) - 1}, e.g. "
                    f"{'.'.join(walked[:-1])}.0.{last}")
        if not isinstance(node, dict):
            return f"--set {dotted}: {'.'.join(walked[:-1])} is not a table"
        if p not in node:
            if p == "evidence":
                node[p] = recommended_evidence()
            else:
                node[p] = {}
        node = node[p]
        if p == "evidence" and isinstance(node, list) and len(node) == 1 and \
                len(walked) == len(parents):
            node = node[0]  # evidence.key with a single source
    if isinstance(node, list):
        return f"--set {dotted}: {'.'.join(parents)} is an array; index it"
    if not isinstance(node, dict):
        return f"--set {dotted}: {'.'.join(parents)} is not a table"
    if isinstance(value, dict) and isinstance(node.get(last), dict):
        _merge(node[last], value)  # agent={threshold=0.3} sets threshold, keeps the rest
    else:
        node[last] = value
    return None


def _merge(table: dict, update: dict) -> None:
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(table.get(key), dict):
            _merge(table[key], value)
        else:
            table[key] = value
