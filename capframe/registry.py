"""Named component records, their parameters, and lookup by name."""

from __future__ import annotations

import difflib
import types
import typing
from collections.abc import Callable, Mapping
from typing import Any

import attrs

from capframe.errors import ConfigError, PluginError, PluginPicklingError, UnknownComponentError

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
    provider: str = "?"
    """Filled in by the registry: ``distribution version (entry point)``."""

    def parse_params(self, mapping: Mapping[str, Any], path: str) -> Any:
        """Validate a config section; raise :class:`ConfigError` listing every problem."""
        return parse_attrs(self.params, mapping, path)

    def __getstate__(self) -> dict[str, Any]:
        # worker processes receive components by pickle: a lambda factory is refused here,
        # with the component's name and the fix, not deep in a pool as a bare PicklingError
        from capframe.diagnostics import pickling_problems

        problems = pickling_problems(self, instances=False)
        if problems:
            raise PluginPicklingError(problems)
        return {f.name: getattr(self, f.name) for f in attrs.fields(type(self))}

    def __setstate__(self, state: dict[str, Any]) -> None:
        for name, value in state.items():
            object.__setattr__(self, name, value)

    def build(self, params: Any = None, **kwargs) -> Any:
        if params is None:
            params = self.params()
        elif isinstance(params, Mapping):
            params = self.parse_params(params, self.name)
        return self.factory(params, **kwargs)


def _conflict_text(key: tuple[str, str], providers: list[str]) -> str:
    kind, name = key
    return (f"{kind} name {name!r} is claimed twice: by {' and by '.join(providers)}; "
            "uninstall one of them or rename a component")


class Registry:
    """Components by kind and name. Built by :func:`capframe.plugins.get_registry`."""

    def __init__(self) -> None:
        self._by_kind: dict[str, dict[str, ComponentSpec]] = {k: {} for k in KINDS}
        self.broken: list[tuple[str, str]] = []
        """``(provider, cause)`` of plugins that failed to load (reported when needed)."""
        self.conflicts: dict[tuple[str, str], list[str]] = {}
        """``(kind, name) -> providers`` of names claimed more than once (see :meth:`add`)."""
        self.banks: dict[str, Any] = {}
        """Learner name -> its :class:`~capframe.bank.BankBuilder`, for learners whose
        bank is not the default (the ``capframe_policy_bank`` hook)."""

    def add(self, spec: ComponentSpec, *, on_conflict: str = "raise") -> None:
        """Add a component. A name already taken in its kind raises :class:`PluginError`
        naming both providers (``on_conflict="raise"``), or (``"defer"``, what discovery
        does) is recorded: the name then stays unusable, :meth:`get` raises that error, and
        runs that do not need it are not affected."""
        if on_conflict not in ("raise", "defer"):
            raise ValueError(f"on_conflict must be 'raise' or 'defer', got {on_conflict!r}")
        table = self._by_kind[spec.kind]
        if spec.name in table:
            other = table[spec.name]
            key = (spec.kind, spec.name)
            providers = self.conflicts.get(key, [other.provider]) + [spec.provider]
            if on_conflict == "raise":
                raise PluginError(_conflict_text(key, providers))
            self.conflicts[key] = providers
            return
        table[spec.name] = spec

    def conflict_message(self, kind: str, name: str) -> str:
        return _conflict_text((kind, name), self.conflicts[(kind, name)])

    def names(self, kind: str) -> list[str]:
        return sorted(self._by_kind[kind])

    def all(self, kind: str | None = None) -> list[ComponentSpec]:
        kinds = KINDS if kind is None else (kind,)
        return [self._by_kind[k][n] for k in kinds for n in sorted(self._by_kind[k])]

    def get(self, kind: str, name: str) -> ComponentSpec:
        if kind not in self._by_kind:
            raise UnknownComponentError(f"unknown component kind {kind!r}; kinds: {list(KINDS)}")
        table = self._by_kind[kind]
        if (kind, name) in self.conflicts:
            raise PluginError(self.conflict_message(kind, name))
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
    from capframe.diagnostics import registration_problems

    hints = registration_problems()
    if hints:
        msg += "; plugins that register nothing: " + "; ".join(hints)
    return msg


# ----------------------------------------------------------------------------------------
# attrs-based validation of config sections
# ----------------------------------------------------------------------------------------


def _type_ok(value: Any, tp: Any) -> bool:
    origin = typing.get_origin(tp)
    if tp is Any or tp is None:
        return True
    if origin is typing.Union or origin is types.UnionType:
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


def _key_problems(cls: type, mapping: Mapping[str, Any], path: str) -> dict[str, str]:
    """``{key: problem}`` for every unknown key and wrong type in ``mapping``."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in attrs.fields(cls) if f.init}
    problems: dict[str, str] = {}
    for key, value in mapping.items():
        where = f"{path}.{key}" if path else key
        if key not in fields:
            msg = f"{where}: unknown key; valid keys: {', '.join(sorted(fields)) or '(none)'}"
            close = difflib.get_close_matches(key, list(fields), n=1)
            if close:
                msg += f" (did you mean {close[0]!r}?)"
            problems[key] = msg
            continue
        tp = hints.get(key, Any)
        if not _type_ok(value, tp):
            problems[key] = (
                f"{where}: expected {_type_name(tp)}, got {type(value).__name__} {value!r}")
    return problems


def attrs_problems(cls: type, mapping: Mapping[str, Any], path: str) -> list[str]:
    """Every problem of ``mapping`` as keyword arguments of attrs class ``cls``: unknown keys,
    wrong types, and values that fail their field's own validator (all at once, each with
    its dotted path)."""
    if not isinstance(mapping, Mapping):
        return [f"{path}: expected a table, got {type(mapping).__name__}"]
    mapping, renamed = _current_names(cls, mapping, path)
    problems = {**_key_problems(cls, mapping, path), **renamed}
    for f in attrs.fields(cls):
        if f.name not in mapping or f.name in problems or f.validator is None:
            continue
        value = _coerce(typing.get_type_hints(cls).get(f.name), mapping[f.name])
        if f.converter is not None:
            try:
                value = f.converter(value)
            except (TypeError, ValueError) as exc:
                problems[f.name] = f"{path}.{f.name}: {exc}"
                continue
        try:
            f.validator(None, f, value)
        except (TypeError, ValueError) as exc:
            problems[f.name] = f"{path}.{f.name}: {exc}"
        except Exception:  # noqa: BLE001 - a validator that reads other fields of the
            pass  # instance cannot run alone; the constructor runs it (parse_attrs)
    return list(problems.values())


def _current_names(cls: type, mapping: Mapping[str, Any], path: str
                   ) -> tuple[Mapping[str, Any], dict[str, str]]:
    """``mapping`` with the old names of renamed keys (a params class's ``renamed_keys``,
    ``{old: new}``) replaced by the new ones, and a problem for each key given twice."""
    renamed = getattr(cls, "renamed_keys", None) or {}
    if not any(k in mapping for k in renamed):
        return mapping, {}
    out, problems = {}, {}
    for key, value in mapping.items():
        new = renamed.get(key, key)
        if new != key and new in mapping:
            problems[new] = (f"{path}.{key}: the old name of {path}.{new}; "
                             f"give only {new!r}")
        out[new] = value
    return out, problems


def _coerce(tp: Any, value: Any) -> Any:
    return tuple(value) if typing.get_origin(tp) is tuple and isinstance(value, list) else value


def parse_attrs(cls: type, mapping: Mapping[str, Any], path: str) -> Any:
    """Build ``cls(**mapping)``, or raise :class:`ConfigError` listing every problem."""
    problems = attrs_problems(cls, mapping, path)
    if problems:
        raise ConfigError(problems)
    hints = typing.get_type_hints(cls)
    mapping, _ = _current_names(cls, mapping, path)
    kwargs = {k: _coerce(hints.get(k), v) for k, v in mapping.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:  # a check across fields (__attrs_post_init__)
        raise ConfigError([f"{path}: {exc}"]) from None
