"""What a config asks of its task, checked before anything runs: combinations named, what
each evidence source needs, and whether the estimator fits the task's ``k``."""

from __future__ import annotations

from types import SimpleNamespace

from capframe.bank import bank_combinations
from capframe.capabilities import MAX_EXACT_CAPABILITIES
from capframe.errors import ConfigError
from capframe.factors import DENSE_LIMIT, gives_factors

MAX_SAMPLED_PERSONS = 100_000
"""The most persons ``experiment.persons`` samples."""

EVERY_PERSON_LIMIT = 4096
"""``experiment.persons = 0`` runs every combination: refused beyond this many."""


def combination_problems(space, experiment) -> list[str]:
    problems = []
    valid = ", ".join(space.combination_names) if space.k <= 6 else \
        f"capability names joined by '+' (or 'none') from {', '.join(space.names)}"
    for field in ("combinations", "plot_combinations"):
        for c in getattr(experiment, field):
            try:
                space.combination_index(c)
            except ConfigError:
                problems.append(f"experiment.{field}: unknown combination {c!r}; valid: "
                                f"{valid}")
    return problems


def evidence_problems(evidence, probe) -> list[str]:
    """What a source needs of the task (``probe``, an instance), checked before anything
    runs: a source with ``config_problems(task)`` lists what the task lacks (e.g. a
    transition model)."""
    problems = []
    for i, c in enumerate(evidence):
        if not c.enabled:
            continue
        check = getattr(c.spec.params, "config_problems", None)
        if check is None:
            continue
        problems.extend(f"evidence[{i}] ({c.name}): {p}" for p in check(c.params, probe))
    return problems


def scale_problems(probe, task_name: str, model, evidence, experiment, pretrain,
                   learner=None) -> list[str]:
    """Whether the capability model, the evidence, the bank and the persons fit ``k``: the
    model's own ``config_problems(task)`` (the exact joint beyond its ``k``), sources that
    enumerate ``2**k`` combinations under a factored model at large ``k``, a source that
    needs a policy per combination with a designed bank, and the number of persons."""
    space = probe.capability_space
    k, problems = space.k, []
    check = getattr(model.spec.params, "config_problems", None) if model is not None else None
    if check is not None:
        problems.extend(f"capability_model ({model.name}): {p}"
                        for p in check(model.params, probe))
    factored = model is not None and getattr(model.params, "factored", False)
    own_bank = getattr(learner, "bank", None) if learner is not None else None
    if own_bank is not None:  # a learner with its own kind of bank (dqn-conditioned)
        check_bank = getattr(own_bank, "config_problems", None)
        if check_bank is not None and pretrain is not None:
            problems.extend(check_bank(SimpleNamespace(evidence=evidence, pretrain=pretrain),
                                       space))
    designed = own_bank is None and pretrain is not None and \
        bank_combinations(pretrain.combinations, space, probe.requirement_matrix) is not None
    if factored and k > DENSE_LIMIT and not getattr(probe, "has_factored_outcomes", False):
        problems.append(f"task {task_name!r} does not declare has_factored_outcomes, so what "
                        f"follows an action may depend on all {k} capabilities and no "
                        "evidence factors over C(a) alone; the factored model needs that at "
                        f"k > {DENSE_LIMIT} (docs/plugins.md: the task kit checks it)")
    for i, c in enumerate(evidence):
        if not c.enabled:
            continue
        if factored and k > DENSE_LIMIT and not _source_gives_factors(c):
            problems.append(f"evidence[{i}] ({c.name}): scores all 2**{k} combinations; the "
                            f"factored model takes such a source up to k = {DENSE_LIMIT}. "
                            "Use sources that give factors over C(a), such as \"outcome\"")
        bank_check = getattr(c.params, "designed_bank_problems", None)
        if designed and bank_check is not None:
            problems.extend(f"evidence[{i}] ({c.name}): {p}" for p in bank_check(probe))
        if designed and needs_every_policy(c):
            problems.append(
                f"evidence[{i}] ({c.name}): scores every combination's pre-trained policy, "
                f"and this bank is designed (pretrain.combinations = "
                f"{pretrain.combinations!r} at k = {k}: policies for the persons that cover "
                "each action's requirements, not all 2**k). Set combinations = \"local\" "
                "on the source (k + 1 policies per batch), leave it out, or set "
                f"pretrain.combinations = \"all\" (k <= {MAX_EXACT_CAPABILITIES})")
    if own_bank is None and pretrain is not None and pretrain.combinations == "all" and \
            k > MAX_EXACT_CAPABILITIES:
        problems.append(f"pretrain.combinations = \"all\": 2**{k} policies at k = {k}; use "
                        "\"designed\" (or \"auto\")")
    problems.extend(_person_problems(experiment, space))
    return problems


def _source_gives_factors(evidence) -> bool:
    """Whether a config's ``[[evidence]]`` entry gives factors: its class has
    ``log_likelihood_factors`` and its parameters do not turn them off (the policy
    source's ``gives_factors``, true with ``combinations = "local"``)."""
    factory = evidence.spec.factory
    return isinstance(factory, type) and gives_factors(factory) and \
        getattr(evidence.params, "gives_factors", True)


def needs_every_policy(evidence) -> bool:
    """Whether a config's ``[[evidence]]`` entry scores every combination's policy: its
    parameters' ``needs_every_policy`` (an attribute or a property of the instance)."""
    params = getattr(evidence, "params", None)
    value = getattr(params, "needs_every_policy", None) if params is not None else None
    if value is None:  # an entry without parsed parameters: its class's attribute
        value = getattr(evidence.spec.params, "needs_every_policy", False)
    return value if isinstance(value, bool) else True


def _person_problems(experiment, space) -> list[str]:
    """``experiment.persons`` against ``combinations`` and the ``2**k`` there are."""
    problems: list[str] = []
    k = space.k
    if experiment is not None and experiment.combinations and experiment.persons:
        problems.append("experiment: persons and combinations both given; name the persons "
                        "(combinations) or sample them (persons), not both")
    if experiment is not None and not experiment.combinations:
        if experiment.persons > MAX_SAMPLED_PERSONS:
            problems.append(f"experiment.persons = {experiment.persons:,}: at most "
                            f"{MAX_SAMPLED_PERSONS:,} sampled persons (each runs "
                            "experiment.trials trials)")
        elif experiment.persons > space.n_combinations:
            problems.append(f"experiment.persons = {experiment.persons}: only "
                            f"{space.n_combinations} distinct persons at k = {k}")
        elif not experiment.persons and space.n_combinations > EVERY_PERSON_LIMIT:
            problems.append(f"experiment: every one of 2**{k} persons would run; set "
                            "experiment.persons = N to sample N of them (or name them in "
                            "experiment.combinations)")
    return problems
