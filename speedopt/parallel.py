"""How worker processes start: one policy for every process pool (the sweep, the re-timing).

:func:`start_context` forks when this process runs a single thread and the platform can fork,
and otherwise uses a fork server (or spawn where there is none):

* fork copies only the calling thread.  A lock another thread holds at that moment (a progress
  bar's monitor thread, a host application's or Dask's threads, a logging handler) stays held
  forever in the child, which then deadlocks on it; that is when fork is unsafe.  With one
  thread no other thread can hold a lock, and fork is the cheapest start: no interpreter
  start-up or imports, and the parent's built (and compiled) CasADi dynamics come along.
  ``threading.active_count`` sees Python threads only; the native thread pools of the numeric
  libraries (OpenBLAS) re-initialise themselves in a forked child.
* a fork server is a clean single-threaded process, started once, that forks each worker:
  safe whatever threads the caller runs; ``preload`` modules are imported in it once, so
  workers start with the heavy imports done.
* spawn starts a fresh interpreter per worker (Windows, and wherever no fork server exists).

Results never depend on the start method: workers compute the same floating-point operations.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # (imported where a pool starts: a run without workers does not load them)
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing.context import BaseContext


def start_context(preload: Sequence[str] = ()) -> BaseContext:
    """The multiprocessing context for a new pool: fork if this process runs one thread and
    fork exists, else forkserver (preloading the ``preload`` modules), else spawn."""
    import multiprocessing

    methods = multiprocessing.get_all_start_methods()
    if "fork" in methods and threading.active_count() == 1:
        return multiprocessing.get_context("fork")
    ctx = multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")
    if ctx.get_start_method() == "forkserver" and preload:
        ctx.set_forkserver_preload(list(preload))
    return ctx


def process_pool(jobs: int, preload: Sequence[str] = (), initializer: Callable[..., Any] | None = None,
                 initargs: tuple = ()) -> ProcessPoolExecutor:
    """A pool of ``jobs`` worker processes started by :func:`start_context`."""
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=jobs, mp_context=start_context(preload), initializer=initializer,
                               initargs=initargs)
