"""Worker processes that never outlive their parent, and a clean stop on SIGTERM/SIGINT.

* :func:`stop_on_signals`: in the main process, SIGTERM and SIGINT raise :class:`Interrupted`
  (a ``BaseException``, so no ``except Exception`` in a plugin swallows it) wherever the run
  is; the caller stops its pool and exits with a one-line message.
* :class:`Pool`: a process pool whose workers ignore SIGINT (a Ctrl-C reaches the parent
  alone), die with the parent (each watches its parent's pid and exits when it is gone,
  even after a ``kill -9``), and are terminated when the pool is closed on an error; none
  stops in the middle of :func:`uninterrupted` (a part being written).
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from typing import Any

PARENT_POLL_S = 0.2
"""How often a worker checks that its parent is alive."""
JOIN_TIMEOUT_S = 5.0
"""How long a stopped pool waits for a terminated worker before killing it."""


class Interrupted(BaseException):
    """The run received SIGTERM or SIGINT."""

    def __init__(self, signum: int):
        self.signum = signum
        super().__init__(signal.Signals(signum).name)

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


@contextlib.contextmanager
def stop_on_signals():
    """Within the block, SIGTERM and SIGINT raise :class:`Interrupted` (main thread only;
    elsewhere the block runs with the handlers as they were)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        if getattr(_in_section, "active", False):
            _deferred.append(signum)  # raised when the part being written is whole
            return
        raise Interrupted(signum)

    old = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGINT)}
    _deferred.clear()
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        _deferred.clear()


_WRITING = threading.Lock()
_IN_WORKER = False
"""Set in worker processes (:func:`_start_worker`)."""
_SIGNALS = (signal.SIGTERM, signal.SIGINT)
_deferred: list[int] = []
"""Signals that came while the main thread was in :func:`uninterrupted`."""
_in_section = threading.local()


@contextlib.contextmanager
def uninterrupted():
    """A block that SIGTERM, SIGINT and a parent's death wait for (writing one trial's
    files: it takes milliseconds), so that a stopped run leaves only complete parts. In a
    worker, SIGTERM is blocked in every thread and a waiter thread that takes it waits for
    this block; in the main process the signals are blocked meanwhile, and under
    :func:`stop_on_signals` the handler defers them to the end of the block."""
    # in a worker SIGTERM is blocked in every thread (a waiter thread takes it and waits
    # for this lock), so only the lock is needed there
    main = threading.current_thread() is threading.main_thread() and not _IN_WORKER
    with _WRITING:
        if main:
            signal.pthread_sigmask(signal.SIG_BLOCK, _SIGNALS)
            _in_section.active = True
        try:
            yield
        finally:
            if main:
                _in_section.active = False
                signal.pthread_sigmask(signal.SIG_UNBLOCK, _SIGNALS)  # delivered now
    if main and _deferred:
        signum = _deferred[0]
        _deferred.clear()
        raise Interrupted(signum)


def _watch_parent(parent: int) -> None:
    signal.pthread_sigmask(signal.SIG_BLOCK, _SIGNALS)  # signals go to the main thread
    while True:
        if os.getppid() != parent:
            with _WRITING:  # never in the middle of a part
                os._exit(1)  # the parent is gone: nobody will read what this worker makes
        threading.Event().wait(PARENT_POLL_S)


def _await_sigterm() -> None:
    signal.sigwait({signal.SIGTERM})
    with _WRITING:  # never in the middle of a part
        os._exit(128 + signal.SIGTERM)


def _start_worker(initializer, initargs) -> None:
    global _IN_WORKER
    _IN_WORKER = True
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # blocked before any other thread exists (torch's, BLAS's), so every thread inherits
    # it and only the waiter takes a SIGTERM
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
    threading.Thread(target=_await_sigterm, daemon=True).start()
    # the process that started this one: the run's (fork), or a forkserver that exits with
    # it (forkserver, the default on Linux from Python 3.14)
    parent = os.getppid()
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()
    if initializer is not None:
        initializer(*initargs)


class Pool:
    """``with Pool(n, init, args) as pool: for r in pool.map(fn, jobs): ...``: results in
    job order. Leaving the block by an exception (``Interrupted`` included) terminates the
    workers at once; a job half done leaves nothing (parts are written atomically)."""

    def __init__(self, workers: int, initializer: Callable | None = None,
                 initargs: tuple = (), mp_context=None):
        self._ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp_context,
                                       initializer=_start_worker,
                                       initargs=(initializer, initargs))

    def map(self, fn: Callable, jobs: Iterable[Any]) -> Iterator[Any]:
        # not Executor.map: closing its iterator cancels the pending futures, which races
        # with the executor marking them broken once terminate() has stopped the workers
        # (CPython 3.11 then prints an InvalidStateError traceback from its thread)
        futures = [self._ex.submit(fn, j) for j in jobs]
        for f in futures:
            yield f.result()

    def submit(self, fn: Callable, job: Any):
        """One job: its ``concurrent.futures.Future``."""
        return self._ex.submit(fn, job)

    def __enter__(self) -> "Pool":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self._ex.shutdown(wait=True)
        else:
            self.terminate()

    def terminate(self) -> None:
        processes = list(getattr(self._ex, "_processes", {}).values())
        for p in processes:
            if p.is_alive():
                p.terminate()
        for p in processes:
            p.join(JOIN_TIMEOUT_S)
            if p.is_alive():
                p.kill()
                p.join()
        # not cancel_futures: the executor marks what is pending broken once its workers
        # are gone (cancelling too races with that in CPython 3.11, a thread traceback)
        self._ex.shutdown(wait=True)


def map_jobs(fn: Callable, jobs: list, workers: int, initializer: Callable | None = None,
             initargs: tuple = ()) -> Iterator[Any]:
    """``fn`` over ``jobs`` in order: in this process when one worker (or one job) is
    enough, else in a :class:`Pool`."""
    if workers <= 1 or len(jobs) <= 1:
        if initializer is not None:
            initializer(*initargs)
        for j in jobs:
            yield fn(j)
        return
    with Pool(min(workers, len(jobs)), initializer, initargs) as pool:
        yield from pool.map(fn, jobs)
