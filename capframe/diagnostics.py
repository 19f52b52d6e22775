"""Diagnoses of the mistakes a plugin author makes, each as a message that names the plugin,
the field and the likely fix. Nothing here runs at import; each function only reads."""

from __future__ import annotations

import difflib
import functools
import pickle
import sys
import types
from pathlib import Path

GROUP = "capframe"
HOOK_PREFIX = "capframe_register_"


def comma_hint(value) -> str | None:
    """For a string given where a tuple of names is expected (``("reach_high")``, which is
    the string itself): the hint at the missing comma; ``None`` for anything else."""
    if isinstance(value, str):
        return (f"got the string {value!r}; a one-element tuple needs a trailing comma: "
                f"({value!r},)")
    return None


# --- pickling: worker processes receive every component by pickle --------------------------


def _by_reference(obj) -> list:
    """The parts of ``obj`` that pickle by reference (functions, classes), the part a lambda
    or a local definition breaks; a partial is looked into."""
    if isinstance(obj, functools.partial):
        return _by_reference(obj.func) + [x for a in (*obj.args, *obj.keywords.values())
                                          for x in _by_reference(a)]
    if isinstance(obj, (types.FunctionType, types.BuiltinFunctionType, types.MethodType, type)):
        return [obj]
    return []


def _name(obj) -> str:
    return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', repr(obj))}"


def pickling_problems(spec, *, instances: bool = True) -> list[str]:
    """Why ``spec``'s factory or params would not reach a worker process: one message per
    part that does not pickle (a lambda, a nested function, a class defined in a function).
    ``instances``: also pickle the default params (slower; what the kits do)."""
    what = f"{spec.kind} {spec.name!r}"
    if getattr(spec, "provider", "?") != "?":
        what += f" (from {spec.provider})"
    problems = []
    for field, obj, fix in (
            ("factory", spec.factory, "define the factory with `def` at module level (not a "
                                      "lambda or a function inside a function)"),
            ("params", spec.params, "define the params class at module level")):
        for part in _by_reference(obj):
            try:
                pickle.dumps(part)
            except Exception as exc:  # noqa: BLE001 - PicklingError, AttributeError, ...
                problems.append(
                    f"{what}: ComponentSpec.{field} {_name(part)} cannot be pickled "
                    f"({type(exc).__name__}: {exc}), and worker processes receive every "
                    f"component by pickle: {fix}")
    if instances and not problems:
        try:
            params = spec.params()
        except Exception:  # noqa: BLE001 - not this check's business (the kit builds it too)
            return problems
        try:
            pickle.dumps(params)
        except Exception as exc:  # noqa: BLE001
            problems.append(f"{what}: its default params {params!r} cannot be pickled "
                            f"({type(exc).__name__}: {exc}): keep the params' fields to "
                            "plain values and module-level objects")
    return problems


# --- registration that never happens ---------------------------------------------------------


def unmarked_hooks(module, label: str = "") -> list[str]:
    """Functions of ``module`` named ``capframe_register_*`` without the
    ``@capframe.hookimpl`` marker: pluggy ignores them, so they register nothing."""
    out = []
    for name, fn in sorted(vars(module).items()):
        if (name.startswith(HOOK_PREFIX) and callable(fn)
                and not hasattr(fn, f"{GROUP}_impl")):
            out.append(f"{module.__name__}.{name}(){label} has no @capframe.hookimpl "
                       f"decorator, so capframe never calls it: decorate it with "
                       f"@capframe.hookimpl")
    return out


def _entry_points(group: str | None = None):
    from importlib import metadata

    try:
        eps = metadata.entry_points()
    except Exception:  # noqa: BLE001 - a broken distribution on the path: no diagnosis
        return []
    groups = [group] if group else sorted(eps.groups)
    return [ep for g in groups for ep in eps.select(group=g)]


def _dist(ep) -> str:
    d = getattr(ep, "dist", None)
    return f"{d.name} {d.version}" if d is not None else "?"


def unmarked_entry_point_hooks() -> list[str]:
    """:func:`unmarked_hooks` of every module of the ``capframe`` entry-point group that is
    already imported (discovery imports them)."""
    out = []
    for ep in _entry_points(GROUP):
        module = sys.modules.get(getattr(ep, "module", ep.value.split(":")[0]))
        if module is not None:
            out += unmarked_hooks(module, f" (entry point {ep.name} = {ep.value} of "
                                          f"{_dist(ep)})")
    return out


def misspelled_groups() -> list[str]:
    """Entry points in a group whose name looks like ``capframe`` but is not it
    (``capfame``, ``Capframe``, ``capframe.tasks``): capframe reads only ``capframe``."""
    out = []
    for ep in _entry_points():
        group = ep.group
        if group == GROUP:
            continue
        close = difflib.get_close_matches(group.lower(), [GROUP], n=1, cutoff=0.8)
        if close or group.lower().startswith(GROUP):
            out.append(f"distribution {_dist(ep)} declares entry point {ep.name} = "
                       f"{ep.value} in the group {group!r}, which capframe does not read: "
                       f"did you mean {GROUP!r}? ([project.entry-points.{GROUP}] in its "
                       "pyproject.toml; reinstall it after the fix)")
    return out


def registration_problems() -> list[str]:
    """Why a plugin's components may be missing: hooks without the marker, entry points in a
    misspelled group."""
    return unmarked_entry_point_hooks() + misspelled_groups()


# --- a folder named capframe that shadows the package ----------------------------------------


def shadowing_problem() -> str | None:
    """When ``import capframe`` found a folder without ``__init__.py`` (a clone of the
    repository named ``capframe`` in the working directory, say) instead of the installed
    package: what happened and what to do; ``None`` otherwise."""
    pkg = sys.modules.get(GROUP)
    if pkg is None or getattr(pkg, "__file__", None) is not None:
        return None
    folders = [str(p) for p in getattr(pkg, "__path__", [])]
    real = Path(__file__).resolve().parent
    return (f"'import capframe' found the folder {', '.join(folders) or '?'}, which shadows "
            f"the installed capframe package ({real}): a folder named capframe (a clone of "
            "the repository?) in the working directory or on sys.path is imported instead. "
            "Run from another directory, or rename that folder")
