"""Termination signals for the command line: SIGTERM and SIGHUP unwind a command like Ctrl-C.

Light on purpose (the entry module imports it before anything heavy).
"""

from __future__ import annotations

import contextlib
import os
import signal
from collections.abc import Iterator


class Terminated(BaseException):
    """SIGTERM or SIGHUP arrived: unwind like Ctrl-C, so temporary files are removed and worker
    processes stopped (a BaseException, so that no fallback mistakes it for a failure)."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


_PENDING: list[int] = []  # signals received while a command runs


def _raise_terminated(signum: int, frame: object) -> None:
    _PENDING.append(signum)
    if not _FORK["inside"]:  # inside a fork hook Python would ignore the exception: raise_if_terminated
        raise Terminated(signum)


def raise_if_terminated() -> None:
    """Raise :class:`Terminated` if a signal arrived, also one that came during a fork (its handler
    runs inside a fork hook, where Python would ignore an exception, so it only records it): call
    it before anything that cannot be undone, such as replacing a file."""
    if _PENDING:
        raise Terminated(_PENDING[0])


_TERMINATION_SIGNALS = tuple(getattr(signal, name) for name in ("SIGTERM", "SIGHUP") if hasattr(signal, name))
_FORK = {"hooked": False, "inside": False}


def _entering_fork() -> None:
    _FORK["inside"] = True


def _left_fork() -> None:
    _FORK["inside"] = False


@contextlib.contextmanager
def terminate_cleanly() -> Iterator[None]:
    """SIGTERM and SIGHUP raise :class:`Terminated` while a command runs (main thread only)."""
    previous = {}
    for sig in _TERMINATION_SIGNALS:
        try:
            previous[sig] = signal.signal(sig, _raise_terminated)
        except ValueError:  # not the main thread: leave signals alone
            break
    if previous and hasattr(os, "register_at_fork") and not _FORK["hooked"]:
        os.register_at_fork(before=_entering_fork, after_in_parent=_left_fork, after_in_child=_left_fork)
        _FORK["hooked"] = True
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
