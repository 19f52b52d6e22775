"""What every kit shares: the report of its checks, the error a failed kit raises, and the
checks that apply to any kind of component."""

from __future__ import annotations

import contextlib
import random
import traceback
from collections.abc import Callable, Iterator

import attrs
import numpy as np

from capframe.errors import CapframeError


@attrs.frozen
class CheckResult:
    """One check of a kit: its name, whether it passed, and why not."""

    name: str
    passed: bool
    message: str = ""


class ConformanceError(AssertionError):
    """A component failed a conformance check (an AssertionError, so test runners show it as
    a failure; raised explicitly, so it survives ``python -O``). Raised by a kit, its
    message is the whole report (see :func:`render`) and :attr:`results` holds every check,
    passed or failed."""

    def __init__(self, message: str, results: tuple[CheckResult, ...] = ()):
        super().__init__(message)
        self.results = tuple(results)


def require(condition, message: str) -> None:
    if not condition:
        raise ConformanceError(message)


def describe(spec) -> str:
    """``task 'doorbell' (from my-plugin 0.1.0 (entry point ...))``: how messages name a
    component."""
    where = f" (from {spec.provider})" if getattr(spec, "provider", "?") != "?" else ""
    return f"{spec.kind} {spec.name!r}{where}"


def render(results, title: str = "") -> str:
    """The report of a kit run, one line per check (``ok`` or ``FAIL`` and, under a failed
    one, why): what ``capframe check`` prints."""
    failed = sum(not r.passed for r in results)
    lines = []
    if title:
        lines.append(f"{title}: {failed} of {len(results)} checks failed" if failed
                     else f"{title}: all {len(results)} checks passed")
    for r in results:
        lines.append(f"  {'ok  ' if r.passed else 'FAIL'}  {r.name}")
        if not r.passed:
            lines.extend(f"        {line}" for line in r.message.splitlines())
    return "\n".join(lines)


def _where(exc: BaseException) -> str:
    frames = traceback.extract_tb(exc.__traceback__)
    if not frames:
        return ""
    f = frames[-1]
    return f" (at {f.filename}:{f.lineno}, in {f.name})"


class Kit:
    """Runs a kit's checks in order, each to the end: a failed check does not hide the
    others. ``check(name, fn)`` runs ``fn()`` (which may return a longer name);
    :meth:`finish` returns the names of the passed checks, or raises
    :class:`ConformanceError` with the report of all of them. A :class:`CapframeError`
    (a malformed declaration, with its own message) ends the kit at once; any other exception
    fails its check, named with where it was raised."""

    def __init__(self, spec):
        self.title = describe(spec)
        self.results: list[CheckResult] = []

    def check(self, name: str, fn: Callable[[], str | None]) -> bool:
        try:
            longer = fn()
        except CapframeError:
            raise
        except ConformanceError as exc:
            self.results.append(CheckResult(name, False, str(exc)))
            return False
        except Exception as exc:  # noqa: BLE001 - the component's own bug, reported as such
            self.results.append(
                CheckResult(name, False, f"raised {type(exc).__name__}: {exc}{_where(exc)}"))
            return False
        self.results.append(CheckResult(longer or name, True))
        return True

    def prerequisite(self, name: str, fn: Callable[[], object]) -> None:
        """A step the other checks cannot do without (building the component): on failure
        the kit stops with the report so far. Reported only when it fails."""
        n = len(self.results)
        if self.check(name, fn):
            del self.results[n:]
        else:
            self.finish()

    def finish(self) -> list[str]:
        if any(not r.passed for r in self.results):
            raise ConformanceError(render(self.results, self.title), tuple(self.results))
        return [r.name for r in self.results]


def check_pickles(spec) -> None:
    """The factory and the params (class and defaults) pickle: worker processes receive
    every component by pickle."""
    from capframe.diagnostics import pickling_problems

    problems = pickling_problems(spec)
    require(not problems, "\n".join(problems))


PICKLES = "factory and params pickle (for worker processes)"


@contextlib.contextmanager
def no_global_random(what: str, instead: str = "context.rng (a seeded numpy Generator) or a "
                     "generator of your own seeded from a parameter") -> Iterator[None]:
    """Fails when the block draws from (or seeds) the global ``numpy.random`` or ``random``
    generator; the caller's global state is restored either way."""
    np_state, py_state = np.random.get_state(), random.getstate()
    try:
        yield
        np_after, py_after = np.random.get_state(), random.getstate()
    finally:
        np.random.set_state(np_state)
        random.setstate(py_state)
    np_used = not (np_after[0] == np_state[0] and np.array_equal(np_after[1], np_state[1])
                   and np_after[2:] == np_state[2:])
    for used, module in ((np_used, "numpy.random"), (py_after != py_state, "random")):
        require(not used,
                f"{what} uses the global {module} generator (its state changed), which "
                f"makes results depend on everything else the process does: draw from "
                f"{instead}")
