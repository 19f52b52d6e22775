"""Progress of ``capframe run``, ``pretrain`` and ``sweep``: on a terminal a live display
(rich: the phase, jobs done, elapsed and time left); elsewhere (CI, pipes, a log file)
plain lines, the first job's at once (it carries the first estimate of the time left) and
then one every :data:`PLAIN_INTERVAL_S` seconds at most; ``--quiet``: nothing.

Every reporter has the same four calls: ``phase(name, total, done=0)`` starts a phase
(``total`` None: unknown), ``advance(n=1, note=None)`` counts finished jobs, ``log(msg)``
prints a message line (above the live display), ``close()`` ends it."""

from __future__ import annotations

import sys
import time

PLAIN_INTERVAL_S = 5.0
"""Without a terminal, at most one progress line this often (messages are never held)."""


def _left(elapsed: float, ran: int, remaining: int | None) -> str:
    """``, about 40 s left`` from this process's pace (``ran`` jobs in ``elapsed``)."""
    if not remaining or not ran or remaining <= 0:
        return ""
    return f", about {elapsed / ran * remaining:.0f} s left"


class Quiet:
    """No progress; messages (``log``) still go to ``write`` (default: stderr)."""

    def __init__(self, write=None):
        self.write = write

    def phase(self, name: str, total: int | None, done: int = 0) -> None:
        pass

    def advance(self, n: int = 1, note: str | None = None) -> None:
        pass

    def log(self, msg: str) -> None:
        if self.write is not None:
            self.write(msg)
        else:
            print(msg, file=sys.stderr, flush=True)

    def close(self) -> None:
        pass


class Plain(Quiet):
    """Lines on a stream (default stderr): ``online: 3/20 jobs done (12 s, about 40 s
    left)``. The time left counts from the phase's first job that this process ran, so
    jobs finished before (``--resume``) do not make it look faster."""

    def __init__(self, stream=None, interval: float = PLAIN_INTERVAL_S, clock=time.monotonic,
                 write=None):
        super().__init__(write)  # a callable taking a line, instead of the stream
        self.stream, self.interval, self.clock = stream, interval, clock
        self.name, self.total, self.done, self.start, self.last, self.ran = "", None, 0, 0.0, None, 0

    def _write(self, line: str) -> None:
        if self.write is not None:
            self.write(line)
        else:
            print(line, file=self.stream or sys.stderr, flush=True)

    def phase(self, name: str, total: int | None, done: int = 0) -> None:
        self.name, self.total, self.done, self.ran = name, total, done, 0
        self.start = self.clock()
        self.last = None

    def advance(self, n: int = 1, note: str | None = None) -> None:
        self.done += n
        self.ran += n
        now = self.clock()
        last_job = self.total is not None and self.done >= self.total
        if self.last is not None and now - self.last < self.interval and not last_job:
            return
        self.last = now
        elapsed = now - self.start
        of = f"/{self.total}" if self.total else ""
        rest = _left(elapsed, self.ran, None if self.total is None else
                     self.total - self.done)
        self._write(f"  {self.name}: {self.done}{of} done ({elapsed:.0f} s{rest})"
                    + (f"; last: {note}" if note else ""))

    def log(self, msg: str) -> None:
        self._write(msg)


class Live(Quiet):
    """A rich progress bar on a terminal (stderr)."""

    def __init__(self, stream=None):
        from rich.console import Console
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, SpinnerColumn,
                                   TextColumn, TimeElapsedColumn, TimeRemainingColumn)

        self.console = Console(file=stream or sys.stderr)
        self.bar = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                            MofNCompleteColumn(), TimeElapsedColumn(), TextColumn("left"),
                            TimeRemainingColumn(), TextColumn("{task.fields[note]}"),
                            console=self.console, transient=False)
        self.bar.start()
        self.task = None
        self.closed = False

    def phase(self, name: str, total: int | None, done: int = 0) -> None:
        if self.task is not None:
            self.bar.stop_task(self.task)
        self.task = self.bar.add_task(name, total=total, completed=done, note="")

    def advance(self, n: int = 1, note: str | None = None) -> None:
        if self.task is not None:
            self.bar.update(self.task, advance=n, note=note or "")

    def log(self, msg: str) -> None:
        self.bar.console.print(msg, markup=False, highlight=False)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.bar.stop()


def make_progress(quiet: bool = False, stream=None):
    """The reporter for this terminal: :class:`Live` on a TTY (where rich is installed),
    :class:`Plain` elsewhere, :class:`Quiet` with ``quiet``."""
    if quiet:
        return Quiet(lambda m: print(m, file=stream or sys.stderr, flush=True))
    stream = stream or sys.stderr
    if stream.isatty():
        try:
            return Live(stream)
        except ImportError:
            pass
    return Plain(stream)
