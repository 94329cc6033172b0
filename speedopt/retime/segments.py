"""Segments: the parsed file cut at rest points, each timed on its own, here or in worker processes.

A segment holds about ``segment_moves`` moves and ends after a travel or retraction, where the
machine is at rest and no print chain continues, so segments are independent: with ``jobs`` > 1
they are timed in worker processes (started once the file has a third segment; the last segment
is timed here meanwhile) while this process parses and writes, in file order, with one writer
(the printer's modal F carries across segments).  Times along a segment start at 0 wherever it
is timed, so the output does not depend on ``jobs``.  Memory is bounded by the segments in
flight.  A stretch with no rest point within ``max_segment_items`` items (a spiral vase is one
chain) is streamed in this process up to the next rest point, its chain timed in parts.  The
drive-trajectory CSV and kept trajectories need one time line: everything stays in this process.
Errors: the first segment (in file order) that fails raises, as in one sequential pass.
"""

from __future__ import annotations

import contextlib
import ctypes
import itertools
import math
import os
import signal
import threading
import time
import warnings
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from ..blas import single_threaded_blas
from ..dynamics import dynamics_for
from ..errors import SpeedoptError
from ..firmware.encode import klipper_epilogue, klipper_prologue
from ..gcode.reader import Item, Move
from ..gcode.writer import RetimedWriter
from .feeds import FeedPieces
from .options import RetimeOptions
from .report import RetimeReport
from .stream import Stream
from .timeline import CsvSink, Timeline
from .written import WrittenTimes, write_items

SegmentTiming = tuple[dict[int, FeedPieces], RetimeReport]
PR_SET_PDEATHSIG = 1  # prctl(2): the signal this process gets when its parent dies


def is_rest_point(item: Item) -> bool:
    """After this item the machine is at rest between print chains: a travel with length or an
    E-only move.  No chain spans it, so what follows can be timed independently."""
    return isinstance(item, Move) and (item.kind == "retract" or (item.kind == "travel" and not item.is_zero_length))


def time_segment(options: RetimeOptions, items: Iterable[Item], bar: Any, csv: CsvSink | None = None,
                 t0: float = 0.0, deviation_known_mm: float = 0.0) -> tuple[dict[int, FeedPieces], RetimeReport, float]:
    """Time a segment on its own: (feed pieces by line, its report, the time at its end).
    ``deviation_known_mm``: the largest blend deviation of the segments before (the report keeps
    the maximum), so that this one measures only paths that may exceed it."""
    timeline = Timeline(RetimeReport.empty(options), options.pieces, bar, csv, options.keep_trajectories, t0)
    timeline.report.max_blend_deviation_mm = deviation_known_mm
    stream = Stream(options, timeline)  # (no sink: it keeps the pieces)
    stream.run(items)
    return stream.timing, timeline.report, timeline.t


def progress_bar(show: bool, **settings: Any):
    """A tqdm bar (``settings``: tqdm's) without its monitor thread (it only tunes redraw
    intervals: with no other thread running, worker processes can be forked safely,
    :func:`speedopt.parallel.start_context`), or where nothing is shown a bar that counts nothing
    (tqdm is then not even imported: a run in a script or a slicer plugin does not pay for it)."""
    if not show:
        return _NoBar()
    from tqdm import tqdm

    class ProgressBar(tqdm):
        monitor_interval = 0

    return ProgressBar(**settings)


class _NoBar:
    """No progress shown: in a worker process progress is the parent's to show (a worker creates no
    tqdm, whose lock a fork may copy held), and a run without a terminal shows none."""

    def update(self, n: int = 1) -> None:
        pass

    def __enter__(self) -> _NoBar:
        return self

    def __exit__(self, *exc: object) -> None:
        pass


# A worker process's state, set once by its initializer.
_WORKER_OPTIONS: RetimeOptions | None = None
_WORKER_BLAS: Any = None


WATCHDOG_PERIOD = 0.5  # s: how often a worker checks that the process that started it is alive


def _die_with_parent() -> None:
    """End this worker when the process that started it is gone (killed, even by SIGKILL), so that
    no worker outlives a re-timing, blocked on its result pipe and holding the parent's stdout
    (a slicer waiting for its post-processing script would hang).  On Linux the kernel sends
    SIGKILL when the parent dies (PR_SET_PDEATHSIG); everywhere, a thread watches the parent id
    and multiprocessing's parent sentinel, which also tells of a parent that died between the
    fork and this call (the id read here is then already the reaper's)."""
    import multiprocessing.connection

    parent = os.getppid()
    with contextlib.suppress(Exception):  # not Linux, or no libc: the watchdog alone
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    sentinel = getattr(multiprocessing.parent_process(), "sentinel", None)

    def parent_gone(timeout: float) -> bool:
        if os.getppid() != parent:
            return True
        if sentinel is None:
            time.sleep(timeout)
            return False
        return bool(multiprocessing.connection.wait([sentinel], timeout))

    if parent_gone(0.0):  # the parent died before the request above took effect, or before the fork's child got here
        os._exit(1)

    def watch() -> None:
        while not parent_gone(WATCHDOG_PERIOD):
            pass
        os._exit(1)

    threading.Thread(target=watch, name="speedopt-parent-watchdog", daemon=True).start()


def _worker_init(options: RetimeOptions) -> None:
    global _WORKER_OPTIONS, _WORKER_BLAS
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    for name in ("SIGTERM", "SIGHUP"):  # a forked worker inherits the parent's handlers: it just ends
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), signal.SIG_DFL)
    _WORKER_BLAS = single_threaded_blas()  # held for the worker's life, as the parent holds its own
    _WORKER_OPTIONS = options
    dynamics_for(options.machine).compile()  # a worker has a big file's work ahead: no VM warm-up


def _worker_time_segment(items: list[Item]) -> SegmentTiming:
    assert _WORKER_OPTIONS is not None
    timing, part, _ = time_segment(_WORKER_OPTIONS, items, _NoBar())
    return timing, part


def _through_rest_point(items: Iterator[Item]) -> Iterator[Item]:
    """Items up to and including the next rest point (consumed from ``items``)."""
    for item in items:
        yield item
        if is_rest_point(item):
            return


def _then_raise(items: list[Item], error: BaseException) -> Iterator[Item]:
    yield from items
    raise error


def writer_for(options: RetimeOptions) -> RetimedWriter:
    """The writer of ``options.firmware``'s encoding (with its prologue and epilogue)."""
    if options.firmware != "klipper":
        return RetimedWriter()
    angle = math.radians(options.chord_angle_deg)
    return RetimedWriter(klipper_prologue(options.printer, angle), klipper_epilogue(options.printer),
                         default_accel=options.printer.max_accel)


class Segmented:
    """Cut the parsed stream into segments at rest points and time each on its own, in order.

    ``emit`` receives the output lines in file order; ``report`` the merged segment reports;
    ``written``, if given, watches each item just before its lines are emitted
    (:meth:`WrittenTimes.item`).
    """

    def __init__(self, options: RetimeOptions, report: RetimeReport, emit: Callable[[str], None],
                 csv: CsvSink | None, bar: Any, written: WrittenTimes | None = None):
        self.options, self.report, self.emit, self.csv, self.bar = options, report, emit, csv, bar
        self.written = written
        self.on_time_line = csv is not None or options.keep_trajectories  # these need one time line
        self.jobs = 1 if self.on_time_line else options.jobs
        self.writer = writer_for(options)
        self.t = 0.0
        self.pool: Any = None
        self.inflight: deque[tuple[list[Item], Any]] = deque()
        self.held: list[Item] | None = None  # the first segment, until a second one shows a pool pays

    def run(self, items: Iterable[Item]) -> None:
        try:
            self._run(iter(items))
        except Exception:
            self._close_pool(kill=False)  # on an error, segments not started are dropped
            raise
        except BaseException:  # a signal (SIGTERM, SIGHUP as SystemExit) or Ctrl-C: stop the workers now
            self._close_pool(kill=True)
            raise
        self._close_pool(kill=False)
        for line in self.writer.finish():
            self.emit(line)

    def _close_pool(self, kill: bool) -> None:
        """Shut the worker pool down, its processes killed first with ``kill`` (an interrupt)."""
        if self.pool is None:
            return
        pool, self.pool = self.pool, None
        if kill:
            # The executor has no public way to stop a running task; its processes are ours.
            processes = getattr(pool, "_processes", None) or {}
            for process in list(processes.values()):
                with contextlib.suppress(Exception):
                    process.kill()  # SIGKILL: a worker has nothing to save, and no handler of ours runs
        thread = getattr(pool, "_executor_manager_thread", None)
        if thread is not None and thread.ident is None:
            # A signal came during the first submit, between the workers' fork and the start of
            # the executor's manager thread: there is no thread to wait for (joining it raises
            # RuntimeError, which replaced "stopped by SIGHUP" with an internal error in CI).
            pool.shutdown(wait=False, cancel_futures=True)
            return
        # Waiting costs nothing once the workers are dead, and lets the executor's manager thread
        # close its wake-up pipe before the interpreter's exit hook writes to it (a race that
        # printed "OSError: Bad file descriptor" after "stopped by SIGTERM").
        pool.shutdown(wait=True, cancel_futures=True)

    # --- output, in file order ---------------------------------------------------------------

    def _write_item(self, item: Item, pieces: FeedPieces | None) -> None:
        if self.written is not None:
            self.written.item(item, pieces)
        lines = self.writer.item_lines(item, pieces)
        emit_lines = getattr(self.emit, "emit_lines", None)  # (an emit that takes an item's lines at once)
        if emit_lines is not None:
            emit_lines(lines)
            return
        emit = self.emit
        for line in lines:
            emit(line)

    def _write(self, items: list[Item], timing: dict[int, FeedPieces], part: RetimeReport) -> None:
        write_items(items, timing.get, self.writer, self.written, self.emit)  # (all at once where it can)
        self.report.merge(part)

    @property
    def _t0(self) -> float:
        # Times along a segment start at 0, as in a worker (durations are differences of them, so
        # their rounding would otherwise depend on where the segment was timed), except where the
        # CSV or kept trajectories need the time line of the whole print.
        return self.t if self.on_time_line else 0.0

    def _advance(self, t_end: float, part: RetimeReport) -> None:
        self.t = t_end if self.on_time_line else self.t + part.duration_s

    # --- timing here ---------------------------------------------------------------------------

    def _here(self, items: list[Item]) -> None:
        timing, part, t = time_segment(self.options, items, self.bar, self.csv, self._t0,
                                       self.report.max_blend_deviation_mm)
        self._advance(t, part)
        self._write(items, timing, part)

    def _stream_here(self, items: Iterable[Item]) -> None:
        """A stretch streamed in this process, written as its chains are timed."""
        self.report.stats.streamed += 1
        timeline = Timeline(RetimeReport.empty(self.options), self.options.pieces, self.bar, self.csv,
                            self.options.keep_trajectories, self._t0)
        timeline.report.max_blend_deviation_mm = self.report.max_blend_deviation_mm  # (see time_segment)
        stream = Stream(self.options, timeline, self._write_item)
        try:
            stream.run(items)
        finally:
            self.report.merge(timeline.report)
        self._advance(timeline.t, timeline.report)

    # --- timing in worker processes ------------------------------------------------------------

    def _submit(self, items: list[Item]) -> None:
        from concurrent.futures.process import BrokenProcessPool  # (only a run with workers imports them)

        if self.pool is None:
            self.pool = self.options.stream.pool_factory(self.jobs, preload=[__name__], initializer=_worker_init,
                                                         initargs=(self.options,))
        try:
            future = self.pool.submit(_worker_time_segment, items)
        except BrokenProcessPool:
            self.inflight.append((items, None))
            self._without_pool()
            return
        self.inflight.append((items, future))
        while len(self.inflight) > 2 * self.jobs:
            self._collect()

    def _collect(self) -> None:
        from concurrent.futures.process import BrokenProcessPool

        items, future = self.inflight[0]
        try:
            timing, part = future.result()  # a worker's SpeedoptError is raised here, in file order
        except BrokenProcessPool:
            self._without_pool()
            return
        self.inflight.popleft()
        self._write(items, timing, part)
        self.t += part.duration_s
        self.bar.update(part.moves)

    def _without_pool(self) -> None:
        """Worker processes could not run (e.g. a main module they cannot import): time what was
        sent to them, and the rest, in this process."""
        warnings.warn("retime: worker processes failed to start; timing in this process", RuntimeWarning,
                      stacklevel=2)
        self.pool.shutdown(wait=False, cancel_futures=True)
        self.pool, self.jobs = None, 1
        pending, self.inflight = self.inflight, deque()
        for items, _ in pending:
            self._here(items)

    def _settle(self) -> None:
        """Everything held or in flight timed and written, in order."""
        if self.held is not None:
            held, self.held = self.held, None
            self._here(held)
        while self.inflight:
            self._collect()

    # --- cutting -------------------------------------------------------------------------------

    def _run(self, items: Iterator[Item]) -> None:
        bounds = self.options.stream
        segment_moves, max_items = bounds.segment_moves, bounds.max_segment_items
        seg: list[Item] = []
        moves = 0
        # (is_rest_point inline, the bounds read once: this runs for every item of the file)
        while True:
            try:
                item = next(items, None)
            except SpeedoptError as exc:  # malformed G-code: what comes before it is timed first
                error = exc
                break
            if item is None:
                error = None
                break
            seg.append(item)
            if isinstance(item, Move):
                moves += 1
                kind = item.kind
                if (kind == "retract" or (kind == "travel" and not item.is_zero_length)) and \
                        (moves >= segment_moves or len(seg) >= max_items // 2):
                    self._segment(seg)
                    seg, moves = [], 0
                    continue
            if len(seg) >= max_items:  # no rest point: stream up to the next one here
                self._settle()
                self._stream_here(itertools.chain(seg, _through_rest_point(items)))
                seg, moves = [], 0
        if error is not None:
            self._settle()
            self._stream_here(_then_raise(seg, error))  # raises the earliest error: theirs, else this one
            raise error
        if seg:
            self.report.stats.segments += 1
        if self.pool is None:  # at most one segment before the last: no worker would pay
            self._settle()
            if seg:
                self._here(seg)
            return
        # The workers are busy with earlier segments: time the last one here meanwhile.
        result: Any = None
        if seg:
            try:
                timing, part, _ = time_segment(self.options, seg, self.bar)
                result = (timing, part)
            except SpeedoptError as exc:
                result = exc
        self._settle()  # the earlier segments are written first (and their errors raised first)
        if isinstance(result, BaseException):
            raise result
        if result is not None:
            self._write(seg, *result)
            self.t += result[1].duration_s

    def _segment(self, items: list[Item]) -> None:
        self.report.stats.segments += 1
        if self.jobs == 1:
            self._here(items)
        elif self.pool is None and self.held is None:
            self.held = items
        else:
            if self.held is not None:
                held, self.held = self.held, None
                self._submit(held)
            self._submit(items)
