"""Stopping on SIGTERM (what Slurm, Kubernetes and Ray send before SIGKILL, and what ``kill`` sends) and Ctrl-C.

Every capcli command ends a SIGTERM the same way: one line on stderr, exit ``EXIT_CODE`` (143 =
128 + SIGTERM; docs/cluster.md says why), never a traceback; Ctrl-C the same with 130. How:

- ``raising()`` (evaluate, report, and train until its jobs start): SIGTERM raises ``Terminated``, a
  ``KeyboardInterrupt``, so it takes every cleanup path Ctrl-C takes (a temporary episode file
  removed, a half-built report folder dropped). Ctrl-C raises it too (exit 130), so that ``received()``
  knows it: a Ctrl-C landing inside a library can come out as the library's own error (matplotlib's
  "Invalid bounding box"), which the command then still ends as an interrupt.
- ``deferred(...)`` (a training job, and a sweep's parent while its jobs run): SIGTERM and Ctrl-C only
  record the request, and write ``write`` (the sweep's stop file) for jobs in other processes. The
  training loop asks ``requested()`` at every update boundary, writes a checkpoint there and stops
  (within one update). Nothing is raised in the middle of a library (an exception landing inside
  TensorBoard's writer queue used to hang ``close``). A second signal raises ``Terminated`` at once.

``requested()`` is also true when a watched stop file exists, or when the process a job watches as its
parent (a joblib sweep's ``capcli train``) is gone: a job never trains on for a sweep that was stopped
or killed.
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import FrameType
from typing import Any

EXIT_CODE = 128 + signal.SIGTERM
"""143: the status a shell, Slurm and Kubernetes report for a process ended by SIGTERM."""
STOP_FILE = "stop"
"""Name of the marker a sweep's parent writes in its Hydra folder when it is told to stop."""


class Terminated(KeyboardInterrupt):
    """A stop signal, raised where the process was (``raising``) or on a second signal (``deferred``);
    ``exit_code`` is 128 + the signal."""

    def __init__(self, message: str = "stopped by SIGTERM", exit_code: int = EXIT_CODE) -> None:
        super().__init__(message)
        self.exit_code = exit_code


_signals: list[int] = []
_deferred = 0
_write: list[Path] = []
_watch: list[Path] = []
_parent: list[int] = []


def received() -> int | None:
    """The first stop signal this process received (``signal.SIGTERM`` or ``signal.SIGINT``), or None."""
    return _signals[0] if _signals else None


def how(sig: int | None = None) -> str:
    """How a run was stopped, for messages: 'stopped by SIGTERM', 'interrupted' (Ctrl-C), or, for a job that
    only saw its sweep's stop file or its parent end, 'stopped with its sweep'."""
    sig = received() if sig is None else sig
    if sig == signal.SIGTERM:
        return "stopped by SIGTERM"
    if sig == signal.SIGINT:
        return "interrupted"
    return "stopped with its sweep"


def exit_code() -> int:
    """What a process that stopped on request exits with: 128 + its signal (143 when it only saw a stop file)."""
    return 128 + (received() or signal.SIGTERM)


def requested() -> bool:
    """Whether this process should stop at its next safe point: a stop signal received, a watched stop file
    written, or a watched parent gone."""
    if _signals:
        return True
    if any(path.exists() for path in _watch):
        return True
    return bool(_parent) and os.getppid() != _parent[-1]


def _write_stop_file(path: Path) -> None:
    try:
        path.write_text(f"signal {received()} to pid {os.getpid()}\n")
    except OSError:
        pass


def _handler(signum: int, frame: object) -> None:
    _signals.append(signum)
    for path in _write:
        _write_stop_file(path)
    if _deferred == 0 or len(_signals) > 1:
        raise Terminated(how(signum), 128 + signum)


_NOT_INSTALLED = object()


_Handler = Callable[[int, FrameType | None], Any] | int
"""What ``signal.signal`` takes and ``getsignal`` gives back (a function, SIG_DFL or SIG_IGN)."""


def _install(signals: tuple[int, ...]) -> dict[int, _Handler]:
    """Route ``signals`` to ``_handler``; returns what to restore (nothing off the main thread, where Python
    cannot set handlers: a job run in a thread is stopped by its process's own handling)."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    previous: dict[int, _Handler] = {}
    for sig in signals:
        old = signal.getsignal(sig)
        if sig == signal.SIGINT and old is signal.SIG_IGN:
            continue  # started in the background with Ctrl-C ignored: keep it ignored
        signal.signal(sig, _handler)
        previous[sig] = signal.SIG_DFL if old is None else old
    return previous


def _restore(previous: dict[int, _Handler]) -> None:
    for sig, handler in previous.items():
        signal.signal(sig, handler)


@contextmanager
def raising() -> Iterator[None]:
    """Inside: SIGTERM and Ctrl-C raise ``Terminated`` where the process is."""
    previous = _install((signal.SIGTERM, signal.SIGINT))
    try:
        yield
    finally:
        _restore(previous)


@contextmanager
def postponed() -> Iterator[None]:
    """Inside: a stop signal is only recorded, and is raised as ``Terminated`` when the block ends (where the
    process raises on signals at all). For the lines that create a temporary file and keep its name: a signal
    between the two, even one landing inside ``tempfile.mkstemp``, would leave a file nobody removes."""
    global _deferred
    before = len(_signals)
    _deferred += 1
    try:
        yield
    finally:
        _deferred -= 1
    if _deferred == 0 and len(_signals) > before:
        raise Terminated(how(_signals[-1]), 128 + _signals[-1])


@contextmanager
def deferred(write: Path | None = None, watch: Path | None = None, parent: int | None = None,
             keep: bool = False) -> Iterator[None]:
    """Inside: SIGTERM or Ctrl-C sets ``requested()`` (and writes ``write``); a second one raises ``Terminated``.

    ``watch``: a stop file whose existence also means stop. ``parent``: a pid whose end also means stop.
    ``keep``: stay deferred after the block (a joblib worker between jobs must survive a signal that the
    whole process group gets, so the job it runs next can say it was not started)."""
    global _deferred
    previous = _install((signal.SIGTERM, signal.SIGINT))
    _deferred += 1
    if write is not None:
        _write.append(write)
        if _signals:  # a signal before this block still reaches the jobs
            _write_stop_file(write)
    if watch is not None and not (keep and watch in _watch):
        _watch.append(watch)
    if parent is not None and not (keep and parent in _parent):
        _parent.append(parent)
    try:
        yield
    finally:
        if not keep:
            _deferred -= 1
            if write is not None:
                _write.remove(write)
            if watch is not None:
                _watch.remove(watch)
            if parent is not None:
                _parent.remove(parent)
            _restore(previous)
