"""Named component records, their parameters, and lookup by name."""

from __future__ import annotations

import difflib
import typing
from collections.abc import Callable, Mapping
from typing import Any

import attrs

from capframe.errors import ConfigError, PluginError, UnknownComponentError

KINDS = ("task", "learner", "evidence", "capability-model")

HOOK_FOR_KIND = {
    "task": "capframe_register_tasks",
    "learner": "capframe_register_learners",
    "evidence": "capframe_register_evidence_sources",
    "capability-model": "capframe_register_capability_models",
}


@attrs.define(frozen=True)
class NoParams:
    """A component without parameters."""


def _check_kind(instance, attribute, value):
    if value not in KINDS:
        raise ValueError(f"kind {value!r} is not one of {list(KINDS)}")


@attrs.frozen
class ComponentSpec:
    """One registered component: what a ``capframe_register_*`` hook returns a list of."""

    name: str = attrs.field(validator=attrs.validators.matches_re(r"^[a-z0-9][a-z0-9._-]*$"))
    """Registered name, used in configs (lower-case, digits, ``-``, ``_``, ``.``)."""
    kind: str = attrs.field(validator=_check_kind)
    """One of :data:`KINDS`."""
    factory: Callable[..., Any]
    """Builds the component; its signature is documented per hook in :mod:`capframe.hookspecs`."""
    params: type = NoParams
    """A frozen attrs class of the component's parameters (validated config section)."""
    description: str = ""
    """One line shown by ``capframe plugins``."""
    gym_id: str | None = None
    """For tasks: the gymnasium id (``capframe/Name-v0``)."""
    bank: Any = None
    """For learners whose policy bank is not one learner per combination (e.g. one
    capability-conditioned network): an object with ``pretrain(cfg, workers) -> PolicyBank``
    and ``load(cfg, path) -> PolicyBank``. ``None``: the default bank."""
    provider: str = "?"
    """Filled in by the registry: ``distribution version (entry point)``."""

    def parse_params(self, mapping: Mapping[str, Any], path: str) -> Any:
        """Validate a config section; raise :class:`ConfigError` listing every problem."""
        return parse_attrs(self.params, mapping, path)

    def build(self, params: Any = None, **kwargs) -> Any:
        if params is None:
            params = self.params()
        elif isinstance(params, Mapping):
            params = self.parse_params(params, self.name)
        return self.factory(params, **kwargs)


class Registry:
    """Components by kind and name. Built by :func:`capframe.plugins.get_registry`."""

    def __init__(self) -> None:
        self._by_kind: dict[str, dict[str, ComponentSpec]] = {k: {} for k in KINDS}
        self.broken: list[tuple[str, str]] = []
        """``(provider, cause)`` of plugins that failed to load (reported when needed)."""

    def add(self, spec: ComponentSpec) -> None:
        table = self._by_kind[spec.kind]
        if spec.name in table:
            other = table[spec.name]
            raise PluginError(
                f"{spec.kind} name {spec.name!r} is claimed twice: by {other.provider} and by "
                f"{spec.provider}; uninstall one of them or rename a component"
            )
        table[spec.name] = spec

    def names(self, kind: str) -> list[str]:
        return sorted(self._by_kind[kind])

    def all(self, kind: str | None = None) -> list[ComponentSpec]:
        kinds = KINDS if kind is None else (kind,)
        return [self._by_kind[k][n] for k in kinds for n in sorted(self._by_kind[k])]

    def get(self, kind: str, name: str) -> ComponentSpec:
        if kind not in self._by_kind:
            raise UnknownComponentError(f"unknown component kind {kind!r}; kinds: {list(KINDS)}")
        table = self._by_kind[kind]
        if name in table:
            return table[name]
        raise UnknownComponentError(unknown_name_message(kind, name, sorted(table), self.broken))


def unknown_name_message(kind: str, name: Any, known: list[str], broken=()) -> str:
    msg = f"unknown {kind} {name!r}; registered {kind} names: {', '.join(known) or '(none)'}"
    close = difflib.get_close_matches(str(name), known, n=1)
    if close:
        msg += f" (did you mean {close[0]!r}?)"
    if broken:
        msg += "; plugins that failed to load: " + "; ".join(f"{p}: {c}" for p, c in broken)
    return msg


# ----------------------------------------------------------------------------------------
# attrs-based validation of config sections
# ----------------------------------------------------------------------------------------


def _type_ok(value: Any, tp: Any) -> bool:
    origin = typing.get_origin(tp)
    if tp is Any or tp is None:
        return True
    if origin is typing.Union or (origin is not None and str(origin) == "<class 'types.UnionType'>"):
        return any(_type_ok(value, a) for a in typing.get_args(tp))
    if tp is type(None):
        return value is None
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            return False
        args = [a for a in typing.get_args(tp) if a is not Ellipsis]
        return all(_type_ok(v, args[0]) for v in value) if args else True
    if origin is dict or tp is dict:
        return isinstance(value, dict)
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if isinstance(tp, type):
        return isinstance(value, tp)
    return True


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def attrs_problems(cls: type, mapping: Mapping[str, Any], path: str) -> list[str]:
    """Every unknown key and wrong type in ``mapping`` for attrs class ``cls``."""
    problems: list[str] = []
    if not isinstance(mapping, Mapping):
        return [f"{path}: expected a table, got {type(mapping).__name__}"]
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in attrs.fields(cls) if f.init}
    for key, value in mapping.items():
        where = f"{path}.{key}" if path else key
        if key not in fields:
            msg = f"{where}: unknown key; valid keys: {', '.join(sorted(fields)) or '(none)'}"
            close = difflib.get_close_matches(key, list(fields), n=1)
            if close:
                msg += f" (did you mean {close[0]!r}?)"
            problems.append(msg)
            continue
        tp = hints.get(key, Any)
        if not _type_ok(value, tp):
            problems.append(
                f"{where}: expected {_type_name(tp)}, got {type(value).__name__} {value!r}"
            )
    return problems


def parse_attrs(cls: type, mapping: Mapping[str, Any], path: str) -> Any:
    problems = attrs_problems(cls, mapping, path)
    if problems:
        raise ConfigError(problems)
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for k, v in mapping.items():
        if typing.get_origin(hints.get(k)) is tuple and isinstance(v, list):
            v = tuple(v)
        kwargs[k] = v
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        # report every field that fails its own validator, each with its dotted path
        problems = []
        for f in attrs.fields(cls):
            if f.name in kwargs and f.validator is not None:
                try:
                    f.validator(None, f, kwargs[f.name])
                except (TypeError, ValueError) as field_exc:
                    problems.append(f"{path}.{f.name}: {field_exc}")
        raise ConfigError(problems or [f"{path}: {exc}"]) from None
