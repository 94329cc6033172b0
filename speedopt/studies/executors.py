"""Executors of a sweep's tasks: in this process, in a local process pool, or on a Dask cluster.

Each runs ``fn`` over picklable tasks and yields ``(index, result)`` as results arrive; the
sweep puts rows back in task order, so the rows do not depend on the executor.  CasADi objects
cannot be pickled: a worker builds its functions from the machine (or inherits them when
forked) and keeps them through the cached :func:`speedopt.dynamics.dynamics_for`.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import replace
from typing import Any, Protocol

from ..blas import single_threaded_blas
from ..errors import SpeedoptError
from ..parallel import start_context
from ..paths import ToolPath, load_path

SWEEP_MODULE = "speedopt.studies.sweep"  # what a fork server preloads: the tasks' code and its imports

_PATHS: dict[str, ToolPath] = {}


def cached_path(spec: str | ToolPath) -> ToolPath:
    """Paths by spec, loaded once per process (G-code parsing is not free)."""
    if not isinstance(spec, str):
        return spec
    if spec not in _PATHS:
        _PATHS[spec] = load_path(spec)
    return _PATHS[spec]


_WORKER_LIMITS: list[Any] = []


def _init_worker() -> None:
    # Kept referenced for the worker's lifetime so the limit stays in force.
    _WORKER_LIMITS.append(single_threaded_blas().__enter__())


class Executor(Protocol):
    """Runs ``fn`` over tasks and yields (index, result) as results arrive, in any order."""

    def run(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[tuple[int, Any]]: ...


class SerialExecutor:
    """In this process, one task after the other."""

    def run(self, fn, tasks):
        for i, t in enumerate(tasks):
            yield i, fn(t)


class ProcessExecutor:
    """A local process pool of ``jobs`` workers, started as :func:`speedopt.parallel.start_context`
    decides (forked while this process runs a single thread; from a fork server, or spawned,
    when other threads run, since forking them may copy a lock another thread holds).

    ``start_method`` "forkserver" or "spawn" forces that method; fork is never forced, because
    whether it is safe depends on the threads running when the pool starts.
    """

    def __init__(self, jobs: int | None = None, start_method: str | None = None):
        self.jobs = jobs or os.cpu_count() or 1
        self.start_method = start_method
        if start_method not in (None, "forkserver", "spawn"):
            raise SpeedoptError(f"start method must be forkserver or spawn (fork is chosen when it is safe), "
                                f"got {start_method!r}")

    def _context(self):
        if self.start_method is None:
            return start_context([SWEEP_MODULE])
        ctx = multiprocessing.get_context(self.start_method)
        if self.start_method == "forkserver":
            ctx.set_forkserver_preload([SWEEP_MODULE])  # workers start with the heavy imports done
        return ctx

    def run(self, fn, tasks):
        from concurrent.futures import ProcessPoolExecutor, as_completed

        if len(tasks) <= 1 or self.jobs == 1:  # a pool would only add its start-up
            yield from SerialExecutor().run(fn, tasks)
            return
        with ProcessPoolExecutor(max_workers=min(self.jobs, len(tasks)), mp_context=self._context(),
                                 initializer=_init_worker) as pool:
            futures = {pool.submit(fn, t): i for i, t in enumerate(tasks)}
            try:
                for fut in as_completed(futures):
                    yield futures[fut], fut.result()
            finally:
                for fut in futures:
                    fut.cancel()


_DASK_LOCK = threading.Lock()


def _locked_call(fn: Callable[[Any], Any], task: Any, path: ToolPath | None = None) -> Any:
    # A Dask worker may run several threads; one point at a time per process keeps CasADi's
    # per-machine caches and toppra free of concurrent use.
    if path is not None:
        task = replace(task, path=path)
    with _DASK_LOCK, single_threaded_blas():
        return fn(task)


class DaskExecutor:
    """An existing Dask cluster at ``address`` (or a ``distributed.Client``); needs dask[distributed].

    Path files (CSV, G-code) are read here and sent to the workers once, so the workers need not
    see this machine's files.
    """

    def __init__(self, address: Any):
        self.address = address

    def run(self, fn, tasks):
        try:
            from distributed import Client, as_completed
        except ImportError:
            raise SpeedoptError("--scheduler needs dask: pip install 'speedopt[distributed]'") from None
        own = not isinstance(self.address, Client)
        try:
            client = Client(self.address, timeout="20s") if own else self.address
        except OSError as exc:
            raise SpeedoptError(f"cannot reach the Dask scheduler at {self.address}: {exc}") from None
        try:
            files = {t.path for t in tasks if isinstance(getattr(t, "path", None), str) and t.path != "paper-helix"}
            scattered = {spec: client.scatter(cached_path(spec), broadcast=True) for spec in sorted(files)}
            futures = [client.submit(_locked_call, fn, t, scattered.get(getattr(t, "path", None)), pure=False)
                       for t in tasks]
            index = {f.key: i for i, f in enumerate(futures)}
            for fut, res in as_completed(futures, with_results=True):
                yield index[fut.key], res
        finally:
            if own:
                client.close()


def make_executor(jobs: int | None = None, scheduler: Any = None) -> Executor:
    """Dask if ``scheduler`` is given, else serial for one job, else a process pool (None = all cores)."""
    if scheduler is not None:
        return DaskExecutor(scheduler)
    jobs = jobs or os.cpu_count() or 1
    return SerialExecutor() if jobs == 1 else ProcessExecutor(jobs)
